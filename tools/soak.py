"""`coopcruise bench soak`: a long real-time run (one hour by default) at N = 4, with v2v
delay, jitter and loss, reported as what a long run must not do: miss deadlines, tick
late, lose messages outside the network model, or grow in memory.

* `lost_in_log`: messages a node's bye says it sent that the log does not hold (the
  recorder receives on an ideal link: every one should be there).
* `lost_at_receivers`: networked messages that never reached a receiver which subscribes
  to them: on a link the model shapes, every delivery has a network event (delivered or
  dropped by the model), so a (receiver, message) pair without one was lost by the bus.
* `memory_mb`: each node's resident memory at the first sample after the warm-up (a tenth
  of the run, at most a minute) and at the last before the end (`/proc/<pid>/status`).
"""

from __future__ import annotations

import os
import platform
import shutil
import tempfile
import threading
from pathlib import Path

from ..agents.platoon import build_platoon
from ..bus.engine.clock import stopwatch
from ..bus.wire import topics
from ..bus.wire.messages import Bye, NetEvent, Plan, PlantState
from ..scenarios.schema import Scenario

SAMPLE_S = 5.0  # how often each node's memory is read
NETWORK = ["network.v2v.delay_ms=40", "network.v2v.jitter_ms=10", "network.v2v.loss=0.02"]  # the soak's own default


def node_processes(run_id: str) -> dict[str, tuple[int, list[str]]]:
    """name (plant, agent/<i>, recorder) -> (pid, argv) of the run's node processes now
    (every node runs `coopcruise node <role> --run-id ID ...`, or is forked warm with that
    as its title)."""
    out = {}
    for pid in os.listdir("/proc"):
        try:
            argv = [a.decode() for a in Path(f"/proc/{pid}/cmdline").read_bytes().rstrip(b"\0").split(b"\0")]
        except (OSError, ValueError):
            continue
        if len(argv) == 1:
            argv = argv[0].split()
        if "node" not in argv or run_id not in argv or argv.index("node") + 1 >= len(argv):
            continue
        role = argv[argv.index("node") + 1]
        name = f"agent/{argv[argv.index('--vehicle') + 1]}" if role == "agent" and "--vehicle" in argv else role
        out[name] = (int(pid), argv)
    return out


def rss_mb(pid: int) -> float | None:
    """A process's resident memory (MB), None once it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


class MemorySampler(threading.Thread):
    """Reads every node's memory every SAMPLE_S: keeps, per node, the first sample after
    `warmup_s` and the latest."""

    def __init__(self, run_id: str, warmup_s: float):
        super().__init__(daemon=True)
        self.run_id, self.warmup_s = run_id, warmup_s
        self.first: dict[str, float] = {}
        self.last: dict[str, float] = {}
        self._done = threading.Event()

    def run(self) -> None:
        t0 = stopwatch()
        while not self._done.wait(SAMPLE_S):
            if stopwatch() - t0 < self.warmup_s:
                continue
            pids = {name: pid for name, (pid, _argv) in node_processes(self.run_id).items()}
            for name, pid in {**pids, "coordinator": os.getpid()}.items():  # (the launcher runs it)
                mb = rss_mb(pid)
                if mb is not None:
                    self.first.setdefault(name, mb)
                    self.last[name] = mb

    def stop(self) -> dict[str, list[float]]:
        self._done.set()
        self.join()
        return {n: [round(self.first[n], 1), round(self.last[n], 1)] for n in sorted(self.first)}


def lost(scenario: Scenario, msgs) -> tuple[int, int]:
    """(lost_in_log, lost_at_receivers) of a run's logged messages (the module's doc)."""
    seqs: dict[str, set[int]] = {}
    sent: dict[str, int] = {}
    heard: set[tuple[str, str, int]] = set()
    networked: list[tuple[str, int, object]] = []
    for lm in msgs:
        m = lm.msg
        seqs.setdefault(lm.topic, set()).add(m.header.seq)
        if isinstance(m, Bye):
            for topic, last in m.sent.items():
                sent[topic] = max(sent.get(topic, -1), last)
        elif isinstance(m, NetEvent):
            heard.add((m.receiver, m.topic, m.msg_seq))
        elif isinstance(m, (Plan, PlantState)):
            networked.append((lm.topic, m.header.seq, m))
    in_log = sum(last + 1 - len(seqs.get(t, ())) for t, last in sent.items()
                 if "/hello" not in t and "/clock/" not in t)
    platoon = build_platoon(scenario)
    readers = {j: [topics.agent(i) for i in range(scenario.n_vehicles) if j in platoon.reads(i)]
               for j in range(scenario.n_vehicles)}
    at_receivers = 0
    if not scenario.network.v2v.is_ideal:
        at_receivers = sum((r, topic, seq) not in heard for topic, seq, m in networked if isinstance(m, Plan)
                           for r in readers[m.vehicle])
    return in_log, at_receivers


def bench_soak(scenario: Scenario, keep: Path | None = None, progress=None) -> dict:
    """One real-time run of the scenario, reported as the module's doc says; `keep`: where
    its log goes (default: a temporary folder, removed)."""
    from ..bus.log.recorder import read_segments
    from ..bus.run import new_run_id
    from .emulate import EmulationError, emulate
    from .metrics import compute_metrics

    run_id = new_run_id()
    with tempfile.TemporaryDirectory(prefix="coopcruise-soak-") as tmp:
        out = keep if keep is not None else Path(tmp) / "soak.mcap"
        sampler = MemorySampler(run_id, warmup_s=min(60.0, scenario.duration_s / 10))
        sampler.start()
        try:
            s = emulate(scenario, clock="realtime", out=out, run_id=run_id, progress=progress, timeout=60)
        except EmulationError as exn:  # what the nodes said outlives the temporary folder
            logs = out.with_suffix(".logs")
            if keep is None and logs.exists():
                kept = Path.cwd() / f"soak-{run_id}.logs"
                shutil.copytree(logs, kept)
                raise EmulationError(f"{exn} (the nodes' output: {kept})") from None
            raise
        finally:
            memory = sampler.stop()
        m = compute_metrics(s.run_data())
        in_log, at_receivers = lost(scenario, read_segments(out))
    keys = ("end_reason", "synchronized", "deadline_misses", "tick_error_ms_p99", "tick_error_ms_max",
            "bus_latency_ms_p50", "bus_latency_ms_p99", "messages_rejected")
    return {
        "scenario": scenario.name, "n_vehicles": scenario.n_vehicles, "duration_s": scenario.duration_s,
        "run_wall_s": s.run_s, **{k: m[k] for k in keys},
        "lost_in_log": in_log, "lost_at_receivers": at_receivers,
        "memory_mb": memory,
        "memory_growth_mb": round(max((b - a for a, b in memory.values()), default=0.0), 1),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}",
    }
