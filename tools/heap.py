"""The cyclic collector, settled for a process that runs a run's loop."""

from __future__ import annotations

import gc
from contextlib import contextmanager


def settle_heap() -> None:
    """Collect, then exempt what is alive from the cyclic collector for good
    (`gc.freeze`): the imports' objects, which a run's collections would otherwise walk
    again and again; and collect the youngest generation every 20,000 allocations
    instead of 700 (a run makes few cycles; what it saves: docs/benchmarks.md). For a
    process that runs simulations (the CLI, a sweep's worker, the bench), before each
    run, and for every node at its start; not for a library call."""
    gc.collect()
    gc.freeze()
    gc.set_threshold(20_000, *gc.get_threshold()[1:])


@contextmanager
def collector_paused():
    """No cyclic collection while the block runs (then as before): for a block that only
    allocates what it keeps and makes no cycles, such as parsing a log's messages, whose
    every young-generation collection would walk all that it has parsed so far."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()
