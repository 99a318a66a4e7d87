"""One run of a sweep, in the process that takes it: its scenario, its engine, its time limit."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

from ...bus.engine.clock import stopwatch
from ...scenarios.load import validate
from .plan import ENGINE_REVISION


@dataclass(frozen=True)
class RunTask:
    """One run of a sweep, as a worker takes it (a local pool's, or a Dask worker's on any host)."""
    name: str  # its log is `<name>.mcap`
    scenario: dict  # resolved, as JSON
    engine: str  # simulate or emulate
    clock: str | None  # emulate's: realtime or lockstep
    timeout_s: float  # its wall-time limit
    out_dir: str | None  # where its log goes; None: a temporary folder, and its bytes come back


@dataclass(frozen=True)
class RunResult:
    """What a worker says of a run."""
    status: str  # ok or failed
    reason: str  # why it failed
    wall_s: float | None
    metrics: dict | None  # those of `coopcruise metrics`; None when no log could be read
    log: bool = False  # a log was written
    mcap: bytes | None = None  # its bytes, for a task without out_dir
    revision: int = ENGINE_REVISION  # the ENGINE_REVISION of the code that ran it (a worker's own)


def failed(reason: str) -> RunResult:
    """A run that could not be made at all (its worker or the cluster lost it)."""
    return RunResult("failed", reason, None, None)


class RunTimeout(Exception):
    pass


class _Deadline:
    """A progress callback that stops a run past its wall-time limit (works in any thread:
    no signal)."""

    def __init__(self, seconds: float):
        self.seconds = seconds
        self.end = stopwatch() + seconds

    def __call__(self, k: int, n: int) -> None:
        self.check(f" (step {k} of {n})")

    def check(self, where: str = "") -> None:
        """The same without the step (an emulation: its ticks are not read for this)."""
        if stopwatch() > self.end:
            raise RunTimeout(f"timeout: not finished after {self.seconds:g} s{where}")


NODE_TIMEOUT_S = 60.0  # an emulated point's nodes give up after this long without a message


def default_timeout(duration_s: float) -> float:
    """Per-run wall-time limit: 600 s plus the run's own length (real time needs it)."""
    return 600.0 + duration_s


def run_point(task: RunTask) -> RunResult:
    """Run one point and seed: the function every worker (process pool or Dask) runs."""
    import tempfile
    import warnings

    with tempfile.TemporaryDirectory(prefix="coopcruise-sweep-") as tmp:
        path = Path(task.out_dir or tmp) / f"{task.name}.mcap"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a solver's warning in every run would bury the progress bar
            res = _run(task, path)
        log = path.exists()
        return replace(res, log=log, mcap=path.read_bytes() if log and not task.out_dir else None)


def _run(task: RunTask, path: Path) -> RunResult:
    from ..metrics import compute_metrics
    from ..runlog import written_run

    t0 = stopwatch()
    status, reason = "ok", ""
    kept = None  # simulate's messages as written, when its log need not be read back
    try:
        sc = validate(task.scenario, f"sweep:{task.name}")
        deadline = _Deadline(task.timeout_s)
        if task.engine == "simulate":
            from ...bus.log.recorder import McapRecorder
            from ..simulate import simulate

            with McapRecorder.to_path(path, keep=True) as rec:
                summary = simulate(sc, rec.write, progress=deadline)
            # the run's messages go with this frame: the run's objects refer to the
            # recorder in cycles, and the collector would have to walk them all to free them
            kept, rec.kept = rec.kept, None
        else:
            from ..emulate import EmulationError, emulate

            try:
                # the point's limit is the deadline, checked without reading the ticks (they
                # cost the run time); the nodes keep their own patience
                summary = emulate(sc, clock=task.clock, out=path, deadline=deadline.check, timeout=NODE_TIMEOUT_S)
            except EmulationError as exn:
                raise _Failed(f"emulate: {exn}") from exn
        if summary.reason not in ("completed", "collided", "uncontrolled"):  # the point's result
            status, reason = "failed", f"{summary.reason}: {summary.detail}".rstrip(": ")
    except (RunTimeout, _Failed) as exn:
        status, reason = "failed", str(exn)
    except Exception as exn:  # noqa: BLE001 - a crash is the point's result, not the sweep's end
        status, reason = "failed", f"crash: {type(exn).__name__}: {_first_line(exn)}"
    metrics = None
    if path.exists():
        try:
            metrics = compute_metrics(written_run(path, kept, warn=lambda line: None))
        except Exception as exn:  # noqa: BLE001 - an unreadable log is the run's failure too
            if status == "ok":
                status, reason = "failed", f"metrics: {type(exn).__name__}: {_first_line(exn)}"
    return RunResult(status, reason, stopwatch() - t0, metrics)


class _Failed(Exception):
    pass


def _first_line(exn: BaseException) -> str:
    return (str(exn).strip().splitlines() or [""])[0]
