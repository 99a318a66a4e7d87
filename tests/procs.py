"""What a process on the host can see of a running emulation: its nodes' command lines
(every node runs `coopcruise node <role> --run-id ID ... --listen EP`, or is forked warm
with that as its title)."""

from __future__ import annotations

import time
import uuid


def run_id(stem: str) -> str:
    """A run id no other run on the host has: a test that finds its nodes by their run id
    (`nodes`) must not find another test run's, as it would where two suites run at once."""
    return f"{stem}-{uuid.uuid4().hex[:8]}"


def nodes(run_id: str) -> dict[str, tuple[int, list[str]]]:
    """name (plant, agent/<i>, recorder) -> (pid, argv) of the run's node processes now."""
    from coopcruise.tools.soak import node_processes

    return node_processes(run_id)


def wait_for_node(run_id: str, name: str, timeout: float = 30.0) -> tuple[int, list[str]]:
    """(pid, argv) of node `name` of the run, once its process is there."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        found = nodes(run_id).get(name)
        if found is not None:
            return found
        time.sleep(0.05)
    raise AssertionError(f"no {name} process of run {run_id}")


def endpoint(argv: list[str]) -> str:
    """The endpoint a node listens on."""
    return argv[argv.index("--listen") + 1]
