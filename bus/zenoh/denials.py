"""What Zenoh's access control denied in this process, counted.

eclipse-zenoh drops a put that its rules deny without a word to the application, and its
Python wheel (1.10) has no drop counters (`@/<zid>/peer/metrics` holds only the build).
The one place Zenoh says it is its own log: the access-control interceptor traces every
decision, `<zid> on ...Username(agent-2)... is unauthorized to Put (ingress) on <key>`.
So a process that enforces the rules (the router in compose, every peer under the
launcher) turns that trace on for the interceptor alone, reads it from a pipe in place of
its standard output (where Zenoh's log goes) and counts the denials by who tried whose
topics; everything else Zenoh logs still reaches the standard output.

Not every such line is a message dropped. When a remote declares a key expression (a
subscriber, a publisher), the interceptor works out and caches its permissions for every
kind of message on it at once, logging a decision for each, on the thread that logged
`caching permissions for <key>` just before; those are not counted. A message on a key
with cached permissions logs `Using cached result: <zid> is unauthorized ...` (the
user is the one that zid had in its earlier lines); one without logs the full decision.
Those two are the drops.

`watch()` must come before the process's first Zenoh session: Zenoh's log is set up once
per process. The counts are `counts()`; `generation` changes with each denial.
"""

from __future__ import annotations

import atexit
import io
import os
import re
import select
import sys
import threading
import time

from ..wire import topics
from ..wire.messages import DENIED_BY_ZENOH

TARGET = "zenoh::net::routing::interceptor::access_control"
PIPE_BYTES = 1 << 20  # the interceptor's lines wait here while the reader sleeps or is off the CPU
READ_EVERY_S = 0.05
_ANSI = re.compile(rb"\x1b\[[0-9;]*m")
# the interceptor's decisions: `<zid> on <subject> is ...` (worked out), or `Using cached
# result: <zid> is ...`; its subject names the user: `Interface(lo)+Username(agent-2)+...`
# (with mutual TLS, the certificate's common name: `CertCommonName(agent-2)`)
_DECISION = re.compile(rb"ThreadId\((\d+)\).*?: (Using cached result: )?(\w+)(?: on (\S+))? is (un)?authorized to "
                       rb"([\w/ ]+?) \((\w+)\) on (\S+)")
_CACHING = re.compile(rb"ThreadId\((\d+)\).*caching permissions for `([^`]*)`")
_USER = re.compile(rb"(?:Username|CertCommonName)\(([^)]*)\)")
_DROPPABLE = (b"Put", b"Delete")  # what the rules deny (bus.zenoh.access)
_LEVEL = re.compile(rb"\b(TRACE|DEBUG|INFO|WARN|ERROR)\b")
LEVELS = ("TRACE", "DEBUG", "INFO", "WARN", "ERROR")

_lock = threading.Lock()
_counts: dict[str, int] = {}
generation = 0
_watching = False
_shown = False  # RUST_LOG names the interceptor: all its lines are shown, denials counted as well
_quiet_below = len(LEVELS)  # its other lines are shown from RUST_LOG's default level up (none: off)


def reason(user: str, action: str, key: str) -> str:
    """How a denial is counted: by the user that tried and the role that owns the key
    (a bounded set of reasons, whatever keys an intruder makes up)."""
    whose = topics.owner(key)
    return f"{DENIED_BY_ZENOH} {action.lower()} by {user} on " + (f"{whose}'s topic" if whose else "an unknown topic")


def counts() -> dict[str, int]:
    with _lock:
        return dict(_counts)


def _count(user: str, action: str, key: str) -> None:
    global generation
    r = reason(user, action, key)
    with _lock:
        _counts[r] = _counts.get(r, 0) + 1
        generation += 1


class _Lines:
    """Reads the interceptor's lines in order, counting the denials that dropped a message."""

    def __init__(self):
        self.users: dict[bytes, str] = {}  # zid -> user, from its worked-out decisions
        self.caching: dict[bytes, bytes] = {}  # thread -> key it is caching permissions for

    def feed(self, line: bytes) -> bool:
        """Take one line (colours removed); is it one of the interceptor's decisions?"""
        hit = _DECISION.search(line)
        if hit is None:
            cache = _CACHING.search(line)
            if cache is not None:
                self.caching[cache.group(1)] = cache.group(2)
            return False
        thread, cached, zid, subject, denied, action, _flow, key = hit.groups()
        if subject is not None:
            user = _USER.search(subject)
            if user is not None:
                self.users[zid] = user.group(1).decode(errors="replace")
        if cached:
            self.caching.pop(thread, None)
        elif self.caching.get(thread) == key:
            return True  # working out a declaration's permissions, not a message
        if denied and action in _DROPPABLE:
            _count(self.users.get(zid, zid.decode()), action.decode(), key.decode(errors="replace"))
        return True


_lines = _Lines()


def note(line: bytes) -> bool:
    """Read one line of Zenoh's log (counting it if it is a denial that dropped a
    message); is it one of the interceptor's lines that the user's RUST_LOG did not ask
    to see (its decisions, allowed or denied, unless RUST_LOG names it)?"""
    plain = _ANSI.sub(b"", line)
    if TARGET.encode() not in plain:
        return False
    decision = _lines.feed(plain)
    if _shown:
        return False
    if decision:
        return True
    level = _LEVEL.search(plain)
    return level is None or LEVELS.index(level.group(1).decode()) < _quiet_below


def watch() -> None:
    """Count this process's denials from here on, and start Zenoh's log (as
    `zenoh.try_init_log_from_env` does, RUST_LOG's own filter kept)."""
    global _watching, _shown, _quiet_below, _reader
    import zenoh

    if _watching:
        return
    _watching = True
    asked = os.environ.get("RUST_LOG", "").strip()
    _shown = TARGET in asked
    default = [d.strip().upper() for d in asked.split(",") if d.strip() and "=" not in d]
    _quiet_below = LEVELS.index(default[-1]) if default and default[-1] in LEVELS else len(LEVELS)
    os.environ["RUST_LOG"] = ",".join(f for f in (asked or "off", f"{TARGET}=trace") if f)
    out = os.dup(1)  # the real standard output, for Python and whatever else Zenoh logs
    r, w = os.pipe()
    try:
        import fcntl
        fcntl.fcntl(w, 1031, PIPE_BYTES)  # F_SETPIPE_SZ (Linux); the default 64 KiB elsewhere
    except (ImportError, OSError):
        pass
    sys.stdout.flush()
    os.dup2(w, 1)
    os.close(w)
    sys.stdout = io.TextIOWrapper(os.fdopen(out, "wb"), encoding=sys.stdout.encoding, line_buffering=True)
    _reader = _Reader(r, sys.stdout.buffer, quiet=not asked)
    threading.Thread(target=_reader.run, daemon=True, name="zenoh-denials").start()
    atexit.register(sync)  # what Zenoh said last is shown
    zenoh.try_init_log_from_env()


def start_log(count: bool) -> None:
    """Start Zenoh's log for this process: counting what the rules deny (`watch`), for a
    process that has keys, or as `zenoh.try_init_log_from_env` has it (when RUST_LOG asks)."""
    if count:
        watch()
    else:
        import zenoh
        zenoh.try_init_log_from_env()


class _Reader:
    """The pipe's reading end: a thread takes what has come every READ_EVERY_S (a line a
    message: in batches, not a wake-up each); `sync` takes it at once (before a report)."""

    def __init__(self, fd: int, out, quiet: bool):
        """`quiet`: RUST_LOG asked for nothing, so nothing is shown, and only the lines
        that say `unauthorized` or `caching` need reading (the allowed decisions on
        messages are most of the lines)."""
        self.fd, self.out, self.quiet = fd, out, quiet
        self.rest = b""
        self.lock = threading.Lock()
        os.set_blocking(fd, False)

    def run(self) -> None:
        while select.select([self.fd], [], [])[0]:
            time.sleep(READ_EVERY_S)
            if not self.sync():
                return

    def sync(self) -> bool:
        """Read and count what the pipe holds now; False once Zenoh's end is closed."""
        with self.lock:
            while True:
                try:
                    chunk = os.read(self.fd, 1 << 20)
                except BlockingIOError:
                    return True
                if not chunk:
                    return False
                self._take(chunk)

    def _take(self, chunk: bytes) -> None:
        whole, nl, self.rest = (self.rest + chunk).rpartition(b"\n")
        if self.quiet:
            if b"unauthorized" in whole or b"caching" in whole:
                for ln in whole.split(b"\n"):
                    if b"unauthorized" in ln or b"caching" in ln:
                        note(ln)
            return
        shown = [ln for ln in whole.split(b"\n") if nl and not note(ln)]
        if shown:
            self.out.write(b"".join(ln + b"\n" for ln in shown))
            self.out.flush()


_reader: _Reader | None = None


def sync() -> None:
    """Count what Zenoh has logged up to now (a node does before it reports)."""
    if _reader is not None:
        _reader.sync()
