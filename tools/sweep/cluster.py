"""The runs of a sweep on a Dask cluster."""

from __future__ import annotations

import os
from typing import Iterator

from .grid import SweepError
from .runner import RunResult, RunTask, _first_line, failed, run_point


DASK_CONNECT_S = 10.0  # to reach the scheduler


DASK_WORKER_S = 60.0  # for a first worker to join it


def _check_address(address: str) -> None:
    """A scheduler's address is [PROTOCOL://]HOST:PORT, as Dask parses it (SweepError
    otherwise, before any wait)."""
    from distributed.comm.addressing import get_address_host_port

    try:
        get_address_host_port(address if "://" in address else f"tcp://{address}")
    except ValueError:
        raise SweepError(f"--scheduler {address}: not an address: give tcp://HOST:PORT") from None


def connect_dask(address: str):
    """A `distributed.Client` of the cluster at `address`, once it has a worker; SweepError
    (one line) when there is no scheduler there or no worker joins in time."""
    from distributed import Client

    wait_s = DASK_WORKER_S
    try:
        client = Client(address, timeout=DASK_CONNECT_S, set_as_default=False)
    except (OSError, TimeoutError) as exn:
        raise SweepError(f"--scheduler {address}: cannot connect: {_first_line(exn)}") from None
    try:
        client.wait_for_workers(1, timeout=wait_s)
    except TimeoutError:
        client.close()
        raise SweepError(f"--scheduler {address}: no worker joined the cluster within {wait_s:g} s") from None
    return client


def run_dask(tasks: list[RunTask], client) -> Iterator[tuple[RunTask, RunResult]]:
    """Run the tasks on the Dask cluster of `client`, yielding (task, result) as they
    finish; each result carries its log's bytes (the workers may be on other hosts). Dask
    reruns a task whose worker died on another one; a task it gives up on is failed."""
    from distributed import as_completed

    futures = {client.submit(run_point, t, pure=False, key=f"coopcruise-sweep-{t.name}-{os.urandom(4).hex()}"): t
               for t in tasks}
    try:
        for f in as_completed(list(futures), loop=client.loop):
            t = futures.pop(f)
            try:
                res = f.result()
            except Exception as exn:  # noqa: BLE001 - the cluster lost the task (KilledWorker, ...)
                res = failed(f"crash: {type(exn).__name__}: {_first_line(exn)}")
            f.release()
            yield t, res
    finally:
        if futures:
            client.cancel(list(futures))
