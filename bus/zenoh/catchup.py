"""What a node that rejoins a running run needs to catch up, served over Zenoh queries:
the run's `run/meta`, every vehicle's latest plan (an agent's own memory: its beta, the
run's cost scale, its previous plan and its sequence numbers) and every node's latest
network event (its sequence number). The coordinator keeps them for the whole run. In
lockstep a node's network events ride on its puts (bus.zenoh.lockstep): the store reads
them off the agents' commands and dones (`riders`).

The callbacks only keep the latest payload per topic (a dict assignment); a query gets
the payload stored under each topic its key expression names.
"""

from __future__ import annotations

import threading

import zenoh

from ..wire import topics
from .bus import decode_attachment, own_riders


class CatchUp:
    def __init__(self, session: zenoh.Session, run_id: str, meta_payload: bytes, rejoin: bool = True,
                 riders: bool = False):
        """`rejoin` False: only run/meta (no node will be restarted; a restarted recorder
        asks whether the log it finds is of the run that is going)."""
        self._latest: dict[str, bytes] = {topics.meta(run_id): meta_payload}
        self._lock = threading.Lock()
        root = topics.root(run_id)
        kept = [f"{root}/vehicle/*/plan", f"{root}/net/**"] if rejoin else []
        carriers = [f"{root}/vehicle/*/command", topics.dones(run_id)] if rejoin and riders else []
        self._subs = [session.declare_subscriber(k, self._keep) for k in kept]
        self._subs += [session.declare_subscriber(k, self._keep_riders) for k in carriers]
        self._queryables = [session.declare_queryable(k, self._answer) for k in [topics.meta(run_id), *kept]]

    def _keep(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self._latest[str(sample.key_expr)] = sample.payload.to_bytes()

    def _keep_riders(self, sample: zenoh.Sample) -> None:
        if sample.attachment is None:
            return
        own, _ = own_riders(str(sample.key_expr), decode_attachment(sample.attachment.to_bytes(), barrier=False).riders)
        with self._lock:
            for topic, payload in own:
                self._latest[topic] = payload

    def _answer(self, query: zenoh.Query) -> None:
        asked = query.key_expr
        with self._lock:
            hits = [(k, v) for k, v in self._latest.items() if asked.intersects(zenoh.KeyExpr(k))]
        for key, payload in hits:
            query.reply(key, payload)

    def close(self) -> None:
        for q in self._queryables:
            q.undeclare()
        for s in self._subs:
            s.undeclare()


def fetch(session: zenoh.Session, key: str, timeout: float) -> bytes | None:
    """The latest payload the run's catch-up store holds under `key` (None: nothing yet)."""
    for reply in session.get(key, timeout=timeout):
        if reply.ok is not None:
            return reply.ok.payload.to_bytes()
    return None
