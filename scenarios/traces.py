"""Numbers from a CSV file that a scenario names (a leader's speed trace, a link's delay
trace): read once, where the scenario is validated, into the scenario itself, so that a
resolved scenario (run/meta, a log) carries them and no node needs the file."""

from __future__ import annotations

import csv
from pathlib import Path


def resolve(file: str, base: str | None) -> Path:
    """`file` as named by a scenario: relative to the scenario file's folder (`base`), or
    to the working directory for a scenario given in code."""
    path = Path(file)
    return path if path.is_absolute() or base is None else Path(base) / path


def read_columns(file: str, base: str | None, columns: int) -> list[tuple[float, ...]]:
    """The rows of a CSV of `columns` numbers each; a first row that is not numbers is a
    header. ValueError (one line: the file, the line, why) for anything else."""
    path = resolve(file, base)
    try:
        text = path.read_text()
    except OSError as exn:
        raise ValueError(f"{path}: cannot read: {exn.strerror}") from None
    rows: list[tuple[float, ...]] = []
    for n, row in enumerate(csv.reader(text.splitlines()), start=1):
        cells = [c.strip() for c in row]
        if not cells or cells == [""] or cells[0].startswith("#"):
            continue
        try:
            values = tuple(float(c) for c in cells[:columns])
        except ValueError:
            if not rows and n == 1:
                continue  # a header
            raise ValueError(f"{path}: line {n}: not a number ({', '.join(cells)})") from None
        if len(values) != columns:
            raise ValueError(f"{path}: line {n}: need {columns} column(s), got {len(values)}")
        if not all(v == v and abs(v) != float("inf") for v in values):
            raise ValueError(f"{path}: line {n}: a number that is not finite")
        rows.append(values)
    if not rows:
        raise ValueError(f"{path}: no rows")
    return rows
