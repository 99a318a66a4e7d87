"""The network model's definition, written apart from it: a fresh numpy generator per
delivery, `default_rng([seed, link, sender, receiver, topic kind, seq])`, loss first, then
the delay's draw (SPEC §5). The witness of the model's fast draws (test_network_draws) and
of what the engines apply (test_delays). Loss and the delay distributions only: the
burst, override, blackout and trace models have their own tests (test_network_models)."""

import numpy as np

from coopcruise.bus.engine.network import LINKS, Delivery, NetworkModel


def _delay_ms(lk, rng) -> float:
    """A link's delay (ms): its base plus its jitter, shaped by its distribution (the Link
    model's description), never below zero."""
    base, j = lk.delay_ms, lk.jitter_ms
    if lk.distribution == "constant" or j == 0.0:
        d = base
    elif lk.distribution == "uniform":
        d = base + rng.uniform(-j, j)
    elif lk.distribution == "normal":
        d = base + rng.normal(0.0, j)
    else:  # pareto: Lomax of shape 2.5 and scale jitter, above the base
        d = base + j * rng.pareto(2.5)
    return max(0.0, float(d))


def reference_deliver(net: NetworkModel, link: str, sender: int, receiver: int, kind: int, seq: int) -> Delivery:
    """The model's definition: a fresh numpy generator per delivery."""
    lk = net.link(link)
    if lk.delay_ms == 0.0 and lk.jitter_ms == 0.0 and lk.loss == 0.0:
        return Delivery(False, 0.0)
    rng = np.random.default_rng([net.seed, LINKS.index(link), sender, receiver, kind, seq])
    if lk.loss > 0.0 and rng.random() < lk.loss:
        return Delivery(True, 0.0)
    return Delivery(False, _delay_ms(lk, rng) / 1e3)


