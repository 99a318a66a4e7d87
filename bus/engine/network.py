"""The network model (SPEC §5): delay, jitter and loss per link class.

Link classes: `sensor` (plant -> agent), `actuation` (agent -> plant), `v2v` (agent ->
agent). Each delivery of a message to one receiver is decided by a generator seeded with
`(seed, link, sender, receiver, topic kind, seq)`, so the outcome of a message does not
depend on the order in which the engine asks: the in-memory bus and both Zenoh clocks
draw exactly the same delays and drops. Pure: no clock, no I/O; the transports apply the
delay in virtual or wall time.

The generator is numpy's `default_rng(entropy)`. Building one costs more than the rest of
a delivery, so for the draws of loss and of uniform jitter (`random`, `uniform`) the same
stream is computed in plain integers (`Pcg64Stream`, equal bit for bit, the prefix of
the entropy fixed per link, sender, receiver and topic mixed once); normal and Pareto
jitter use numpy's own generator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...scenarios.schema import Link, Network

LINKS = ("sensor", "actuation", "v2v")
PLANT_ID = 10_000  # numeric node id of the plant in the seed; agents use their vehicle id


@dataclass(frozen=True)
class Delivery:
    dropped: bool
    delay_s: float


_NOW = Delivery(False, 0.0)

# numpy's SeedSequence (pool of 4 32-bit words) and PCG64 (XSL-RR 128/64) constants
_M32, _M64, _M128 = (1 << 32) - 1, (1 << 64) - 1, (1 << 128) - 1
_INIT_A, _MULT_A, _INIT_B, _MULT_B = 0x43B0D7E5, 0x931E8875, 0x8B51F9DD, 0x58F38DED
_MIX_L, _MIX_R = 0xCA01F9DD, 0x4973F715
_PCG_MULT = (2549297995355413924 << 64) | 4865540595714422341
_TO_DOUBLE = 1.0 / 9007199254740992.0  # 2^-53


def _words(n: int) -> list[int]:
    """SeedSequence's 32-bit words of a non-negative int, least significant first."""
    if n == 0:
        return [0]
    out = []
    while n > 0:
        out.append(n & _M32)
        n >>= 32
    return out


def _mix_word(pool: list[int], h: int, x: int) -> int:
    """One entropy word past the pool's size mixed into every pool word; the new hash
    constant."""
    for d in range(4):
        v = x ^ h
        h = (h * _MULT_A) & _M32
        v = (v * h) & _M32
        v ^= v >> 16
        r = (_MIX_L * pool[d] - _MIX_R * v) & _M32
        pool[d] = r ^ (r >> 16)
    return h


def entropy_prefix(values: tuple[int, ...]) -> tuple[tuple[int, ...], int] | None:
    """SeedSequence's pool and hash constant after the entropy `values` (at least 4 words;
    None where numpy would refuse them: a negative value), to go on with one more value."""
    if any(v < 0 for v in values):
        return None
    w = [x for v in values for x in _words(v)]
    if len(w) < 4:
        return None
    h, pool = _INIT_A, []
    for x in w[:4]:
        v = x ^ h
        h = (h * _MULT_A) & _M32
        v = (v * h) & _M32
        pool.append(v ^ (v >> 16))
    for s in range(4):
        for d in range(4):
            if s != d:
                v = pool[s] ^ h
                h = (h * _MULT_A) & _M32
                v = (v * h) & _M32
                v ^= v >> 16
                r = (_MIX_L * pool[d] - _MIX_R * v) & _M32
                pool[d] = r ^ (r >> 16)
    for x in w[4:]:
        h = _mix_word(pool, h, x)
    return tuple(pool), h


class Pcg64Stream:
    """`np.random.default_rng([*values, last])` for `random()` and `uniform()`, from
    `entropy_prefix(values)`: SeedSequence's pool, its `generate_state(4, uint64)`, PCG64
    seeded with it, and Generator's doubles `(next64 >> 11) 2^-53`."""

    __slots__ = ("_state", "_inc")

    def __init__(self, prefix: tuple[tuple[int, ...], int], last: int):
        pool, h = list(prefix[0]), prefix[1]
        for x in _words(last):
            h = _mix_word(pool, h, x)
        out, hb = [], _INIT_B
        for v in pool + pool:
            v ^= hb
            hb = (hb * _MULT_B) & _M32
            v = (v * hb) & _M32
            out.append(v ^ (v >> 16))
        seed = (out[0] | out[1] << 32) << 64 | out[2] | out[3] << 32
        self._inc = ((out[4] | out[5] << 32) << 65 | (out[6] | out[7] << 32) << 1 | 1) & _M128
        self._state = ((self._inc + seed) * _PCG_MULT + self._inc) & _M128  # two steps from 0

    def random(self) -> float:
        st = self._state = (self._state * _PCG_MULT + self._inc) & _M128
        x = ((st >> 64) ^ st) & _M64
        rot = st >> 122
        out = ((x >> rot) | (x << ((-rot) & 63))) & _M64  # XSL-RR output
        return (out >> 11) * _TO_DOUBLE

    def uniform(self, low: float, high: float) -> float:
        return low + (high - low) * self.random()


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
        self._prefixes: dict[tuple[int, ...], tuple | None] = {}

    @classmethod
    def of(cls, scenario) -> "NetworkModel":
        """A scenario's network model: its links, drawn from its seed."""
        return cls(scenario.network, scenario.seed)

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
        rng = self._generator(lk, (self.seed, LINKS.index(link), sender, receiver, kind), seq)
        if lk.loss > 0.0 and rng.random() < lk.loss:
            return Delivery(True, 0.0)
        return Delivery(False, sample_delay_ms(lk, rng) / 1e3)

    def _generator(self, lk: Link, values: tuple[int, ...], seq: int):
        """`np.random.default_rng([*values, seq])`, or the same stream in plain integers
        where only `random` and `uniform` are drawn from it."""
        if lk.distribution in ("normal", "pareto") and lk.jitter_ms != 0.0:
            return np.random.default_rng([*values, seq])
        if values not in self._prefixes:
            self._prefixes[values] = entropy_prefix(values)
        prefix = self._prefixes[values]
        if prefix is None or seq < 0:
            return np.random.default_rng([*values, seq])  # numpy's own refusal
        return Pcg64Stream(prefix, seq)
