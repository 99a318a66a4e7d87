"""A sweep's folder: its manifest, the journal of finished runs, and atomic writes."""

from __future__ import annotations

import json
import os
from pathlib import Path

from .grid import SweepError
from .plan import ENGINE_REVISION, Plan


MANIFEST = "sweep.json"


JOURNAL = "runs.jsonl"


MANIFEST_VERSION = 1


def _done(rec: dict | None, out: Path) -> bool:
    """A run is done when its last record is ok, of this code's revision, and its log is
    still there."""
    return bool(rec and rec["status"] == "ok" and _revision(rec) == ENGINE_REVISION
                and rec.get("log") and (out / rec["log"]).is_file())


def _revision(rec: dict) -> int:
    """The ENGINE_REVISION that made a run's record or result (1: one from before revisions)."""
    return rec.get("revision", 1)


def _read_manifest(out: Path) -> dict:
    try:
        return json.loads((out / MANIFEST).read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def read_journal(out: Path) -> dict[str, dict]:
    """The runs recorded in `out`, the last record of each run winning; a torn last line
    (the sweep was killed while writing it) is skipped."""
    records: dict[str, dict] = {}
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
            records[rec["key"]] = rec
    return records


def _open_folder(plan: Plan, out: Path, force: bool) -> dict[str, dict]:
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
            if rec.get("log"):
                (out / rec["log"]).unlink(missing_ok=True)
            del records[key]
    _write_atomic(out / JOURNAL, "".join(json.dumps(r) + "\n" for r in records.values()))
    return records


def _write_atomic(path: Path, data: str | bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    if isinstance(data, bytes):
        tmp.write_bytes(data)
    else:
        tmp.write_text(data)
    os.replace(tmp, path)
