"""Hypothesis's settings for the suite: a fixed number of examples, derandomised, so the
suite gives the same verdict on every run, and its storage outside the checkout; and the
fixtures more than one module uses (Zenoh sessions on loopback, a Dask cluster)."""

from __future__ import annotations

import atexit
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings
from hypothesis.configuration import set_hypothesis_home_dir

settings.register_profile(
    "coopcruise", max_examples=40, deadline=None, derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "coopcruise"))


# What Hypothesis stores (its constants cache) goes to a temporary folder of the session's
# own, removed at its end, not into the checkout; so does a test's own Python process's.
_HYPOTHESIS_HOME = tempfile.mkdtemp(prefix="coopcruise-hypothesis-")
set_hypothesis_home_dir(_HYPOTHESIS_HOME)
os.environ["HYPOTHESIS_STORAGE_DIRECTORY"] = _HYPOTHESIS_HOME
atexit.register(shutil.rmtree, _HYPOTHESIS_HOME, True)


# What a test needs beyond this process's Python, each tier needing what the one before it
# does: `zenoh` (a Zenoh session in this process), `procs` (processes of its own: nodes,
# commands, a pool), `docker` (a Docker engine). A test with none of these marks is pure.
# `./dev test --tier pure|zenoh|procs|docker` runs one tier; a test that does more than
# its marks say fails here.


@pytest.fixture(autouse=True)
def _held_to_its_tier(request, monkeypatch):
    marks = {m.name for m in request.node.iter_markers()}
    if not marks & {"procs", "docker"}:
        def no_process(*args, **kwargs):
            raise AssertionError(f"{request.node.nodeid} starts a process: mark it `procs`")

        import multiprocessing.process

        monkeypatch.setattr(subprocess.Popen, "__init__", no_process)
        monkeypatch.setattr(multiprocessing.process.BaseProcess, "start", no_process)
        monkeypatch.setattr(os, "fork", no_process)
    if not marks & {"zenoh", "procs", "docker"}:
        import zenoh

        def no_session(*args, **kwargs):
            raise AssertionError(f"{request.node.nodeid} opens a Zenoh session: mark it `zenoh`")

        monkeypatch.setattr(zenoh, "open", no_session)


@pytest.fixture
def two_sessions():
    """Two Zenoh sessions in this process, the second connected to the first on loopback."""
    import zenoh

    from coopcruise.bus.zenoh.bus import ZenohEndpoints, free_ports, zenoh_config

    port = free_ports(1)[0]
    a = zenoh.open(zenoh_config(ZenohEndpoints(listen=(f"tcp/127.0.0.1:{port}",), gossip=False)))
    b = zenoh.open(zenoh_config(ZenohEndpoints(connect=(f"tcp/127.0.0.1:{port}",), gossip=False)))
    yield a, b
    b.close()
    a.close()


def _dask_cli(role: str) -> list[str]:
    exe = Path(sys.executable).parent / "dask"
    return [str(exe), role] if exe.exists() else [sys.executable, "-m", f"distributed.cli.dask_{role}"]


@pytest.fixture
def dask_cluster(tmp_path):
    """A Dask scheduler and two workers, each a process of its own on loopback; every one
    of them is stopped at the end."""
    from distributed import Client

    info = tmp_path / "scheduler.json"
    procs = [subprocess.Popen([*_dask_cli("scheduler"), "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                               "--scheduler-file", str(info)], cwd=tmp_path,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        for i in range(2):
            procs.append(subprocess.Popen([*_dask_cli("worker"), "--scheduler-file", str(info), "--nthreads", "1",
                                           "--no-nanny", "--no-dashboard", "--name", f"w{i}", "--local-directory",
                                           str(tmp_path / f"w{i}")], cwd=tmp_path,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        with Client(scheduler_file=str(info), timeout=60, set_as_default=False) as client:
            client.wait_for_workers(2, timeout=120)
            assert len(client.scheduler_info()["workers"]) == 2
        address = json.loads(info.read_text())["address"]
        yield address, procs
    finally:  # the workers first: one that loses its scheduler waits to reconnect
        for p in reversed(procs):
            p.terminate()
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
