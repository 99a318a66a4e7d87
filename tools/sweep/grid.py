"""The grid of a sweep: axes of override values, ranges, names and labels (pure)."""

from __future__ import annotations

import itertools
import json
import math
import re
from collections import Counter
from dataclasses import dataclass
from typing import Any, Iterable

from ...scenarios.load import parse_value



MAX_RUNS = 10_000  # a bigger grid needs --force


MAX_NAME = 200  # a log's name longer than this (file systems allow 255 bytes) is the point's index


# units of fields whose name does not end in one
_UNITS = {"cruise_speed": "m/s", "speed_max": "m/s", "speed_min": "m/s", "loss": "drop probability", "dt": "s"}


_SUFFIX_UNITS = (("_ms", "ms"), ("_mps", "m/s"), ("_s", "s"), ("_m", "m"))


class SweepError(ValueError):
    """A sweep that cannot run as asked; the message is one line."""


@dataclass(frozen=True)
class Axis:
    path: str
    values: tuple[Any, ...]


@dataclass(frozen=True)
class Grid:
    """The Cartesian product of `axes` (the first varies slowest), each point run with
    `seeds` network seeds."""

    axes: tuple[Axis, ...]
    seeds: int = 1

    @property
    def n_points(self) -> int:
        return math.prod(len(a.values) for a in self.axes)

    @property
    def n_runs(self) -> int:
        return self.n_points * self.seeds

    @property
    def varying(self) -> tuple[int, ...]:
        """Indices of the axes with more than one value (what names runs and draws)."""
        return tuple(k for k, a in enumerate(self.axes) if len(a.values) > 1)

    def points(self) -> list[tuple[Any, ...]]:
        return list(itertools.product(*(a.values for a in self.axes)))

    def assignments(self, values: tuple[Any, ...]) -> list[str]:
        return [assignment(a.path, v) for a, v in zip(self.axes, values)]

    def run_name(self, values: tuple[Any, ...], seed: int) -> str:
        """The log's file name without `.mcap`: the varying axes' `path=value`, then the seed."""
        parts = [f"{self.axes[k].path}={_file_value(values[k])}" for k in self.varying]
        return "_".join([*parts, f"seed={seed}"])

    def to_json(self) -> dict:
        return {"axes": [[a.path, list(a.values)] for a in self.axes], "seeds": self.seeds}


def format_value(v: Any) -> str:
    """The `--set` text of a value, so that `parse_value(format_value(v)) == v`."""
    if isinstance(v, str):
        return v if parse_value(v) == v else json.dumps(v)
    return json.dumps(v, separators=(",", ":"))


def assignment(path: str, v: Any) -> str:
    return f"{path}={format_value(v)}"


def _file_value(v: Any) -> str:
    """A value as a file name shows it: its `--set` text, a list without its brackets
    (`[-1,0.5]` is `-1,0.5`), any other character a shell or a file system treats
    specially as `-`."""
    text = format_value(v)
    if isinstance(v, list) and text.startswith("[") and text.endswith("]"):
        text = text[1:-1]
    return re.sub(r"[^A-Za-z0-9._+,-]", "-", text)


def split_items(raw: str) -> list[str]:
    """Split a value list at the commas outside brackets and quotes."""
    items, depth, quoted, cur = [], 0, False, []
    for ch in raw:
        if ch == '"':
            quoted = not quoted
        elif not quoted and ch in "[{":
            depth += 1
        elif not quoted and ch in "]}":
            depth -= 1
        if ch == "," and depth == 0 and not quoted:
            items.append("".join(cur))
            cur = []
        else:
            cur.append(ch)
    items.append("".join(cur))
    return [s.strip() for s in items]


_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"


_RANGE = re.compile(rf"^({_NUM}):({_NUM}):({_NUM})$")


def expand_range(text: str, limit: int | None = MAX_RUNS) -> list[int | float] | None:
    """`start:stop:step` as its values, the stop included when it lies on the grid
    (within 1e-9 of a step); None when `text` is not a range. Integers stay integers."""
    m = _RANGE.match(text)
    if not m:
        if re.fullmatch(rf"{_NUM}:{_NUM}", text):
            raise SweepError(f"{text!r}: a range is start:stop:step")
        return None
    raw = m.groups()
    ints = all(re.fullmatch(r"[-+]?\d+", s) for s in raw)
    start, stop, step = (int(s) if ints else float(s) for s in raw)
    if step == 0:
        raise SweepError(f"{text!r}: the step of a range must not be zero")
    span = (stop - start) / step
    if span < -1e-9:
        return []
    n = int(math.floor(span + 1e-9)) + 1
    if limit is not None and n > limit:
        raise SweepError(f"{text!r}: {n:,} values, over {limit:,} (pass --force to run it)")
    if ints:
        return [start + k * step for k in range(n)]
    digits = max(_decimals(s) for s in raw)
    vals = [round(start + k * step, digits + 6) for k in range(n)]
    return [float(f"{v:.12g}") for v in vals]


def _decimals(s: str) -> int:
    mant, _, exp = s.lower().partition("e")
    frac = mant.partition(".")[2]
    return max(0, len(frac) - (int(exp) if exp else 0))


def parse_axis(text: str, limit: int | None = MAX_RUNS) -> Axis:
    """`path=v1,v2,...` or `path=start:stop:step` as an Axis."""
    if "=" not in text:
        raise SweepError(f"--set {text!r}: expected PATH=V1,V2,... or PATH=START:STOP:STEP")
    path, _, raw = text.partition("=")
    path = path.strip()
    if not path:
        raise SweepError(f"--set {text!r}: no field path before '='")
    values: list[Any] = []
    for item in split_items(raw):
        if not item:
            raise SweepError(f"--set {path}: empty value list" if not raw.strip() else
                             f"--set {path}={raw}: an empty item in the value list")
        try:
            rng = expand_range(item, limit)
        except SweepError as exn:
            raise SweepError(f"--set {path}: {exn}") from None
        if rng is None:
            values.append(parse_value(item))
        elif not rng:
            raise SweepError(f"--set {path}={raw}: the range {item!r} is empty")
        else:
            values.extend(rng)
    dupes = [v for v, c in Counter(json.dumps(v, sort_keys=True) for v in values).items() if c > 1]
    if dupes:
        raise SweepError(f"--set {path}: value {dupes[0]} given twice")
    return Axis(path, tuple(values))


def parse_grid(sets: Iterable[str], seeds: int = 1, force: bool = False) -> Grid:
    """The grid of `--set` value lists; SweepError (one line) for a bad list, a path given
    twice, or a grid of more than MAX_RUNS runs without `force`."""
    if seeds < 1:
        raise SweepError(f"--seeds {seeds}: need at least one seed")
    limit = None if force else MAX_RUNS
    axes = tuple(parse_axis(s, limit) for s in sets)
    seen = Counter(a.path for a in axes)
    twice = [p for p, c in seen.items() if c > 1]
    if twice:
        raise SweepError(f"--set {twice[0]}: given twice (one --set per field, with its value list)")
    grid = Grid(axes, seeds)
    if not force and grid.n_runs > MAX_RUNS:
        raise SweepError(f"the grid has {grid.n_runs:,} runs ({grid.n_points:,} points x {seeds} seed"
                         f"{'s' if seeds > 1 else ''}), "
                         f"over {MAX_RUNS:,}: pass --force to run it")
    return grid


def axis_label(path: str) -> str:
    """An axis's name and unit: `network.v2v.delay_ms` -> "v2v delay (ms)", `controller.mu`
    -> "mu", `vehicles.2.a1` -> "vehicle 2 a1", `duration_s` -> "duration (s)"."""
    keys = path.split(".")
    field = keys[-1]
    unit = _UNITS.get(field, "")
    for suffix, u in _SUFFIX_UNITS:
        if field.endswith(suffix) and field not in _UNITS:
            field, unit = field[: -len(suffix)], u
            break
    words = field.replace("_", " ")
    head = keys[:-1]
    if head[:1] == ["network"]:
        head = head[1:]
    elif head[:1] == ["controller"]:
        head = ["controller"] if words == "kind" else []
    elif head[:1] == ["vehicles"] and len(head) > 1:
        head = ["vehicle", *head[1:]]
    name = " ".join([*head, words])
    return f"{name} ({unit})" if unit else name
