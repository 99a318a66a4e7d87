"""The recorder's sequence accounting: every message once, whatever came before it.

A controller keeps only what is newer (`bus.engine.gate.Newest`); the recorder must log
every message, and they do not all come in order: a copy of one (a replay by another
sender) can come first by another way, network events ride on their node's puts and
come alone where nothing is left to ride on, and after a restart the caches give the run
back topic by topic. So a seq is old only when it came before, and a network event's
`seen` is the end of those taken without a gap, so that the recorder waits for the rest
(`has_all`) rather than stop at the last one.
"""

from __future__ import annotations

from ..wire.messages import NetEvent
from ..engine.gate import Newest


class EveryOnce(Newest):
    def __init__(self):
        super().__init__()  # seen: topic -> highest seq taken (network events: the end without a gap)
        self._top: dict[str, int] = {}  # topic -> the end of the seqs taken without a gap
        self._ahead: dict[str, set[int]] = {}  # topic -> the seqs taken past that gap
        # topic -> highest seq an earlier incarnation of this recorder logged (its segments):
        # a repeat of those is expected, not bad traffic; network events past a gap, seq by seq
        self.logged: dict[str, int] = {}
        self._logged_past: dict[str, set[int]] = {}

    def take(self, topic: str, seq: int, event: bool = False) -> bool | None:
        """True: taken; False: came before (dropped and counted); None: an earlier segment
        has it (passed by, not counted)."""
        if seq <= self.logged.get(topic, -1) or seq in self._logged_past.get(topic, ()):
            return None
        if not self._first_time(topic, seq):
            return False
        self.seen[topic] = self._top[topic] if event else max(seq, self.seen.get(topic, -1))
        return True

    def _first_time(self, topic: str, seq: int) -> bool:
        ahead = self._ahead.setdefault(topic, set())
        top = self._top.get(topic, -1)
        if seq <= top or seq in ahead:
            return False
        ahead.add(seq)
        while top + 1 in ahead:
            top += 1
            ahead.discard(top)
        self._top[topic] = top
        return True

    def already_logged(self, msgs) -> None:
        """What an earlier incarnation logged (LoggedMessage): a repeat of it is expected,
        is not handed on and counts as received. A segment written after an earlier restart
        can hold network events past a gap: those above the gap are kept one by one, and
        the gap is waited for."""
        seqs: dict[str, set[int]] = {}
        events = set()
        for m in msgs:
            seqs.setdefault(m.topic, set()).add(m.msg.header.seq)
            if isinstance(m.msg, NetEvent):
                events.add(m.topic)
        for topic, got in seqs.items():
            top = max(got)
            if topic in events:
                for seq in sorted(got):
                    self._first_time(topic, seq)
                top = self._top[topic]
                self._logged_past[topic] = {s for s in got if s > top}
            else:
                self._top[topic] = max(self._top.get(topic, -1), top)
            self.logged[topic] = max(self.logged.get(topic, -1), top)
        self.seen.update(self.logged)
