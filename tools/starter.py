"""Nodes started warm: forked from a process that has imported them once.

A node is a Python process that spends most of its start importing numpy, scipy,
clarabel, pydantic and zenoh, seven times over for a 4-vehicle run. The starter
is one process that imports all of it once and then forks a node per request: a fork
costs milliseconds. A launcher keeps one starter for its life (`shared()`), so a sweep
pays the imports once per worker, not seven times per run. The solvers' backends (a third
of the imports) only a real-time run's agents need at their start: the starter imports
them when a launcher first asks for them (`shared(solvers=True)`), so a lockstep run's
nodes are forked that much sooner.

The starter never opens a Zenoh session and runs no thread of its own (its BLAS is held
to one thread), so a fork of it is a clean process: it sets up its output file and
environment and runs `coopcruise <argv>` as `python -m coopcruise.tools.cli` would.
Requests and replies are JSON lines on the starter's standard input and output; it ends
when its launcher does. `COOPCRUISE_WARM_START=0` starts every node as a process of its
own instead.
"""

from __future__ import annotations

import atexit
import gc
import json
import os
import select
import signal
import subprocess
import sys
import threading

from ..bus.engine.clock import stopwatch

ENV_SWITCH = "COOPCRUISE_WARM_START"
WAIT_S = 0.5  # the starter's loop looks for exited nodes at least this often (a wake-up missed)
_EXITED: tuple[int, int] = ()  # the starter's wake-up pipe (read end, write end), closed in every fork


def enabled() -> bool:
    """COOPCRUISE_WARM_START (coopcruise.settings), read from the environment itself: the
    console asks before any other import, so that the starter's imports begin at once
    (before the settings' own)."""
    return os.environ.get(ENV_SWITCH, "1") != "0"


class Started:
    """A node forked by the starter, with what the launcher uses of `subprocess.Popen`."""

    def __init__(self, starter: Starter, pid: int):
        self.starter, self.pid = starter, pid

    @property
    def returncode(self) -> int | None:
        return self.starter.exits.get(self.pid)

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        with self.starter.changed:
            if not self.starter.changed.wait_for(lambda: self.pid in self.starter.exits, timeout):
                raise subprocess.TimeoutExpired(f"node {self.pid}", timeout)
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.returncode is None:
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:
                pass

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class StarterGone(RuntimeError):
    pass


class Starter:
    """The launcher's end: start the starter process, ask it for nodes."""

    def __init__(self):
        env = {**os.environ, "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", "1")}
        # it ends when this process does (its standard input closes), not by a death signal:
        # that one follows the thread that started it, and a sweep's worker threads come and go
        self.proc = subprocess.Popen([sys.executable, "-P", "-m", "coopcruise.tools.starter"], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, env=env)
        self.lock = threading.Lock()  # one request at a time: the next pid reply is its
        self.changed = threading.Condition()
        self.exits: dict[int, int] = {}
        self._pids: list[int] = []
        self.solvers = False  # asked to import the solvers' backends (every later fork has them)
        threading.Thread(target=self._replies, daemon=True, name="starter").start()

    def alive(self) -> bool:
        return self.proc.poll() is None

    def import_solvers(self) -> None:
        """Have the starter import the solvers' backends before its next fork
        (agents.main.import_solvers), once."""
        with self.lock:
            if not self.solvers:
                self._send({"import": "solvers"})
                self.solvers = True

    def _send(self, req: dict) -> None:
        try:
            self.proc.stdin.write((json.dumps(req) + "\n").encode())
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError):
            raise StarterGone("the node starter is gone") from None

    def start(self, argv: list[str], env: dict[str, str], log: str, append: bool = False, nice: int = 0,
              timeout: float = 30.0, cpus: list[int] | None = None) -> Started:
        """Fork `coopcruise <argv>` with this environment, in the caller's working folder (as
        a process the caller started would be: a scenario's relative paths hold there), its
        output (both streams) to `log` (appended to with `append`)."""
        req = {"argv": argv, "env": env, "log": log, "append": append, "nice": nice, "cpus": cpus,
               "cwd": os.getcwd()}
        with self.lock:
            with self.changed:
                n = len(self._pids)
                self._send(req)
                if not self.changed.wait_for(lambda: len(self._pids) > n or not self.alive(), timeout):
                    raise StarterGone(f"the node starter did not answer within {timeout:.0f} s")
                if len(self._pids) <= n:
                    raise StarterGone(f"the node starter exited with status {self.proc.returncode}")
                return Started(self, self._pids[n])

    def _replies(self) -> None:
        for line in self.proc.stdout:
            msg = json.loads(line)
            with self.changed:
                if "pid" in msg:
                    self._pids.append(msg["pid"])
                else:
                    self.exits[msg["exit"]] = msg["rc"]
                self.changed.notify_all()
        with self.changed:
            self.proc.wait()
            self.changed.notify_all()

    def close(self) -> None:
        if self.alive():
            self.proc.stdin.close()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()


_shared: tuple[int, Starter] | None = None  # the process it is for, and it
_shared_lock = threading.Lock()


def shared(solvers: bool = False) -> Starter:
    """This process's starter, started on first use (and again if it died; a forked copy
    of a process never uses its parent's); with `solvers`, one whose forks have the
    solvers' backends imported (a real-time run's agents)."""
    global _shared
    with _shared_lock:
        if _shared is None or _shared[0] != os.getpid() or not _shared[1].alive():
            _shared = (os.getpid(), Starter())
        s = _shared[1]
    if solvers:
        s.import_solvers()
    return s


def die_with_parent() -> None:
    """In the child: SIGTERM when its parent dies, whatever kills it (Linux prctl)."""
    import ctypes

    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


# -- the starter process --------------------------------------------------------------
def _warm_up() -> None:
    """What every node imports, once; the process's title claimed; what the imports made
    frozen out of the garbage collector, for every fork."""
    import coopcruise.agents.main  # noqa: F401
    import coopcruise.bus.coordinator  # noqa: F401
    import coopcruise.bus.log.node  # noqa: F401
    import coopcruise.plant.main  # noqa: F401
    import coopcruise.tools.cli  # noqa: F401
    import setproctitle

    # the title's room (the first command line and environment) is claimed here, once
    setproctitle.setproctitle(f"{sys.executable} -m coopcruise.tools.starter")
    gc.freeze()  # what the imports made is every fork's, for good: no collection walks it (nor copies its pages)


def _reap(children: set[int], reply) -> bool:
    """Collect the children that have exited, telling the launcher (`reply`); False once
    the launcher no longer reads."""
    while children:
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            break
        if pid == 0:
            break
        children.discard(pid)
        try:
            reply({"exit": pid, "rc": os.waitstatus_to_exitcode(status)})
        except BrokenPipeError:
            return False
    return True


def _serve() -> int:
    t0 = stopwatch()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is for the launcher and the nodes
    _warm_up()

    replies = os.fdopen(os.dup(1), "wb", buffering=0)
    null = os.open(os.devnull, os.O_RDWR)
    os.dup2(null, 1)  # nothing but the replies on the pipe
    os.close(null)
    requests = os.dup(0)

    def reply(msg: dict) -> None:
        replies.write((json.dumps(msg) + "\n").encode())

    threads = len(os.listdir("/proc/self/task")) if os.path.isdir("/proc/self/task") else 1
    if threads > 1:
        print(f"coopcruise starter: {threads} threads after the imports (forks may not be clean)", file=sys.stderr)
    from ..settings import settings

    if settings("debug_starter").debug_starter:
        print(f"coopcruise starter: ready in {stopwatch() - t0:.2f} s", file=sys.stderr)
    children: set[int] = set()
    buf = b""
    open_ = True
    # a node's exit wakes the loop at once (its launcher waits for it: the end of every run)
    exited, _woken = os.pipe()
    os.set_blocking(exited, False)
    os.set_blocking(_woken, False)
    signal.signal(signal.SIGCHLD, lambda signum, frame: None)
    signal.set_wakeup_fd(_woken)
    global _EXITED
    _EXITED = (exited, _woken)
    while open_ or children:
        ready = select.select([requests, exited] if open_ else [exited], [], [], WAIT_S)[0]
        if exited in ready:
            while True:
                try:
                    if not os.read(exited, 1 << 10):
                        break
                except BlockingIOError:
                    break
        if open_ and requests in ready:
            chunk = os.read(requests, 1 << 16)
            if not chunk:  # the launcher is gone: its nodes get SIGTERM by their death signal
                open_ = False
                for pid in children:
                    _signal(pid, signal.SIGTERM)
            *lines, buf = (buf + chunk).split(b"\n")
            for line in lines:
                req = json.loads(line)
                if "import" in req:  # the solvers' backends, for every fork from now on
                    from coopcruise.agents.main import import_solvers

                    import_solvers()
                    gc.freeze()
                    continue
                sys.stdout.flush()
                sys.stderr.flush()
                pid = os.fork()
                if pid == 0:
                    os.close(requests)
                    replies.close()
                    _child(req)  # never returns
                children.add(pid)
                reply({"pid": pid})
        if not _reap(children, reply if open_ else (lambda msg: None)):
            open_ = False
    return 0


def _signal(pid: int, sig: int) -> None:
    try:
        os.kill(pid, sig)
    except ProcessLookupError:
        pass


def _child(req: dict) -> None:
    """In the fork: become `coopcruise <argv>`; exit with its status."""
    rc = 1
    try:
        signal.set_wakeup_fd(-1)  # the starter's wake-up on its children's exits is not the node's
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        for fd in _EXITED:
            os.close(fd)
        flags = os.O_WRONLY | os.O_CREAT | (os.O_APPEND if req["append"] else os.O_TRUNC)
        log = os.open(req["log"], flags, 0o644)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.dup2(log, 1)
        os.dup2(log, 2)
        os.close(log)
        os.close(null)
        os.environ.clear()
        os.environ.update(req["env"])
        os.chdir(req["cwd"])
        from coopcruise.agents.main import FORKED

        os.environ[FORKED] = "1"  # it has what the starter imported
        signal.signal(signal.SIGINT, signal.default_int_handler)
        die_with_parent()
        if req["nice"]:
            os.nice(req["nice"])
        if req.get("cpus"):
            os.sched_setaffinity(0, req["cpus"])
        from coopcruise.tools import cli

        import setproctitle  # what ps and /proc/<pid>/cmdline show: the node's own command line
        setproctitle.setproctitle(" ".join([sys.executable, "-m", "coopcruise.tools.cli", *req["argv"]]))
        sys.argv = ["coopcruise", *req["argv"]]
        try:
            rc = cli.main(req["argv"])
        except SystemExit as exn:
            rc = exn.code if isinstance(exn.code, int) else (0 if exn.code is None else 1)
    except BaseException:
        import traceback

        traceback.print_exc()
        rc = 1
    finally:
        leave(rc or 0)


def leave(rc: int) -> None:
    """End a forked node as an interpreter ends: its exit handlers (atexit: what it
    registered, such as bus.zenoh.denials' last read of Zenoh's log, and logging's), its output
    flushed, then `os._exit`, which leaves the starter's own state alone."""
    try:
        atexit._run_exitfuncs()  # what a normal exit runs (CPython's own, not a public name)
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(rc)


if __name__ == "__main__":
    sys.exit(_serve())
