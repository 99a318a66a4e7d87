"""The node step functions in isolation, and the purity of the core."""

import ast
from pathlib import Path

import numpy as np
import pytest

from coopcruise.bus.wire.messages import Command, Header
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
    plant.on_message("command", _cmd(0, 0, 4.0, 0.0), arrival=0.03)   # inside period 0
    plant.on_message("command", _cmd(1, 0, -2.0, 0.0), arrival=0.0)   # at its start
    plant.on_message("command", _cmd(2, 0, 1.0, 0.0), arrival=0.12)   # after the tick: late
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
    plant.on_message("command", _cmd(0, 1, 3.0, 0.0), arrival=0.01)
    plant.on_message("command", _cmd(0, 0, -9.0, 0.0), arrival=0.05)  # older, arrives later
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
        "agents/exact.py", "agents/certificate.py", "agents/controllers.py", "agents/disagreement.py", "agents/platoon.py",
        "bus/engine/network.py", "scenarios/schema.py", "scenarios/reference.py", "tools/metrics.py",
        "tools/rundata.py"]
FORBIDDEN = {"zenoh", "mcap", "time", "os", "socket", "threading"}
PACKAGE = {"agents", "plant", "bus", "scenarios", "tools"}  # coopcruise.<folder> is <folder>/


def _module_file(parts: list[str]) -> Path | None:
    """The file of coopcruise's module `coopcruise.<parts>` (a package's __init__.py)."""
    if not parts:
        return ROOT / "coopcruise" / "__init__.py"
    base = ROOT.joinpath(*parts)
    for cand in (base.with_suffix(".py"), base / "__init__.py"):
        if cand.exists():
            return cand
    return None


def _imports(rel: str) -> tuple[set[str], set[str]]:
    """(external top-level modules, coopcruise files) one file imports, relative and
    absolute imports both."""
    path = ROOT / rel
    pkg = list(Path(rel).parent.parts)  # agents/conic.py is coopcruise.agents.conic
    external, internal = set(), set()

    def add(parts: list[str], names=()) -> None:
        f = _module_file(parts)
        if f is not None:
            internal.add(str(f.relative_to(ROOT)))
        for n in names:  # `from . import topics`: the names may be modules too
            g = _module_file([*parts, n])
            if g is not None:
                internal.add(str(g.relative_to(ROOT)))

    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            for a in node.names:
                top = a.name.split(".")
                if top[0] == "coopcruise":
                    add(top[1:])
                else:
                    external.add(top[0])
        elif isinstance(node, ast.ImportFrom):
            names = [a.name for a in node.names]
            if node.level:
                base = pkg[: len(pkg) - (node.level - 1)] if node.level > 1 else pkg
                add(base + (node.module.split(".") if node.module else []), names)
            elif node.module.split(".")[0] == "coopcruise":
                add(node.module.split(".")[1:], names)
            else:
                external.add(node.module.split(".")[0])
    return external, internal


def test_core_imports_no_clock_no_io_no_bus():
    """The core, and everything it imports in turn, never reaches a clock, the OS, the bus
    or MCAP (metrics computes from messages: the log's file is runlog's business)."""
    for rel in CORE:
        seen, todo, reached = set(), [rel], set()
        while todo:
            f = todo.pop()
            if f in seen:
                continue
            seen.add(f)
            ext, internal = _imports(f)
            reached |= {(f, e) for e in ext & FORBIDDEN}
            todo += sorted(internal - seen)
        assert not reached, (rel, sorted(reached))


def _reached(rel: str) -> set[str]:
    """Every coopcruise file `rel` imports, directly or in turn (lazy imports included)."""
    seen, todo = set(), [rel]
    while todo:
        f = todo.pop()
        if f not in seen:
            seen.add(f)
            todo += sorted(_imports(f)[1] - seen)
    return seen


def test_the_figures_of_a_log_need_no_controller():
    """`coopcruise metrics`, and a launcher computing an emulation's figures, import no
    controller: the reasons metrics sorts the drops by live with the messages. (They lived
    in the agent node, and every emulate command imported the controllers for them.)"""
    for rel in ("tools/metrics.py", "tools/runlog.py"):
        assert not {f for f in _reached(rel) if f.startswith("agents/")}, rel


def test_the_layers_import_downwards_only():
    """The in-memory engine never reaches Zenoh (nor the Zenoh shell, nor MCAP: its caller
    records), scenarios reach nothing of the engine, and the wire format and the engine
    nothing of the shells: the layout says what runs where."""
    sim = _reached("tools/simulate.py")
    assert not {f for f in sim if f.startswith(("bus/zenoh/", "bus/log/"))}, sorted(sim)
    for f in sim:
        assert not _imports(f)[0] & {"zenoh", "mcap"}, f
    for rel in ROOT.glob("scenarios/*.py"):
        assert {f for f in _reached(str(rel.relative_to(ROOT))) if not f.startswith("scenarios/")} == set(), rel
    for rel in [*ROOT.glob("bus/wire/*.py"), *ROOT.glob("bus/engine/*.py")]:
        reached = _reached(str(rel.relative_to(ROOT)))
        assert not {f for f in reached if f.startswith(("bus/zenoh/", "bus/log/", "tools/"))}, rel
        assert not {e for f in reached for e in _imports(f)[0]} & {"zenoh", "mcap"}, rel


def test_the_purity_walk_follows_relative_and_transitive_imports():
    """The walk must see through `from .x import y` chains: runlog reaches mcap (through
    bus/log/recorder.py), so anything importing runlog is impure."""
    ext, internal = _imports("tools/runlog.py")
    assert "bus/log/recorder.py" in internal and "tools/rundata.py" in internal
    ext, _ = _imports("bus/log/recorder.py")
    assert "mcap" in ext


@pytest.mark.procs
def test_the_solvers_backends_come_only_when_asked_for():
    """The programs import Clarabel, qpsolvers and scipy.sparse on first use: a simulation
    and the nodes' code start without them (the starter forks a lockstep run's agents so);
    `import_solvers` brings all three, which a real-time agent calls before it acknowledges
    the start (and one started cold at its start), so a step that first falls back to the
    solver does not stall on the imports."""
    import subprocess
    import sys

    probe = ("import sys, importlib; m = importlib.import_module(sys.argv[1]); "
             "sys.argv[2:] and getattr(m, sys.argv[2])(); "
             "print(' '.join(m for m in ('clarabel', 'qpsolvers', 'scipy.sparse') if m in sys.modules))")

    def loaded(module: str, *call: str) -> list[str]:
        out = subprocess.run([sys.executable, "-c", probe, module, *call], capture_output=True, text=True, check=True)
        return out.stdout.split()

    assert loaded("coopcruise.tools.simulate") == []
    assert loaded("coopcruise.agents.main") == []
    assert loaded("coopcruise.tools.starter") == []
    assert loaded("coopcruise.agents.main", "import_solvers") == ["clarabel", "qpsolvers", "scipy.sparse"]


def test_one_place_opens_a_zenoh_session():
    """Every node, the router, the view and replay --bus open their sessions through the
    one factory (bus.zenoh.bus.open_session), so a session's config is made in one place."""
    opened = []
    for path in sorted(p for d in PACKAGE for p in (ROOT / d).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "open"
                    and isinstance(node.func.value, ast.Name) and node.func.value.id == "zenoh"):
                opened.append(str(path.relative_to(ROOT)))
    assert opened == ["bus/zenoh/bus.py"]


def test_no_source_file_is_over_600_lines_and_no_function_over_80():
    """The layout's size rule (a reader takes a module in one sitting, a function in one screen)."""
    long_files, long_functions = [], []
    for path in sorted(p for d in [*PACKAGE, "coopcruise"] for p in (ROOT / d).rglob("*.py")):
        text = path.read_text()
        rel = str(path.relative_to(ROOT))
        if text.count("\n") > 600:
            long_files.append(rel)
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.end_lineno - node.lineno >= 80:
                long_functions.append(f"{rel}:{node.name}")
    assert (long_files, long_functions) == ([], [])
