"""The network model (SPEC §5): delay, jitter and loss per link class.

Link classes: `sensor` (plant -> agent), `actuation` (agent -> plant), `v2v` (agent ->
agent). Each delivery of a message to one receiver is decided by a generator seeded with
`(seed, link, sender, receiver, topic kind, seq)`, so the outcome of a message does not
depend on the order in which the engine asks: the in-memory bus and both Zenoh clocks
draw exactly the same delays and drops. Pure: no clock, no I/O; the transports apply the
delay in virtual or wall time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..scenarios.schema import Link, Network

LINKS = ("sensor", "actuation", "v2v")
PLANT_ID = 10_000  # numeric node id of the plant in the seed; agents use their vehicle id


@dataclass(frozen=True)
class Delivery:
    dropped: bool
    delay_s: float


_NOW = Delivery(False, 0.0)


def sample_delay_ms(link: Link, rng: np.random.Generator) -> float:
    base, j = link.delay_ms, link.jitter_ms
    if link.distribution == "constant" or j == 0.0:
        d = base
    elif link.distribution == "uniform":
        d = base + rng.uniform(-j, j)
    elif link.distribution == "normal":
        d = base + rng.normal(0.0, j)
    else:  # pareto: heavy tail above the base delay (Lomax, shape 2.5, scale jitter)
        d = base + j * rng.pareto(2.5)
    return max(0.0, float(d))


class NetworkModel:
    def __init__(self, network: Network, seed: int):
        self.network = network
        self.seed = seed

    def link(self, name: str) -> Link:
        return getattr(self.network, name)

    def is_ideal(self, name: str) -> bool:
        lk = self.link(name)
        return lk.delay_ms == 0.0 and lk.jitter_ms == 0.0 and lk.loss == 0.0

    def deliver(self, link: str, sender: int, receiver: int, kind: int, seq: int) -> Delivery:
        """Fate of message `seq` of kind `kind` from `sender` to `receiver` on `link`."""
        lk = self.link(link)
        if lk.delay_ms == 0.0 and lk.jitter_ms == 0.0 and lk.loss == 0.0:
            return _NOW
        rng = np.random.default_rng([self.seed, LINKS.index(link), sender, receiver, kind, seq])
        if lk.loss > 0.0 and rng.random() < lk.loss:
            return Delivery(True, 0.0)
        return Delivery(False, sample_delay_ms(lk, rng) / 1e3)
