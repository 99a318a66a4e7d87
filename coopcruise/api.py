"""coopcruise from Python: one call per thing a user does, results as DataFrames and
matplotlib Figures. The command line is a shell over the same functions.

    import coopcruise as cc
    sc = cc.scenario("paper-emu-nonsymmetric", {"network.v2v.delay_ms": 150}, seed=3)
    run = cc.simulate(sc)                       # or cc.emulate(sc, clock="lockstep")
    run.metrics.synchronized, run.states, run.plot("sync")
    run.replay_check().reproduced
    cc.load("runs/x.mcap") == cc.load("runs/x.mcap")
    table = cc.sweep(sc, {"network.v2v.delay_ms": [0, 100, 200]}, seeds=3, jobs=2)

DataFrames need pandas (`pip install coopcruise[notebook]`; `./dev` installs it). A run's
log is its record: a `Run` is read from the log it wrote (or from the messages as
they were written to it), so a `Run` from `simulate` equals `load` of its log. Logs go
where `out` says; without it, to a temporary folder that lives as long as the `Run` (keep
it with `Run.save`).
"""

from __future__ import annotations

import shutil
import tempfile
import weakref
from collections.abc import Iterable, Mapping, Sequence
from functools import cached_property
from pathlib import Path
from typing import Any

from .bus.log.recorder import LoggedMessage, McapRecorder, segments
from .bus.wire.messages import RunMeta
from .scenarios.load import ScenarioError, load_scenario, preset_names
from .scenarios.schema import Scenario

__all__ = ["Run", "ScenarioError", "emulate", "load", "presets", "scenario", "simulate", "sweep"]

DEFAULT_SCENARIO = "paper-emu-nonsymmetric"


def presets() -> list[str]:
    """The names of the scenarios that come with coopcruise."""
    return preset_names()


def scenario(ref: str = DEFAULT_SCENARIO, overrides: Mapping[str, Any] | Iterable[str] = (),
             seed: int | None = None) -> Scenario:
    """A validated scenario: a preset's name or a TOML file, with `overrides` (a mapping of
    dotted paths to values, or `--set`-style `path=value` strings) and the network `seed`.
    A bad value raises `ScenarioError`, one line naming the field."""
    return load_scenario(ref, overrides, seed)


class Run:
    """One run, read from its log: what `coopcruise metrics`, `export`, `plot` and `replay
    --check` show of it, as Python values. Equal runs hold the same messages."""

    def __init__(self, path: str | Path, messages: list[LoggedMessage] | None = None, _temporary: Path | None = None,
                 summary=None):
        self.path = Path(path)
        self._given = messages
        self.summary = summary  # what the engine said of a run it made (steps, end, wall time), else None
        if _temporary is not None:  # the folder goes with the last reference to this run
            self._finalizer = weakref.finalize(self, shutil.rmtree, str(_temporary), True)

    def __repr__(self) -> str:
        return f"Run({str(self.path)!r}, scenario={self.scenario.name!r}, controller={self.scenario.controller.kind!r})"

    def __eq__(self, other) -> bool:
        return isinstance(other, Run) and self.messages == other.messages

    __hash__ = None

    @cached_property
    def _read(self) -> tuple[list, RunMeta, Scenario]:
        from .tools.runlog import read_kept, read_run

        return read_run(self.path) if self._given is None else read_kept(self.path, self._given)

    @property
    def messages(self) -> list[LoggedMessage]:
        """Every logged message, in log order."""
        return self._read[0]

    @property
    def scenario(self) -> Scenario:
        """The scenario the run ran (from its run/meta)."""
        return self._read[2]

    @property
    def run_id(self) -> str:
        return self._read[1].header.run_id

    @property
    def engine(self) -> str:
        """simulate or emulate."""
        return self._read[1].engine

    @property
    def clock(self) -> str:
        """virtual, lockstep or realtime."""
        return self._read[1].clock

    @cached_property
    def data(self):
        """The run as numpy arrays (`coopcruise.tools.rundata.RunData`): what metrics and
        the figures are computed from."""
        from .tools.rundata import run_data

        return run_data(str(self.path), *self._read)

    @cached_property
    def metrics(self):
        """The figures of `coopcruise metrics` (`coopcruise.tools.metrics.Metrics`)."""
        from .tools.metrics import Metrics, compute_metrics

        return Metrics(**compute_metrics(self.data))

    @cached_property
    def _tables(self) -> dict:
        from .tools.export import tables

        return tables(self.messages)

    def table(self, name: str):
        """One of the tables of `coopcruise export` (states, commands, plans, network) as a
        pandas DataFrame, with the columns and types of its Parquet file."""
        import pyarrow as pa

        from .tools.export import SCHEMAS

        if name not in SCHEMAS:
            raise ValueError(f"table {name!r}: one of {', '.join(SCHEMAS)}")
        return pa.Table.from_pydict(self._tables[name].columns, schema=SCHEMAS[name]).to_pandas()

    @property
    def states(self):
        """One row per plant state: step, t, vehicle, s, v, speed, gap, u_applied."""
        return self.table("states")

    @property
    def commands(self):
        """One row per command: step, t, vehicle, u, sender, seq."""
        return self.table("commands")

    @property
    def plans(self):
        """One row per plan: step, t, vehicle, u0, psi, beta, status, certificate, ..."""
        return self.table("plans")

    @property
    def network(self):
        """One row per network event: what the network model did to each message."""
        return self.table("network")

    def plot(self, name: str | None = None):
        """The figures of `coopcruise plot`: one matplotlib Figure by name (sync, gaps,
        cost, control, disagreement, network), or all of them by name."""
        from .tools.plots import run_figures

        figs = run_figures(self.data)
        if name is None:
            return figs
        if name not in figs:
            for fig in figs.values():
                _close(fig)
            raise ValueError(f"figure {name!r}: this run has {', '.join(figs)}")
        for stem, fig in figs.items():
            if stem != name:
                _close(fig)
        return figs[name]

    def replay_check(self, vehicle: int | None = None, from_step: int = 0, controller: str | None = None):
        """`coopcruise replay --check`: every decision made again from its recorded inputs
        (with another `controller`: the counterfactual). `.reproduced` says whether they
        all came out the same; `.summary()` is the command's `--json`."""
        from .tools.replay import check

        return check(self.scenario, self.run_id, self.messages, vehicle=vehicle, from_step=from_step,
                     controller=controller)

    def save(self, dest: str | Path) -> Path:
        """Keep the log at `dest` (every segment of it); the run reads from there on."""
        dest = Path(dest)
        dest.parent.mkdir(parents=True, exist_ok=True)
        files = segments(self.path)
        for i, f in enumerate(files):
            shutil.copyfile(f, dest if i == 0 else dest.with_name(f"{dest.stem}{f.name[len(self.path.stem):]}"))
        self.path = dest
        return dest


def _close(fig) -> None:
    import matplotlib.pyplot as plt

    plt.close(fig)


def _out(sc: Scenario, out: str | Path | None) -> tuple[Path, Path | None]:
    """Where a run's log goes, and the temporary folder that holds it (None: kept)."""
    if out is not None:
        path = Path(out)
        path.parent.mkdir(parents=True, exist_ok=True)
        return path, None
    tmp = Path(tempfile.mkdtemp(prefix="coopcruise-"))
    return tmp / f"{sc.name}.mcap", tmp


def simulate(sc: Scenario | str, out: str | Path | None = None, progress=None, run_id: str | None = None) -> Run:
    """Run a scenario in one process in virtual time (`coopcruise simulate`); the log goes
    to `out` (default: a temporary file). `progress(step, steps)` is called every step."""
    from .tools.simulate import simulate as run

    sc = scenario(sc) if isinstance(sc, str) else sc
    path, tmp = _out(sc, out)
    with McapRecorder.to_path(path, keep=True) as rec:  # the run as written: not read back
        summary = run(sc, rec.write, run_id=run_id, progress=progress)
    return Run(path, rec.kept, _temporary=tmp, summary=summary)


def emulate(sc: Scenario | str, clock: str = "realtime", out: str | Path | None = None, timeout: float = 60.0,
            keys: bool | str | Path = True, restart: int = 0, progress=None, run_id: str | None = None,
            view_port: int | None = None) -> Run:
    """Run a scenario with every node its own process on Zenoh (`coopcruise emulate`):
    `clock` realtime (the plant ticks every dt of wall time) or lockstep (a barrier per
    period in virtual time: equal to `simulate`). `keys`: True (fresh credentials and
    access rules for the run), a folder of them, or False; `restart`: how many times an
    agent that dies is started again; `view_port`: serve the run live to Foxglove. Raises
    `coopcruise.tools.emulate.EmulationError` (one line) when the run cannot be had."""
    from .tools.emulate import emulate as run

    if clock not in ("realtime", "lockstep"):
        raise ValueError(f"clock {clock!r}: realtime or lockstep")
    sc = scenario(sc) if isinstance(sc, str) else sc
    path, tmp = _out(sc, out)
    summary = run(sc, clock=clock, out=path, run_id=run_id, progress=progress, timeout=timeout, keys=keys,
                  restart=restart, view_port=view_port)
    return Run(summary.out, _temporary=tmp, summary=summary)


def load(path: str | Path) -> Run:
    """A run from its log (a continued log's segments included); `coopcruise.tools.runlog.
    LogError` (one line) for a file that is not one."""
    run = Run(path)
    run.messages  # noqa: B018 - read now: a bad file fails here, not on first use
    return run


def _scenario_ref(sc: Scenario | str, tmp: str) -> str:
    """What a sweep's plan loads: a preset name or file as given, or a Scenario written
    resolved into `tmp` (as the launcher hands it to its nodes)."""
    if not isinstance(sc, Scenario):
        return sc
    ref = Path(tmp) / f"{sc.name}.json"
    ref.write_text(sc.model_dump_json())
    return str(ref)


def sweep(sc: Scenario | str, axes: Mapping[str, Sequence[Any]], seeds: int = 1, jobs: int | None = None,
          out: str | Path | None = None, engine: str = "simulate", clock: str | None = None,
          scheduler: str | None = None, timeout: float | None = None, progress: bool = True):
    """Every point of the grid `axes` (dotted path -> values) and seed a run, on `jobs`
    local processes or the Dask `scheduler` (`coopcruise sweep`); the table of
    `metrics.csv` as a pandas DataFrame, one row per run. `out`: the sweep's folder (logs,
    figures, report.md; a rerun resumes); default a temporary one, gone afterwards.
    `progress`: a progress line on stderr."""
    import json

    import pandas as pd

    from .tools.sweep import SweepError, plan_sweep, run_sweep

    if not axes:
        raise ValueError("sweep: give at least one axis (dotted path -> values)")
    sets = []
    for path, values in axes.items():
        if isinstance(values, (str, bytes)) or not isinstance(values, Sequence) or not values:
            raise ValueError(f"sweep: {path}: a list of values")
        sets.append(f"{path}=" + ",".join(json.dumps(v) for v in values))
    with tempfile.TemporaryDirectory(prefix="coopcruise-sweep-") as tmp:
        ref = _scenario_ref(sc, tmp)
        folder = Path(out) if out is not None else Path(tmp) / "sweep"
        try:
            plan = plan_sweep(ref, sets, seeds=seeds, engine=engine, clock=clock)
            run_sweep(plan, str(folder), jobs=jobs, scheduler=scheduler, timeout=timeout, quiet=not progress)
        except SweepError as exn:
            raise ValueError(f"sweep: {exn}") from None
        table = pd.read_csv(folder / "metrics.csv")
    table.attrs["folder"] = str(folder) if out is not None else None
    return table


def string_stability(sc: Scenario | str, freqs: Sequence[float] | str, amplitude: float = 1.0, jobs: int | None = None,
                     out: str | Path | None = None, engine: str = "simulate", clock: str | None = None,
                     scheduler: str | None = None, transient_s: float = 20.0, cycles: float = 4.0,
                     progress: bool = True):
    """The leader's sine of `amplitude` m/s at each frequency of `freqs` (Hz: a list, or
    `START:STOP:STEP`) as a sweep (`coopcruise string-stability`); `|Gamma_i(jw)|` vehicle to
    vehicle as a pandas DataFrame (gains.csv: freq_hz, signal, pair, gain, phase_deg), with
    `attrs["peaks"]` (per signal and pair: the peak and where), `attrs["stable"]` (every peak
    at most 1; None when a run failed) and `attrs["folder"]`. `out`: the folder (report.md,
    magnitude.png, the runs); default a temporary one, gone afterwards."""
    import pandas as pd

    from .tools.string_stability import run_string_stability
    from .tools.sweep import SweepError

    text = freqs if isinstance(freqs, str) else ",".join(repr(float(f)) for f in freqs)
    with tempfile.TemporaryDirectory(prefix="coopcruise-ss-") as tmp:
        ref = _scenario_ref(sc, tmp)
        folder = Path(out) if out is not None else Path(tmp) / "ss"
        try:
            res = run_string_stability(ref, text, folder, amplitude=amplitude, engine=engine, clock=clock,
                                       jobs=jobs, scheduler=scheduler, transient_s=transient_s, cycles=cycles,
                                       quiet=not progress)
        except SweepError as exn:
            raise ValueError(f"string_stability: {exn}") from None
        table = pd.read_csv(folder / "gains.csv")
    table.attrs.update(peaks=res.peaks, stable=res.stable, folder=str(folder) if out is not None else None)
    return table
