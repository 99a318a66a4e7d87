"""A sweep's folder: its manifest, the journal of finished runs, and atomic writes."""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

from .grid import SweepError
from .plan import ENGINE_REVISION, Plan


MANIFEST = "sweep.json"


JOURNAL = "runs.jsonl"


MANIFEST_VERSION = 1


@dataclass(frozen=True)
class RunRecord:
    """A finished run, as a line of runs.jsonl (the last line of a run wins)."""
    key: str  # the run's identity: its engine, clock and scenario (plan.run_key)
    name: str
    overrides: dict  # its point: axis path -> value
    seed: int
    status: str  # ok or failed
    reason: str  # why it failed
    wall_s: float | None
    log: str  # its log's file name in the folder; "" when none was kept
    metrics: dict | None  # those of `coopcruise metrics`; None when no log could be read
    revision: int = 1  # the ENGINE_REVISION of the code that made it (1: a line from before revisions)

    @property
    def figures(self) -> dict:
        """Its metrics ({} when there are none)."""
        return self.metrics or {}

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, d: dict) -> "RunRecord":
        """A journal line (one written by an earlier version lacks some fields)."""
        return cls(key=d["key"], name=d.get("name", ""), overrides=d.get("overrides", {}), seed=d.get("seed", 0),
                   status=d["status"], reason=d.get("reason", ""), wall_s=d.get("wall_s"), log=d.get("log", ""),
                   metrics=d.get("metrics"), revision=d.get("revision", 1))


def _done(rec: RunRecord | None, out: Path) -> bool:
    """A run is done when its last record is ok, of this code's revision, and its log is
    still there."""
    return bool(rec and rec.status == "ok" and rec.revision == ENGINE_REVISION and rec.log
                and (out / rec.log).is_file())


def _read_manifest(out: Path) -> dict:
    try:
        return json.loads((out / MANIFEST).read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def read_journal(out: Path) -> dict[str, RunRecord]:
    """The runs recorded in `out`, the last record of each run winning; a torn last line
    (the sweep was killed while writing it) is skipped."""
    records: dict[str, RunRecord] = {}
    try:
        lines = (out / JOURNAL).read_text().splitlines()
    except OSError:
        return records
    for line in lines:
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(rec, dict) and "key" in rec and "status" in rec:
            records[rec["key"]] = RunRecord.from_json(rec)
    return records


def _open_folder(plan: Plan, out: Path, force: bool) -> dict[str, RunRecord]:
    """The records of `out` this plan can use: all of them for the same grid; refuse
    another grid unless `force`, which keeps only the runs of the new grid (it deletes
    the other runs' logs: they belong to the sweep being replaced)."""
    old = _read_manifest(out)
    records = read_journal(out)
    if not old:
        return records
    mine = plan.identity()
    theirs = {k: old.get(k) for k in mine}
    if theirs == mine:
        return records
    if not force:
        what = next(k for k in mine if theirs[k] != mine[k])
        what = {"scenario_digest": "the scenario", "axes": "the grid"}.get(what, f"--{what}")
        raise SweepError(f"--out {out}: holds another sweep ({what} differs: {old.get('command', '?')}); "
                         f"use another folder, or --force to replace it")
    keep = {r.key for r in plan.runs}
    for key, rec in list(records.items()):
        if key not in keep:
            if rec.log:
                (out / rec.log).unlink(missing_ok=True)
            del records[key]
    _write_atomic(out / JOURNAL, "".join(r.to_json() + "\n" for r in records.values()))
    return records


def _write_atomic(path: Path, data: str | bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    if isinstance(data, bytes):
        tmp.write_bytes(data)
    else:
        tmp.write_text(data)
    os.replace(tmp, path)
