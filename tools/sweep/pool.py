"""The runs of a sweep on this machine: a process pool of forked workers."""

from __future__ import annotations

import os
import signal
import sys
from collections import Counter, deque
from typing import Iterator

from .runner import RunResult, RunTask, failed, run_point


def run_local(tasks: list[RunTask], jobs: int) -> Iterator[tuple[RunTask, RunResult]]:
    """Run the tasks on a process pool of `jobs` workers (see `pool_context`), yielding
    (task, result) as they finish. At most `jobs` are in flight, so a worker that dies
    (the pool breaks) is pinned on the runs it held: they are redone in a new pool, and a
    run that breaks the pool twice is recorded failed."""
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    queue = deque(tasks)
    strikes: Counter = Counter()
    engines = {t.engine for t in tasks}
    while queue:
        pool = ProcessPoolExecutor(max_workers=max(1, min(jobs, len(queue))), mp_context=pool_context(engines),
                                   initializer=_interrupts_off)
        inflight: dict = {}
        broken: list[RunTask] = []
        try:
            while (queue or inflight) and not broken:
                while queue and len(inflight) < jobs:
                    t = queue.popleft()
                    inflight[pool.submit(_run_point_here, t)] = t
                done, _ = wait(inflight, return_when=FIRST_COMPLETED)
                for f in done:
                    t = inflight.pop(f)
                    try:
                        res = f.result()
                    except BrokenProcessPool:
                        broken.append(t)
                        continue
                    except Exception as exn:  # noqa: BLE001
                        res = failed(f"crash: {type(exn).__name__}: {exn}")
                    yield t, res
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
        for t in [*broken, *inflight.values()]:
            strikes[t.name] += 1
            if strikes[t.name] >= 2:
                yield t, failed("crash: its worker process died (twice)")
            else:
                queue.appendleft(t)


def _interrupts_off() -> None:
    """A pool worker between runs lets Ctrl-C pass (the sweep stops the pool): taken while
    idle, it printed a traceback of the worker's wait for work."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _run_point_here(task: RunTask) -> RunResult:
    """`run_point` in a local pool's worker: Ctrl-C interrupts the run (which ends its log
    as interrupted), and is let pass again once it is over."""
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        return run_point(task)
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def pool_context(engines: set[str]):
    """How the pool starts its workers: forked from this process where that is safe
    (Linux, and this process runs no other thread, Python's or native, whose locks a fork
    could copy held: OpenBLAS has one unless it runs one thread, as the CLI has it), after
    importing what the runs of `engines` need, so that a worker starts with it all (and
    shares its pages) instead of importing it all again, as a fresh interpreter (spawn)
    would. Spawn elsewhere."""
    import multiprocessing

    if not _single_threaded():
        return multiprocessing.get_context("spawn")
    from .. import metrics, runlog  # noqa: F401 - every run's
    from ...bus.log import recorder  # noqa: F401
    if "simulate" in engines:
        from .. import simulate  # noqa: F401
    if "emulate" in engines:
        from .. import emulate  # noqa: F401
    sys.stdout.flush()  # a fork copies what is buffered, and each worker would write it again
    sys.stderr.flush()
    return multiprocessing.get_context("fork")


def _single_threaded() -> bool:
    try:
        return sys.platform == "linux" and len(os.listdir("/proc/self/task")) == 1
    except OSError:
        return False
