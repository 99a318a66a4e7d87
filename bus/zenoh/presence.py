"""Who is on the bus: a node's liveliness token, and a watch on another node's.

Zenoh undeclares a liveliness token when the session that declared it ends, however it
ends (closed, or its process killed: the link drops), and, at a node cut off from the bus,
for as long as it is cut off. So a token that is away says "gone, or out of reach"; how
long it has been away is what a node judges by.
"""

from __future__ import annotations

import zenoh

from ..engine.clock import sleep, stopwatch
from ..wire import topics


def declare(session: zenoh.Session, run_id: str, name: str):
    """Node `name` of the run is on the bus while the returned token is kept (and its
    session is open)."""
    return session.liveliness().declare_token(topics.presence(run_id, name))


class Presence:
    """Whether node `name` of the run is on the bus, as its token says; `now` is the
    clock its absence is measured on."""

    def __init__(self, session: zenoh.Session, run_id: str, name: str, now):
        self._now = now
        self.seen = False  # its token was here once
        self._away_since: float | None = None
        self._sub = session.liveliness().declare_subscriber(topics.presence(run_id, name), self._on, history=True)

    def _on(self, sample: zenoh.Sample) -> None:  # on one of Zenoh's threads
        if sample.kind == zenoh.SampleKind.PUT:
            self.seen, self._away_since = True, None
        elif self._away_since is None:
            self._away_since = self._now()

    def away_s(self) -> float:
        """How long it has been away since it was last here (0 while it is here, and for a
        node never seen)."""
        since = self._away_since
        return 0.0 if since is None else max(0.0, self._now() - since)

    def away_since(self) -> float | None:
        """When it left, on `now`'s clock; None while it is here or was never seen."""
        return self._away_since

    def close(self) -> None:
        self._sub.undeclare()


def publishers_on_bus(session: zenoh.Session, run_id: str, wanted: set[str], timeout: float = 10.0) -> set[str]:
    """Wait until every node in `wanted` has its publishers on the bus (their liveliness
    tokens: zenoh.ext's publisher detection), so that a history query reaches their caches
    (ZenohBus.subscribe) and a put reaches their subscribers: a restarted node's links
    come up one by one. Counted by node, not by topic: a node that was restarted too does
    not publish again on every topic its predecessor did (its hellos). The nodes of
    `wanted` found: all of them, or those found when `timeout` passed (a node gone for
    good only costs the wait)."""
    deadline = stopwatch() + timeout
    while True:
        found = set()
        for reply in session.liveliness().get(f"{topics.root(run_id)}/**/@adv/pub/**", timeout=1.0):
            if reply.ok is not None:
                found.add(topics.node_of(str(reply.ok.key_expr).split("/@adv/", 1)[0]))
        if wanted <= found or stopwatch() >= deadline:
            return wanted & found
        sleep(0.1)
