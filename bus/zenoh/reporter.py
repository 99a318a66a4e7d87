"""What a node dropped on receipt, by reason, and what Zenoh's access rules denied in its
process (bus.zenoh.denials): counted, and said on the node's diagnostics topic when it
changes, at most every DIAGNOSTICS_S, and in its bye."""

from __future__ import annotations

from . import denials
from ..wire import topics
from ..wire.messages import Diagnostics, Header

DIAGNOSTICS_S = 1.0  # a node reports what it dropped at most this often


class Reporter:
    def __init__(self, bus, run_id: str, name: str):
        self.bus, self.run_id, self.name = bus, run_id, name
        self.rejected: dict[str, int] = {}  # reason -> messages dropped on decoding
        self._t = -DIAGNOSTICS_S  # when it last reported
        self.seq = 0  # of its next report
        self._denied = denials.generation  # Zenoh's denials in this process, when last reported

    def count(self, reasons: dict[str, int]) -> None:
        """Report these (reason -> messages) with what was dropped on decoding: what the
        node itself ignored."""
        self.rejected.update(reasons)

    def drop(self, reason: str, now: float) -> None:
        """Count a message not taken; say so now, unless it was said less than
        DIAGNOSTICS_S ago."""
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        if now - self._t >= DIAGNOSTICS_S:
            self._t = now
            self.report(now)

    def on_receipt(self, now: float) -> None:
        """A message came: say what Zenoh denied since the last report, if it is due."""
        if self.news() and now - self._t >= DIAGNOSTICS_S:
            self._t = now
            self.report(now)

    def news(self) -> bool:
        """Has Zenoh denied something in this process since the last report?"""
        return denials.generation != self._denied

    def report(self, t: float) -> Diagnostics:
        """Publish what this node has dropped so far, by reason (and return it)."""
        h = Header(run_id=self.run_id, sender=self.name, seq=self.seq, step=0, t=max(t, 0.0))
        self.seq += 1
        self._denied = denials.generation
        msg = Diagnostics(header=h, rejected=self.dropped())
        self.bus.publish(topics.diagnostics(self.run_id, self.name), msg)
        return msg

    def dropped(self) -> dict[str, int]:
        """What this node dropped on decoding, and what Zenoh's rules denied before it."""
        denials.sync()
        return {**self.rejected, **denials.counts()}
