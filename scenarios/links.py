"""The network of a scenario (SPEC §5): three link classes and what differs from them.

* `sensor` (plant -> agent), `actuation` (agent -> plant), `v2v` (agent -> agent): a
  `Link` each: a delay with jitter of one of four shapes, loss (independent per message,
  or bursty: `burst`, a Gilbert-Elliott chain), duplicates, reordering, and a delay trace
  to draw from instead of the jitter.
* `links`: per-pair overrides, a link from one node to another with its own fields on top
  of its class (the fields given replace the class's; the rest are the class's).
* `blackouts`: a link, a vehicle's links or a class down between two times: every message
  sent in `[start_s, end_s)` on it is lost.

`bus.engine.network` draws from these; this module only says what they mean.
"""

from __future__ import annotations

import math
from typing import Literal, Union

from pydantic import Field, ValidationInfo, model_serializer, model_validator

from .strict import Strict, without_defaults, without_none
from .traces import read_columns

LINK_CLASSES = ("sensor", "actuation", "v2v")
Node = Union[int, Literal["plant"]]  # a vehicle (its agent) or the plant


class GilbertElliott(Strict):
    """Bursty loss: a two-state Markov chain over a link's messages (one chain per sender,
    receiver and topic, stepped once per message), `good` and `bad`, with the probability of
    a move from one to the other at each message and the loss in each. It starts in its
    stationary distribution."""

    p_good_bad: float = Field(gt=0, le=1, description="P(good -> bad) per message")
    p_bad_good: float = Field(gt=0, le=1, description="P(bad -> good) per message")
    loss_good: float = Field(0.0, ge=0, le=1, description="loss in the good state")
    loss_bad: float = Field(1.0, ge=0, le=1, description="loss in the bad state")

    @property
    def p_bad(self) -> float:
        """The stationary probability of the bad state."""
        return self.p_good_bad / (self.p_good_bad + self.p_bad_good)

    @property
    def stationary_loss(self) -> float:
        return (1 - self.p_bad) * self.loss_good + self.p_bad * self.loss_bad

    @property
    def mean_burst(self) -> float:
        """The mean length of a run of lost messages in a row (messages): the stationary
        loss over the rate at which runs start, `P(lost) / (P(lost) - P(two lost in a
        row))`; `1 / p_bad_good` for Gilbert's chain (no loss when good, all when bad)."""
        pi = (1 - self.p_bad, self.p_bad)
        loss = (self.loss_good, self.loss_bad)
        move = ((1 - self.p_good_bad, self.p_good_bad), (self.p_bad_good, 1 - self.p_bad_good))
        lost = pi[0] * loss[0] + pi[1] * loss[1]
        both = sum(pi[a] * loss[a] * move[a][b] * loss[b] for a in (0, 1) for b in (0, 1))
        if lost == 0:
            return 0.0
        return math.inf if lost <= both else lost / (lost - both)


class DelayTrace(Strict):
    """Delays (ms) to draw from instead of `delay_ms` and the jitter: in order (a message's
    sequence number picks it, cycling) or at random. `file`: a CSV of one column of delays,
    relative to the scenario file, read into `delays_ms`."""

    file: str | None = None
    delays_ms: tuple[float, ...] = ()
    order: Literal["sequential", "random"] = "sequential"

    @model_validator(mode="before")
    @classmethod
    def _read(cls, data, info: ValidationInfo):
        if isinstance(data, dict) and data.get("file") and not data.get("delays_ms"):
            base = (info.context or {}).get("base")
            data = {**data, "delays_ms": tuple(r[0] for r in read_columns(str(data["file"]), base, 1))}
        return data

    @model_validator(mode="after")
    def _check(self) -> "DelayTrace":
        if not self.delays_ms:
            raise ValueError("delays_ms: a delay trace needs delays (or a file of them)")
        if min(self.delays_ms) < 0:
            raise ValueError("delays_ms: delays must be non-negative")
        return self


LINK_EXTRAS = ("burst", "duplicate", "duplicate_delay_ms", "reorder", "reorder_delay_ms", "trace")


class Link(Strict):
    """One link class of the network model. `distribution` shapes the jitter around
    `delay_ms`: `uniform` on `[delay - jitter, delay + jitter]`, `normal` with standard
    deviation `jitter`, `pareto` (heavy tail, shape 2.5, scale `jitter`, added to
    `delay`), `constant` ignores jitter. Delays are clipped at zero. `loss` drops each
    message independently; `burst` (Gilbert-Elliott) replaces it with bursts. `duplicate`:
    the probability that a second copy arrives `duplicate_delay_ms` after the first;
    `reorder`: the probability that a message is held `reorder_delay_ms` more (past the
    ones sent after it). `trace`: delays drawn from a list instead of `delay_ms` and jitter."""

    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    loss: float = Field(0.0, description="drop probability")
    distribution: Literal["constant", "uniform", "normal", "pareto"] = "uniform"
    burst: GilbertElliott | None = Field(None, description="bursty loss instead of loss")
    duplicate: float = Field(0.0, ge=0, le=1, description="probability of a second copy")
    duplicate_delay_ms: float = Field(0.0, ge=0, description="the second copy's delay after the first (ms)")
    reorder: float = Field(0.0, ge=0, le=1, description="probability that a message is held back")
    reorder_delay_ms: float = Field(0.0, ge=0, description="how much longer a held-back message takes (ms)")
    trace: DelayTrace | None = Field(None, description="delays to draw from instead of delay_ms and jitter")

    @model_serializer(mode="wrap")
    def _dump(self, handler):
        return without_defaults(self, handler(self), LINK_EXTRAS)

    @model_validator(mode="after")
    def _check(self) -> "Link":
        if self.delay_ms < 0 or self.jitter_ms < 0:
            raise ValueError("delay_ms and jitter_ms must be non-negative")
        if not 0.0 <= self.loss < 1.0:
            raise ValueError("loss: must lie in [0, 1)")
        if self.burst is not None and self.loss:
            raise ValueError("burst: bursty loss replaces loss: set loss to 0")
        return self

    @property
    def is_ideal(self) -> bool:
        return (self.delay_ms == 0.0 and self.jitter_ms == 0.0 and self.loss == 0.0 and self.burst is None
                and self.duplicate == 0.0 and self.reorder == 0.0 and self.trace is None)


class LinkOverride(Strict):
    """The link from `sender` to `receiver` (a vehicle's index, or "plant": the plant's
    sensor link to a vehicle, a vehicle's actuation link to it), with the fields given here
    instead of its class's."""

    sender: Node
    receiver: Node
    delay_ms: float | None = None
    jitter_ms: float | None = None
    loss: float | None = None
    distribution: Literal["constant", "uniform", "normal", "pareto"] | None = None
    burst: GilbertElliott | None = None
    duplicate: float | None = None
    duplicate_delay_ms: float | None = None
    reorder: float | None = None
    reorder_delay_ms: float | None = None
    trace: DelayTrace | None = None

    @model_serializer(mode="wrap")
    def _dump(self, handler):
        return without_none(handler(self))

    @model_validator(mode="after")
    def _check(self) -> "LinkOverride":
        if self.sender == self.receiver:
            raise ValueError("receiver: a link joins two different nodes")
        return self

    @property
    def link_class(self) -> str:
        return "sensor" if self.sender == "plant" else "actuation" if self.receiver == "plant" else "v2v"

    def over(self, base: Link) -> Link:
        """This link: `base` (its class) with the fields given here."""
        given = {k: getattr(self, k) for k in Link.model_fields if getattr(self, k, None) is not None}
        return Link.model_validate({**base.model_dump(), **{k: v.model_dump() if isinstance(v, Strict) else v
                                                            for k, v in given.items()}})


class Blackout(Strict):
    """Every message sent in `[start_s, end_s)` lost on the links it names: with none named,
    every link; `link` a class; `vehicle` every link to or from that vehicle; `sender` and
    `receiver` (either, or both) the links from or to those nodes. The filters given must
    all hold."""

    start_s: float = Field(ge=0)
    end_s: float
    link: Literal["sensor", "actuation", "v2v"] | None = None
    vehicle: int | None = None
    sender: Node | None = None
    receiver: Node | None = None

    @model_serializer(mode="wrap")
    def _dump(self, handler):
        return without_none(handler(self))

    @model_validator(mode="after")
    def _check(self) -> "Blackout":
        if self.end_s <= self.start_s:
            raise ValueError("end_s: a blackout ends after it starts")
        return self

    def covers(self, link: str, sender: Node, receiver: Node, t: float) -> bool:
        """Is a message sent at t from sender to receiver on a link of that class lost?"""
        if not self.start_s <= t < self.end_s:
            return False
        if self.link is not None and link != self.link:
            return False
        if self.vehicle is not None and self.vehicle not in (sender, receiver):
            return False
        if self.sender is not None and sender != self.sender:
            return False
        return self.receiver is None or receiver == self.receiver


class Network(Strict):
    sensor: Link = Link()
    actuation: Link = Link()
    v2v: Link = Link()
    links: tuple[LinkOverride, ...] = Field((), description="per-link overrides of a class's fields")
    blackouts: tuple[Blackout, ...] = Field((), description="links down between two times")

    @model_serializer(mode="wrap")
    def _dump(self, handler):
        return without_defaults(self, handler(self), ("links", "blackouts"))

    @model_validator(mode="after")
    def _check(self) -> "Network":
        seen = set()
        for k, o in enumerate(self.links):
            if (o.sender, o.receiver) in seen:
                raise ValueError(f"links.{k}: a second override of the link {o.sender} -> {o.receiver}")
            seen.add((o.sender, o.receiver))
            try:
                o.over(getattr(self, o.link_class))
            except ValueError as exn:
                raise ValueError(f"links.{k}: {_first(exn)}") from None
        return self

    def nodes_named(self) -> list[tuple[str, Node]]:
        """Every vehicle index the overrides and blackouts name, with where (for the
        scenario's check against its vehicles)."""
        out: list[tuple[str, Node]] = []
        for k, o in enumerate(self.links):
            out += [(f"network.links.{k}.sender", o.sender), (f"network.links.{k}.receiver", o.receiver)]
        for k, b in enumerate(self.blackouts):
            for f in ("vehicle", "sender", "receiver"):
                if getattr(b, f) is not None:
                    out.append((f"network.blackouts.{k}.{f}", getattr(b, f)))
        return out


def _first(exn: ValueError) -> str:
    from pydantic import ValidationError

    if isinstance(exn, ValidationError):
        err = exn.errors()[0]
        where = ".".join(str(p) for p in err["loc"])
        return (f"{where}: " if where else "") + err["msg"].removeprefix("Value error, ")
    return str(exn)
