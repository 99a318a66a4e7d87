"""The gate a message passes on its way into a node: it decodes against its topic's schema,
its numbers are finite, it belongs to this run, its sender owns the topic, its vehicle is
the topic's, and it is newer than what came on the topic before. What fails is dropped
and counted by reason (the node reports the counts in its diagnostics and its bye).

`Newest` is a controller's sequence rule (only ever newer: an older state is of no use);
the recorder keeps every message once instead (`bus.log.sequences.EveryOnce`).
"""

from __future__ import annotations

import math

from pydantic import BaseModel, ValidationError

from ..wire import topics
from ..wire.messages import RunMeta

NOT_FINITE = "a number that is not finite"
OLD = "old sequence number"


def undecodable(exn: ValidationError) -> str:
    """The reason a payload that did not validate is dropped."""
    kinds = {e["type"] for e in exn.errors()}
    if "json_invalid" in kinds:
        return "not JSON"
    return NOT_FINITE if "finite_number" in kinds else "does not match its schema"


def refused(run_id: str, topic: str, msg: BaseModel, root: str | None = None) -> str | None:
    """Why a decoded message is not taken (None: it is): the application's own check of who
    may say what (bus.zenoh.access states the rules; Zenoh enforces them where it has the
    keys). `root`: the run's key prefix, `topics.root(run_id) + "/"` (a receiver's, made once)."""
    h = msg.header
    if h.run_id != run_id or not topic.startswith(root or topics.root(run_id) + "/"):
        return "another run"
    if h.sender != topics.owner(topic):
        return "sender does not own the topic"
    vehicle = msg.__dict__.get("vehicle")  # (a getattr that misses costs a model 2 us: most messages have none)
    if vehicle is not None and vehicle != topics.vehicle_of(topic):
        return "vehicle does not match the topic"
    if isinstance(msg, RunMeta) and not _finite(msg.scenario):  # the one field whose numbers are untyped
        return NOT_FINITE
    return None


def _finite(value) -> bool:
    """Every number in a free-form value (a dict or list of JSON values) is finite."""
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, (list, tuple)):
        return all(_finite(v) for v in value)
    if isinstance(value, dict):
        return all(_finite(v) for v in value.values())
    return True


class Newest:
    """One sender per topic, in order: a seq is taken only if it is above every one taken
    before on its topic (a repeat or a stale copy is old)."""

    def __init__(self):
        self.seen: dict[str, int] = {}  # topic -> highest seq taken

    def take(self, topic: str, seq: int, event: bool = False) -> bool | None:
        """True: taken; False: old (dropped and counted); None never (see EveryOnce)."""
        if seq <= self.seen.get(topic, -1):
            return False
        self.seen[topic] = seq
        return True

    def has_all(self, expect: dict[str, int]) -> bool:
        """Has every topic of `expect` come up to its seq?"""
        return all(self.seen.get(t, -1) >= s for t, s in expect.items())

    def missing(self, expect: dict[str, int]) -> list[str]:
        return sorted(t for t, s in expect.items() if self.seen.get(t, -1) < s)
