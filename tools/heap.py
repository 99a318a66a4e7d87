"""The cyclic collector, paused where a block only allocates what it keeps."""

from __future__ import annotations

import gc
from contextlib import contextmanager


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
