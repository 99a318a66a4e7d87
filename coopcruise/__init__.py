"""coopcruise: cooperative cruise control by distributed Nash-bargaining MPC.

The Python API (what is not named here is private):

    import coopcruise as cc
    sc = cc.scenario("paper-emu-nonsymmetric", {"network.v2v.delay_ms": 150}, seed=3)
    run = cc.simulate(sc)            # or cc.emulate(sc, clock="lockstep"), cc.load("x.mcap")
    run.metrics, run.states, run.plot("sync"), run.replay_check()
    table = cc.sweep(sc, {"network.v2v.delay_ms": [0, 100, 200]}, seeds=3, jobs=2)
    gains = cc.string_stability("plexe-sinusoidal", [0.1, 0.2, 0.5], jobs=2)

`coopcruise.api` documents each call. The package is laid out by what runs where:
`coopcruise.plant` (dynamics and the plant node), `coopcruise.agents` (controllers and the
agent node), `coopcruise.bus` (messages, topics, transports, the network model, the
recorder), `coopcruise.scenarios` (schema and presets) and `coopcruise.tools` (the command
line, metrics, plots, benchmarks).
"""

__version__ = "0.1.0"

__all__ = ["Run", "ScenarioError", "emulate", "load", "presets", "scenario", "simulate", "string_stability", "sweep"]


def __getattr__(name: str):
    """The API's names, imported on first use: a node process imports this package too,
    and needs none of it."""
    if name in __all__:
        from . import api

        return getattr(api, name)
    raise AttributeError(f"module 'coopcruise' has no attribute {name!r}")


def __dir__():
    return sorted([*globals(), *__all__])
