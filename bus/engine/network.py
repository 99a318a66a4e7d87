"""The network model (SPEC §5): what `scenarios.links` describes, drawn.

Link classes: `sensor` (plant -> agent), `actuation` (agent -> plant), `v2v` (agent ->
agent), each link with its class's model or its own override. Each delivery of a message
to one receiver is decided by a generator seeded with `(seed, link, sender, receiver,
topic kind, seq)`, so the outcome of a message does not depend on the order in which the
engine asks: the in-memory bus and both Zenoh clocks draw exactly the same delays, drops
and copies. Bursty loss is a Gilbert-Elliott chain over the sequence numbers of one
stream (sender, receiver, topic), drawn from that stream's own generator in order of
sequence number, so it too depends on the message's identity alone. A blackout drops by
send time. Pure: no clock, no I/O; the transports apply the delay in virtual or wall time.

Per message, in this order: a blackout (no draw); the loss (`random`, or the chain); the
delay (the jitter's draw, or the trace's); the reordering (`random`), the duplicate
(`random`). A draw is made only where its feature is on, so the runs of a scenario without
it draw as before.

The generator is numpy's `default_rng(entropy)`. Building one costs more than the rest of
a delivery, so for the draws of loss and of uniform jitter (`random`, `uniform`) the same
stream is computed in plain integers (`Pcg64Stream`, equal bit for bit, the prefix of
the entropy fixed per link, sender, receiver and topic mixed once); normal and Pareto
jitter use numpy's own generator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...scenarios.links import GilbertElliott, Link, Network

LINKS = ("sensor", "actuation", "v2v")
PLANT_ID = 10_000  # numeric node id of the plant in the seed; agents use their vehicle id
_CHAIN = 0x474531  # the last entropy word of a Gilbert-Elliott stream's generator
_CHUNK = 256  # a chain's draws are made this many messages at a time


@dataclass(frozen=True)
class Delivery:
    dropped: bool
    delay_s: float
    again_s: float | None = None  # a second copy's delay (from the send time), if one comes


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


class _Chain:
    """One stream's Gilbert-Elliott chain: per sequence number, lost or not, drawn in order
    of sequence number from the stream's generator (two uniforms a message: the move, then
    the loss), whoever asks and in whatever order."""

    def __init__(self, ge: GilbertElliott, entropy: list[int]):
        self.ge = ge
        self.rng = np.random.default_rng(entropy)
        self.lost: list[bool] = []
        self.bad = False  # the state of the last message drawn

    def is_lost(self, seq: int) -> bool:
        seq = max(seq, 0)
        while seq >= len(self.lost):
            self._draw()
        return self.lost[seq]

    def _draw(self) -> None:
        ge, u = self.ge, self.rng.random((_CHUNK, 2))
        for k in range(_CHUNK):
            if not self.lost and k == 0:
                bad = u[0, 0] < ge.p_bad  # the first message: the stationary distribution
            else:
                bad = u[k, 0] >= ge.p_bad_good if self.bad else u[k, 0] < ge.p_good_bad
            self.bad = bad
            self.lost.append(bool(u[k, 1] < (ge.loss_bad if bad else ge.loss_good)))


class NetworkModel:
    def __init__(self, network: Network, seed: int):
        self.network = network
        self.seed = seed
        self._prefixes: dict[tuple[int, ...], tuple | None] = {}
        self._chains: dict[tuple[int, ...], _Chain] = {}
        self._pairs = {(_node_id(o.sender), _node_id(o.receiver)): o.over(getattr(network, o.link_class))
                       for o in network.links}

    @classmethod
    def of(cls, scenario) -> "NetworkModel":
        """A scenario's network model: its links, drawn from its seed."""
        return cls(scenario.network, scenario.seed)

    def link(self, name: str, sender: int | None = None, receiver: int | None = None) -> Link:
        """The model of a link: its class's, or the override of the pair."""
        return self._pairs.get((sender, receiver)) or getattr(self.network, name)

    def is_ideal(self, name: str, sender: int | None = None, receiver: int | None = None) -> bool:
        """Does the model leave every message of this link alone (no delay, loss or copy,
        and no blackout that could touch it)? Without a pair: the class's own model."""
        if not self.link(name, sender, receiver).is_ideal:
            return False
        if not self.network.blackouts:
            return True
        if sender is None:
            return False  # some link of the class may go down
        s, r = _node_name(sender), _node_name(receiver)
        return not any(b.covers(name, s, r, b.start_s) for b in self.network.blackouts)

    def deliver(self, link: str, sender: int, receiver: int, kind: int, seq: int, t: float = 0.0) -> Delivery:
        """Fate of message `seq` of kind `kind` from `sender` to `receiver` on `link`, sent at `t`."""
        lk = self.link(link, sender, receiver)
        if self.network.blackouts:
            s, r = _node_name(sender), _node_name(receiver)
            if any(b.covers(link, s, r, t) for b in self.network.blackouts):
                return Delivery(True, 0.0)
        if lk.is_ideal:
            return _NOW
        values = (self.seed, LINKS.index(link), sender, receiver, kind)
        rng = self._generator(lk, values, seq)
        if lk.burst is not None:
            if self._chain(lk.burst, values).is_lost(seq):
                return Delivery(True, 0.0)
        elif lk.loss > 0.0 and rng.random() < lk.loss:
            return Delivery(True, 0.0)
        if lk.trace is None:
            delay = sample_delay_ms(lk, rng)
        else:
            tr = lk.trace.delays_ms
            delay = tr[seq % len(tr)] if lk.trace.order == "sequential" else tr[min(int(rng.random() * len(tr)), len(tr) - 1)]
        if lk.reorder > 0.0 and rng.random() < lk.reorder:
            delay += lk.reorder_delay_ms
        again = None
        if lk.duplicate > 0.0 and rng.random() < lk.duplicate:
            again = (delay + lk.duplicate_delay_ms) / 1e3
        return Delivery(False, delay / 1e3, again)

    def _chain(self, ge: GilbertElliott, values: tuple[int, ...]) -> _Chain:
        if values not in self._chains:
            self._chains[values] = _Chain(ge, [abs(v) for v in values] + [_CHAIN])
        return self._chains[values]

    def _generator(self, lk: Link, values: tuple[int, ...], seq: int):
        """`np.random.default_rng([*values, seq])`, or the same stream in plain integers
        where only `random` and `uniform` are drawn from it."""
        if lk.distribution in ("normal", "pareto") and lk.jitter_ms != 0.0 and lk.trace is None:
            return np.random.default_rng([*values, seq])
        if values not in self._prefixes:
            self._prefixes[values] = entropy_prefix(values)
        prefix = self._prefixes[values]
        if prefix is None or seq < 0:
            return np.random.default_rng([*values, seq])  # numpy's own refusal
        return Pcg64Stream(prefix, seq)


def _node_id(node) -> int:
    return PLANT_ID if node == "plant" else int(node)


def _node_name(node_id: int | None):
    """A node id as the scenario names it: a vehicle's index, or "plant"."""
    return "plant" if node_id == PLANT_ID else node_id
