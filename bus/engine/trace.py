"""Where a lockstep window's time goes: with COOPCRUISE_TRACE=DIR, the plant and every
agent stamp the moments of each window on the monotonic clock (one clock for every
process of the machine) and write them to DIR/<node>.json when they end;
`window_split` turns them into the split `bench emulate` reports. Off (no stamp taken)
without the variable.

Stamps: the plant's `publish` (it starts sending window k's states) and `dones` (every
agent has reported window k); an agent's
`go` (window k may run), `stepped` (its events of window k are done), `sent` (its last
command of k is out).
"""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path

from ...settings import settings

ENV = "COOPCRUISE_TRACE"


class Trace:
    def __init__(self, name: str):
        folder = settings("trace").trace  # read when the node starts (a fork's environment is its own)
        self.path = Path(folder) / (name.replace("/", "-") + ".json") if folder else None
        self.stamps: list[tuple[str, int, float]] = []

    def mark(self, event: str, k: int) -> None:
        if self.path is not None:
            self.stamps.append((event, k, time.perf_counter()))

    def __enter__(self) -> "Trace":
        return self

    def __exit__(self, *exc) -> None:
        """Write the stamps (those of a node that failed too)."""
        if self.path is not None:
            self.path.write_text(json.dumps(self.stamps))


def window_split(folder: str | Path) -> dict[str, float]:
    """Per-window medians (ms) over the windows every node stamped whole: `window_ms`
    (one publish to the next), `to_agents_ms` (publish to the last agent's go),
    `step_ms` (the slowest agent's go to stepped), `to_plant_ms` (the last command sent
    to the plant having every done), `plant_ms` (dones to the next publish: the commands,
    the integration and the states)."""
    nodes = {p.stem: _by_window(json.loads(p.read_text())) for p in Path(folder).glob("*.json")}
    plant = nodes.pop("plant", None)
    agents = list(nodes.values())
    if plant is None or not agents:
        return {}
    ks = [k for k in plant if k + 1 in plant and "dones" in plant[k] and "publish" in plant[k + 1]
          and all({"go", "stepped", "sent"} <= a.get(k, {}).keys() for a in agents)]
    if not ks:
        return {}

    def median(xs: list[float]) -> float:
        return statistics.median(xs) * 1e3

    return {
        "window_ms": median([plant[k + 1]["publish"] - plant[k]["publish"] for k in ks]),
        "to_agents_ms": median([max(a[k]["go"] for a in agents) - plant[k]["publish"] for k in ks]),
        "step_ms": median([max(a[k]["stepped"] - a[k]["go"] for a in agents) for k in ks]),
        "to_plant_ms": median([plant[k]["dones"] - max(a[k]["sent"] for a in agents) for k in ks]),
        "plant_ms": median([plant[k + 1]["publish"] - plant[k]["dones"] for k in ks]),
        "windows": len(ks),
    }


def _by_window(stamps: list) -> dict[int, dict[str, float]]:
    out: dict[int, dict[str, float]] = {}
    for event, k, t in stamps:
        out.setdefault(k, {})[event] = t
    return out
