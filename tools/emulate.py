"""`coopcruise emulate`: the launcher. Starts a recorder, a plant and one agent per
vehicle, each its own process on Zenoh, runs the coordinator (the run protocol,
`bus.coordinator`) in its own process, supervises them, and stops every process it
started. The children get no scenario: they run the one the coordinator sends.

* No router or other service: every node (the launcher's coordinator too) listens on its
  own free loopback port and connects to all the others, in peer mode, multicast
  scouting off.
* Identities: every node authenticates with credentials made for this run (a private
  folder of the launcher's), checks its peers against them and applies the access rules
  of `bus.zenoh.access`; a process without them cannot join.
* Supervision: a child that dies is reported by name with its exit status and the others
  are stopped; Ctrl-C or SIGTERM stops them all cleanly (the recorder finishes the MCAP
  file); every child gets SIGTERM from the kernel if the launcher itself dies.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
from dataclasses import dataclass, field
from pathlib import Path

from ..bus.wire import topics
from ..bus.zenoh.access import roles, write_keys
from ..bus.engine.clock import RunClock, stalls_count, stopwatch
from ..bus.coordinator import NAME, RunFailed, StartFailed, close, coordinate, keys
from ..bus.run import new_run_id, node_names
from ..bus.zenoh import presence
from ..bus.zenoh.runtime import NodeRuntime
from ..bus.zenoh.bus import ZenohBus, ZenohEndpoints, free_ports, open_session
from ..scenarios.schema import Scenario
from ..settings import settings

PIN_SWITCH = "COOPCRUISE_PIN"  # settings().pin: 0, no agent pinned to a processor in lockstep (agent_cpus)
from . import starter
from .rundata import RunData
from .runlog import default_log, load_run
from .starter import die_with_parent

EmulationError = RunFailed  # a child failed or the run could not complete (one line)
_StartFailed = StartFailed  # the nodes did not all come up and start: the launch is redone

START_ATTEMPTS = 3
USAGE_STATUS = 2  # a node's bad input (one line): launching again would not help
# lockstep: the recorder takes what the run's processes leave of the processors (its log is
# in virtual time, so when it writes changes nothing in it: docs/benchmarks.md)
RECORDER_NICE = 19
RECORDER_FINISH_S = 2.0  # a failed run: how long the recorder may take to finish the log on the coordinator's word
# how a node is started (forked warm where it can be); -P: not from a `coopcruise` folder
# that happens to be in the directory the command was typed in
CLI = [sys.executable, "-P", "-m", "coopcruise.tools.cli"]


@dataclass
class EmulateSummary:
    run_id: str
    steps: int
    reason: str
    detail: str
    wall_s: float
    startup_s: float  # launch until run/meta (processes up, mesh verified)
    out: str
    run_s: float = 0.0  # run/meta until run/end: the run itself
    pids: dict[str, int] = field(default_factory=dict)
    attempts: int = 1  # launches it took (a start not acknowledged in time is relaunched)
    restarts: dict[str, int] = field(default_factory=dict)  # nodes that died and were started again
    _run: RunData | None = field(default=None, init=False, repr=False, compare=False)

    def run_data(self) -> RunData:
        """The run its log holds (every segment), read once."""
        if self._run is None:
            self._run = load_run(self.out)
        return self._run


def _restartable(name: str) -> bool:
    """Nodes `--restart` starts again: an agent (it rejoins the run) and the recorder (it
    continues the log in a new segment)."""
    return name == "recorder" or name.startswith("agent/")


class _Children:
    def __init__(self, logdir: Path, keys: Path | None = None, restarts: int = 0, say=None,
                 leave_behind: bool = False):
        self.logdir = logdir
        self.keys = keys
        self.procs: dict[str, subprocess.Popen] = {}
        self.argv: dict[str, list[str]] = {}
        self.restarts_left = restarts  # per agent (real time) and for the recorder
        self.restarted: dict[str, int] = {}
        self.nice: dict[str, int] = {}
        self.cpus: dict[str, list[int] | None] = {}
        self.say = say or (lambda line: None)
        self.left_behind: list[str] | None = [] if leave_behind else None  # lockstep: agents the run went on without

    def start(self, name: str, argv: list[str], nice: int = 0, cpus: list[int] | None = None,
              solvers: bool = False) -> None:
        """`cpus`: the only processors it (and every thread it starts) may run on;
        `solvers`: it needs the solvers' backends imported at its start (a real-time agent)."""
        again = name in self.argv  # a restart: its output goes on in the same file
        self.argv[name] = argv
        self.nice[name] = nice
        self.cpus[name] = cpus
        log = (self.logdir / (name.replace("/", "-") + ".log")).open("ab" if again else "wb")
        env = {**os.environ, "COOPCRUISE_ZENOH_GOSSIP": "0"}
        env.pop("COOPCRUISE_ZENOH_KEYS", None)
        if self.keys is not None:
            env["COOPCRUISE_ZENOH_KEYS"] = str(self.keys)

        if starter.enabled() and argv[:len(CLI)] == CLI:  # forked warm (tools.starter)
            try:
                self.procs[name] = starter.shared(solvers).start(argv[len(CLI):], env, str(log.name), append=True,
                                                                 nice=nice, cpus=cpus)
                log.close()
                return
            except starter.StarterGone as exn:  # started cold instead
                self.say(f"{exn}; starting {name} as a process of its own")

        def setup() -> None:
            die_with_parent()
            if nice:
                os.nice(nice)
            if cpus:
                os.sched_setaffinity(0, cpus)

        self.procs[name] = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                            preexec_fn=setup, env=env)

    def check(self, error: type[Exception]) -> None:
        """Restart an agent or the recorder that died while it has restarts left (the agent
        rejoins the running run, the recorder continues the log); in lockstep, leave an
        agent with none left behind (the plant goes on without it); otherwise raise
        `error` naming the first child that exited with a non-zero status."""
        bad = self.failed()
        while bad:
            name, rc = bad
            if _restartable(name) and self.restarted.get(name, 0) < self.restarts_left:
                self.restarted[name] = self.restarted.get(name, 0) + 1
                said = f"{name} exited with status {rc}; restarting it ({self.restarted[name]} of {self.restarts_left})"
                if name == "recorder":  # it sees its file holds the run's beginning and goes on in a new segment
                    self.say(f"{said}: it continues the log in a new segment")
                    self.start(name, self.argv[name], nice=self.nice.get(name, 0), cpus=self.cpus.get(name))
                else:
                    self.say(f"{said}: it rejoins the run")
                    self.start(name, [*self.argv[name], "--rejoin"] if "--rejoin" not in self.argv[name]
                               else self.argv[name], cpus=self.cpus.get(name),
                               solvers=self.left_behind is None)  # real time: the solvers at once
            elif name.startswith("agent/") and self.left_behind is not None:  # (faults.lockstep_dead_s)
                self.say(f"{name} exited with status {rc}; the run goes on without it")
                self.left_behind.append(name)
                del self.procs[name]
            else:
                break
            bad = self.failed()
        if bad:
            last = self.tail(bad[0], 1)
            raise error(f"{bad[0]} exited with status {bad[1]}" + (f": {last}" if last else " (no output)"))

    def failed(self) -> tuple[str, int] | None:
        for name, p in self.procs.items():
            rc = p.poll()
            if rc is not None and rc != 0:
                return name, rc
        return None

    def tail(self, name: str, lines: int = 3) -> str:
        text = (self.logdir / (name.replace("/", "-") + ".log")).read_text(errors="replace").strip().splitlines()
        return " | ".join(text[-lines:])

    def wait_all(self, timeout: float, interrupted=lambda: False, names=None) -> None:
        """Until every child (of `names`) has exited, or `timeout` seconds; `interrupted()`
        true raises KeyboardInterrupt (checked every 0.2 s)."""
        deadline = stopwatch() + timeout
        for p in (p for name, p in self.procs.items() if names is None or name in names):
            while p.poll() is None and stopwatch() < deadline:
                if interrupted():
                    raise KeyboardInterrupt
                try:
                    p.wait(timeout=min(0.2, max(0.01, deadline - stopwatch())))
                except subprocess.TimeoutExpired:
                    pass

    def stop_all(self, grace: float = 10.0) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        t0 = stopwatch()
        for p in self.procs.values():
            try:
                p.wait(timeout=max(0.1, grace - (stopwatch() - t0)))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def emulate(scenario: Scenario, clock: str = "realtime", out: str | Path | None = None, run_id: str | None = None,
            progress=None, timeout: float = 60.0, view_port: int | None = None,
            keys: str | Path | bool = True, restart: int = 0, deadline=None) -> EmulateSummary:
    """Run `scenario` with every node its own process (see the module docstring). With
    `view_port`, a `coopcruise view --run-id` child serves the run live to Foxglove there.
    `keys`: True, fresh credentials and access rules for this run (bus.zenoh.access); a folder,
    those; False, none (any process on the bus may join and publish). `restart`: how many
    times an agent that dies is started again (it rejoins the running run; in lockstep at
    the next window, and one whose restarts are spent is left behind: the plant goes on
    without it). `progress(k, n)` is called on every tick (the coordinator then reads them
    all); `deadline()` at least every 0.2 s while the launch and the run go, without the
    ticks: an exception it raises stops the run (a sweep's wall-time limit)."""
    run_id = run_id or new_run_id()
    out = Path(out or default_log(scenario, run_id)).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    t_start = stopwatch()
    with tempfile.TemporaryDirectory(prefix="coopcruise-") as tmp:
        tmpd = Path(tmp)
        if keys is True:
            key_dir = write_keys(tmpd / "keys", roles(scenario.n_vehicles), tls=False)  # loopback, no router
        else:
            key_dir = Path(keys).resolve() if keys else None
        launch = _Launch(scenario, run_id, clock, out, timeout, key_dir, t_start, progress, deadline)
        names, interrupted = launch.names, launch.interrupted

        def on_signal(signum, frame):
            interrupted.append(signum)

        # Ctrl-C and SIGTERM stop the run cleanly; off the main thread (a Dask worker's
        # task) signals are not this launcher's to take, and its caller stops it
        in_main = threading.current_thread() is threading.main_thread()
        old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)} if in_main else {}
        try:
            for attempt in range(1, START_ATTEMPTS + 1):
                # an explicit full mesh on loopback: every node listens on its own port,
                # fresh ones for every launch attempt (_Launch.node)
                ep = {n: f"tcp/127.0.0.1:{p}" for n, p in zip(names, free_ports(len(names)))}
                kids = _Children(tmpd, key_dir, restart,
                                 say=lambda line: print(f"coopcruise: {line}", file=sys.stderr, flush=True),
                                 leave_behind=clock == "lockstep" and restart > 0)
                try:
                    if view_port is not None:  # a Zenoh peer of every node, not a node of the run's mesh
                        kids.start("view", [*CLI, "view", "--run-id", run_id, "--port", str(view_port),
                                            "--vehicles", str(scenario.n_vehicles),
                                            *(a for n in names for a in ("--connect", ep[n]))])
                    summary = launch.attempt(ep, kids)
                except _StartFailed as exn:
                    bad = kids.failed()
                    kids.stop_all()
                    kept = _keep_logs(tmpd, out.with_suffix(".logs") / f"attempt-{attempt}")
                    if bad is not None and bad[1] == USAGE_STATUS:  # a bad input, not a slow start: no retry
                        raise _kept(EmulationError(str(exn)), kept) from exn
                    if attempt == START_ATTEMPTS:
                        raise _kept(EmulationError(f"{exn}; after {attempt} attempts"), kept.parent) from exn
                    if progress is not None:
                        print(f"coopcruise: start failed ({exn}; logs in {kept}); launching again", file=sys.stderr)
                    continue
                except BaseException as exn:
                    bad = kids.failed()
                    if bad is not None and bad[0] == "plant" and clock == "realtime":
                        # the agents, cut off, stop on the coordinator's word (it gave the run up)
                        kids.wait_all(scenario.faults.plant_silence_periods * scenario.dt + 2.0)
                    kids.stop_all()
                    kept = _keep_logs(tmpd, out.with_suffix(".logs"))
                    if isinstance(exn, RunFailed):
                        _kept(exn, kept)
                    raise
                finally:
                    kids.stop_all()
                summary.restarts = dict(kids.restarted)
                summary.wall_s = stopwatch() - t_start
                summary.attempts = attempt
                return summary
        finally:
            for s, h in old.items():
                signal.signal(s, h)


def agent_cpus(n: int, cpus: list[int] | None = None) -> list[list[int] | None]:
    """Where the n agents of a lockstep run go when the machine has fewer processors than
    agents: each pinned to one, in blocks of neighbours (on two, agents 0 and 1 on the first,
    2 and 3 on the second). Every window wakes all the agents at once; left to move, they
    are shuffled between processors mid-decision, and a decision that comes back to a cold
    cache costs more. Otherwise (or with COOPCRUISE_PIN=0), none is pinned."""
    cpus = sorted(os.sched_getaffinity(0)) if cpus is None else cpus
    if not settings("pin").pin or len(cpus) >= n or len(cpus) < 2:
        return [None] * n
    return [[cpus[i * len(cpus) // n]] for i in range(n)]


def _slow_recorder() -> None:
    print("coopcruise: the run has ended; waiting for the recorder to finish the log (Ctrl-C stops it)",
          file=sys.stderr, flush=True)


def _kept(exn: RunFailed, logs: Path) -> RunFailed:
    """`exn`, saying where the nodes' output is kept (the command prints it; a sweep's
    point does not: on a cluster the folder is gone with the worker's)."""
    exn.logs = logs
    return exn


def _keep_logs(tmpd: Path, dest: Path) -> Path:
    """Copy the children's output (not the scenario file or the keys) to `dest`."""
    shutil.copytree(tmpd, dest, dirs_exist_ok=True, ignore=shutil.ignore_patterns("*.json", "keys"))
    return dest


@dataclass
class _Launch:
    """What every launch attempt of one emulation shares; `attempt` starts the nodes and
    runs the protocol to the end."""
    scenario: Scenario
    run_id: str
    clock: str
    out: Path
    timeout: float  # the nodes' patience, and the launcher's for the log and the exits
    key_dir: Path | None
    t_start: float  # when the emulation began (its start-up counts from there)
    progress: object = None  # progress(k, n) on every tick
    deadline: object = None  # deadline() while it waits (a sweep's wall-time limit)
    interrupted: list[int] = field(default_factory=list)  # the signals taken (Ctrl-C, SIGTERM)

    @property
    def names(self) -> list[str]:
        return node_names(self.scenario.n_vehicles)

    def stopped(self) -> bool:
        return bool(self.interrupted)

    def node(self, kind: str, name: str, ep: dict[str, str], *extra: str) -> list[str]:
        """The command line of node `name` (`coopcruise node <kind>`): it listens on its own
        port and connects to every node started before it, exactly one link per pair (two
        nodes dialling each other at once can lose both links)."""
        names = self.names
        links = ["--listen", ep[name]]
        for other in names[: names.index(name)]:
            links += ["--connect", ep[other]]
        return [*CLI, "node", kind, "--run-id", self.run_id, "--timeout", str(self.timeout), *extra, *links]

    def attempt(self, ep: dict[str, str], kids: _Children) -> EmulateSummary:
        sc, clock, timeout = self.scenario, self.clock, self.timeout
        mine = ZenohEndpoints(mode="peer", listen=(ep[NAME],), gossip=False,
                              keys=str(self.key_dir) if self.key_dir else None)
        with open_session(mine, NAME) as session:  # listening before any child starts
            rc = RunClock()
            bus = ZenohBus(session, rc.now)
            for key in keys(self.run_id, self.progress is not None):  # the ticks only to show progress
                bus.subscribe(key)
            rt = NodeRuntime(bus, self.run_id, NAME, os.getpid())
            here = presence.declare(session, self.run_id, NAME)  # the nodes watch it
            # in lockstep the recorder is off the critical path (the run ends when it has caught
            # up): it yields the CPU to the plant and agents. In real time its receipt times are
            # the latency figures, so it runs at normal priority. The others start at once, not
            # once it listens: nothing but hellos goes out before every node has heard every
            # other (the recorder too: it has subscribed by then), and it asks a publisher it
            # finds for what that one sent before (ZenohBus.subscribe's history)
            kids.start("recorder", self.node("recorder", "recorder", ep, "--out", str(self.out)),
                       nice=RECORDER_NICE if clock == "lockstep" else 0)
            kids.start("plant", self.node("plant", "plant", ep))
            place = agent_cpus(sc.n_vehicles) if clock == "lockstep" else [None] * sc.n_vehicles
            for i in range(sc.n_vehicles):
                a = topics.agent(i)
                kids.start(a, self.node("agent", a, ep, "--vehicle", str(i)), cpus=place[i],
                           solvers=stalls_count(clock))
            started = stopwatch()

            def watch(error) -> None:
                kids.check(error)
                if self.deadline is not None:
                    self.deadline()

            try:
                outcome = coordinate(sc, self.run_id, clock, rt, rc, self.names, timeout, watch=watch,
                                     progress=self.progress, interrupted=self.stopped,
                                     rejoin=clock == "realtime" or kids.restarts_left > 0)
            except Exception:
                if rt.gave_up():  # the coordinator said the run failed: the recorder finishes the log on it
                    kids.wait_all(RECORDER_FINISH_S, names={"recorder"})
                raise
            if not close(rt, rc, timeout, watch=lambda: kids.check(EmulationError), interrupted=self.stopped,
                         serving=outcome.serving, slow=None if self.progress is None else _slow_recorder):
                raise EmulationError(f"the recorder did not finish the log within {timeout:.0f} s")
            kids.wait_all(timeout, interrupted=self.stopped)
            kids.check(EmulationError)
            here.undeclare()
            bus.close()
        end = outcome.end
        return EmulateSummary(run_id=self.run_id, steps=end.steps, reason=end.reason, detail=end.detail, wall_s=0.0,
                              startup_s=started - self.t_start + outcome.startup_s, out=str(self.out),
                              pids=outcome.pids, run_s=outcome.run_s)
