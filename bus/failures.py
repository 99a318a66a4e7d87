"""How a run fails, as the coordinator, the launcher and a sweep's points say it (no
Zenoh here: a simulated sweep imports it)."""

from __future__ import annotations

from pathlib import Path


class RunFailed(RuntimeError):
    """The run could not start or complete; the message is one line."""

    logs: Path | None = None  # where the launcher kept the nodes' output, for whoever looks into it


class StartFailed(RunFailed):
    """The nodes did not all come up and acknowledge the start (a launcher may retry)."""
