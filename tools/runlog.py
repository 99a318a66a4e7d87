"""A recorded run as arrays: everything metrics and plots need, read from the MCAP log
alone."""

from __future__ import annotations

import sys
from pathlib import Path

from ..bus.wire.messages import RunMeta
from ..bus.log.recorder import MAGIC, LogSchemaError, read_log, read_segments
from ..scenarios.load import validate
from ..scenarios.schema import Scenario
from .heap import collector_paused
from .rundata import RunData, run_data


def default_log(scenario: Scenario, run_id: str) -> Path:
    """Where a run's log goes when the command names none: `runs/<scenario>-<controller>-<run id>.mcap`."""
    return Path("runs") / f"{scenario.name}-{scenario.controller.kind}-{run_id}.mcap"


class LogError(ValueError):
    """A log that cannot be read as a coopcruise run; the message is one line."""


def _warn(line: str) -> None:
    print(f"coopcruise: {line}", file=sys.stderr)


def read_run(path: str | Path, warn=_warn) -> tuple[list, RunMeta, Scenario]:
    """A log's messages in order, its run/meta and the scenario it ran; LogError (one line)
    for anything that is not a readable coopcruise run log. A file whose writer was killed
    gives every complete message, and `warn` one line saying where it ends. A log a
    restarted recorder continued into segments (bus.log.recorder.segments) is read as one run:
    the segments merged in log-time order, each message once."""
    path = str(path)
    torn: list[str] = []  # where the newest file ends, if its writer was killed

    def read(f, last: bool) -> list:  # only the newest file's torn end is worth a word
        return _read_file(str(f), (lambda detail: torn.append(f"{f}: {detail}")) if last else (lambda detail: None))

    with collector_paused():
        msgs = read_segments(path, read)
    if torn and not any(isinstance(m.msg, RunMeta) for m in msgs):  # one line: nothing of a run is there
        raise LogError(f"{torn[0]}; it holds no run/meta (not a coopcruise run log, or its writer stopped "
                       "before the run began)")
    for line in torn:
        warn(line)
    return _run_of(path, msgs)


def _run_of(path: str, msgs: list) -> tuple[list, RunMeta, Scenario]:
    metas = [m.msg for m in msgs if isinstance(m.msg, RunMeta)]
    if not metas:
        raise LogError(f"{path}: run/meta: missing (not a coopcruise run log, or its writer stopped before the run began)")
    meta = metas[0]
    return msgs, meta, validate(meta.scenario, f"{path}:run/meta.scenario")


def _read_file(path: str, on_truncated) -> list:
    try:
        return list(read_log(path, on_truncated=on_truncated))
    except FileNotFoundError as exn:
        raise LogError(f"{path}: no such file") from exn
    except IsADirectoryError as exn:
        raise LogError(f"{path}: a folder, not a log") from exn
    except LogSchemaError as exn:
        raise LogError(f"{path}: {exn}") from None
    except Exception as exn:  # noqa: BLE001 - any unreadable file becomes one line
        raise LogError(f"{path}: {_not_readable(path, exn)}") from exn


def _not_readable(path: str, exn: Exception) -> str:
    """Why a file that is there is not a log, in words (the reader's own exception only
    where the file is an MCAP file and the words run out)."""
    try:
        with open(path, "rb") as f:
            head = f.read(len(MAGIC))
    except OSError as err:
        return f"cannot be read ({err.strerror or type(err).__name__})"
    if not head:
        return "an empty file, not an MCAP log"
    if head != MAGIC:
        return "not an MCAP file (a coopcruise log starts with MCAP's magic bytes)"
    return f"not a readable coopcruise MCAP log ({type(exn).__name__}: {exn})"


def load_run(path: str | Path, warn=_warn) -> RunData:
    path = str(path)
    msgs, meta, scenario = read_run(path, warn)
    with collector_paused():
        return run_data(path, msgs, meta, scenario)


def read_kept(path: str | Path, kept: list) -> tuple[list, RunMeta, Scenario]:
    """What `read_run(path)` gives, from the messages as they were written to it
    (`McapRecorder(keep=True).kept`), without reading the file back: the log's reader
    orders them by log time, ties in file order, as this does."""
    return _run_of(str(path), sorted(kept, key=lambda m: m.log_time_ns))


def kept_run(path: str | Path, kept: list) -> RunData:
    """What `load_run(path)` gives, from the messages as they were written to it (`read_kept`)."""
    return run_data(str(path), *read_kept(path, kept))


def written_run(path: str | Path, kept: list | None, warn=_warn) -> RunData:
    """The run `path` holds: from what its writer kept (`kept_run`), or, when it kept
    nothing (`McapRecorder.kept` is None past KEEP_MAX), read back (`load_run`)."""
    return kept_run(path, kept) if kept is not None else load_run(path, warn)
