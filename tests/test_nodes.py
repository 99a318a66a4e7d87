"""The node step functions in isolation, and the purity of the core."""

import ast
from pathlib import Path

import numpy as np

from coopcruise.bus.messages import Command, Header
from coopcruise.plant.dynamics import VehicleModel, integrate_period
from coopcruise.plant.node import PlantNode
from coopcruise.scenarios.load import load_scenario

ROOT = Path(__file__).resolve().parents[1]


def _cmd(i, step, u, t):
    return Command(header=Header(run_id="r", sender=f"agent/{i}", seq=step, step=step, t=t), vehicle=i, u=u)


def test_plant_switches_input_at_the_arrival_instant_and_counts_late_commands():
    sc = load_scenario("paper-emu-nonsymmetric")
    plant = PlantNode(sc, "r")
    x0 = plant.x.copy()
    plant.on_command(_cmd(0, 0, 4.0, 0.0), arrival=0.03)   # inside period 0
    plant.on_command(_cmd(1, 0, -2.0, 0.0), arrival=0.0)   # at its start
    plant.on_command(_cmd(2, 0, 1.0, 0.0), arrival=0.12)   # after the tick: late
    out = plant.end_period()
    tick = out[0][1]
    assert tick.late == [2, 3]
    v = [VehicleModel(q.a1, q.a2, q.b1) for q in sc.vehicles]
    assert np.allclose(plant.x[0], integrate_period(v[0], x0[0], [(0.03, 0.0), (0.07, 4.0)]), atol=1e-14)
    assert np.allclose(plant.x[1], integrate_period(v[1], x0[1], [(0.1, -2.0)]), atol=1e-14)
    assert np.allclose(plant.x[2], integrate_period(v[2], x0[2], [(0.1, 0.0)]), atol=1e-14)
    x1 = plant.x.copy()
    plant.end_period()  # the late command takes effect at its arrival, 0.02 s into period 1
    assert np.allclose(plant.x[2], integrate_period(v[2], x1[2], [(0.02, 0.0), (0.08, 1.0)]), atol=1e-14)


def test_an_overtaken_command_is_ignored():
    sc = load_scenario("paper-emu-nonsymmetric")
    plant = PlantNode(sc, "r")
    x0 = plant.x.copy()
    plant.on_command(_cmd(0, 1, 3.0, 0.0), arrival=0.01)
    plant.on_command(_cmd(0, 0, -9.0, 0.0), arrival=0.05)  # older, arrives later
    plant.end_period()
    m = VehicleModel(sc.vehicles[0].a1, sc.vehicles[0].a2, sc.vehicles[0].b1)
    assert np.allclose(plant.x[0], integrate_period(m, x0[0], [(0.01, 0.0), (0.09, 3.0)]), atol=1e-14)


def test_divergence_ends_the_run_instead_of_crashing():
    sc = load_scenario("paper-emu-nonsymmetric", ["divergence_bound=1.5"])
    plant = PlantNode(sc, "r")
    outs = []
    while not plant.done:
        outs += plant.end_period()
    ends = [m for _, m in outs if type(m).__name__ == "RunEnd"]
    assert ends and ends[-1].reason == "diverged" and "vehicle" in ends[-1].detail


CORE = ["plant/dynamics.py", "agents/prediction.py", "agents/costs.py", "agents/conic.py", "agents/qp.py",
        "agents/exact.py",
        "agents/controllers.py", "agents/disagreement.py", "agents/platoon.py", "bus/network.py",
        "scenarios/schema.py", "scenarios/reference.py", "tools/metrics.py"]


def test_core_imports_no_clock_no_io_no_bus():
    for rel in CORE:
        tree = ast.parse((ROOT / rel).read_text())
        names = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names.add(node.module.split(".")[0])
        assert not names & {"zenoh", "mcap", "time", "os", "socket", "threading"}, (rel, names)
