"""The network model's draws are numpy's `default_rng(seed, link, sender, receiver, topic
kind, seq)`, bit for bit, whichever way they are computed (bus/engine/network.py): the draws are
part of the determinism contract, so logs of one scenario never change."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from coopcruise.bus.engine.network import NetworkModel, Pcg64Stream, entropy_prefix

from coopcruise.scenarios.schema import Link, Network

from netref import reference_deliver

# values as they come (small ids, crc32 topic kinds, sequence numbers), and large seeds
values = st.one_of(st.integers(0, 20), st.integers(0, 2**32 - 1), st.integers(0, 2**96))


@settings(max_examples=400)
@given(st.tuples(values, values, values, values, values), values, st.floats(0.0, 1e3))
def test_the_integer_stream_is_numpys_default_rng(prefix, last, j):
    ours, numpys = Pcg64Stream(entropy_prefix(prefix), last), np.random.default_rng([*prefix, last])
    assert ours.random() == numpys.random()
    assert ours.uniform(-j, j) == numpys.uniform(-j, j)
    assert [ours.random() for _ in range(3)] == [numpys.random() for _ in range(3)]


def test_every_delivery_is_the_reference_draw():
    links = [Link(delay_ms=100, jitter_ms=20), Link(delay_ms=40, jitter_ms=10, loss=0.3),
             Link(delay_ms=5, jitter_ms=50, distribution="uniform"), Link(delay_ms=20, distribution="constant", loss=0.1),
             Link(delay_ms=30, jitter_ms=5, distribution="normal", loss=0.05),
             Link(delay_ms=10, jitter_ms=5, distribution="pareto"), Link(loss=0.5)]
    for seed in (0, 7, 2**40 + 3):
        for lk in links:
            net = NetworkModel(Network(sensor=lk, actuation=lk, v2v=lk), seed)
            for link, sender, receiver in (("v2v", 0, 1), ("sensor", 10_000, 3), ("actuation", 2, 10_000)):
                for kind in (0, 2_968_512_081):
                    for seq in list(range(60)) + [2**32 - 1, 2**32, 2**45]:
                        assert net.deliver(link, sender, receiver, kind, seq) == reference_deliver(
                            net, link, sender, receiver, kind, seq)
