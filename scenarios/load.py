"""Load a scenario by preset name or path, apply `--set dotted.path=value` overrides,
validate once. Errors become one `ScenarioError` line naming the file and the field."""

from __future__ import annotations

import json
import re
import tomllib
from importlib import resources
from pathlib import Path
from collections.abc import Iterable, Mapping
from typing import Any

from pydantic import ValidationError

from .schema import Scenario

PRESET_DIR = "presets"


class ScenarioError(ValueError):
    """A scenario that cannot be used; the message is one line: `source: field: why`."""


def preset_names() -> list[str]:
    folder = resources.files(__package__) / PRESET_DIR
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def _read(ref: str) -> tuple[str, dict[str, Any]]:
    """The scenario's source (its file, or `preset:NAME`) and its data."""
    path = Path(ref)
    if path.suffix in (".toml", ".json") or path.exists():
        source = str(path)
        try:
            text = path.read_text()
        except OSError as exn:
            raise ScenarioError(f"{source}: cannot read: {exn.strerror}") from exn
    else:
        res = resources.files(__package__) / PRESET_DIR / f"{ref}.toml"
        if not res.is_file():
            raise ScenarioError(
                f"{ref}: no such scenario file or preset (presets: {', '.join(preset_names())})"
            )
        source, text = f"preset:{ref}", res.read_text()
    if source.endswith(".json"):  # a resolved scenario, as the launcher hands it to its nodes
        try:
            return source, json.loads(text)
        except json.JSONDecodeError as exn:
            raise ScenarioError(f"{source}: not valid JSON: {exn}") from exn
    try:
        return source, tomllib.loads(text)
    except tomllib.TOMLDecodeError as exn:
        raise ScenarioError(f"{source}: not valid TOML: {exn}") from exn


def parse_value(text: str) -> Any:
    """A `--set` value: JSON where it parses (numbers, lists, booleans), else a string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def apply_override(data: dict[str, Any], assignment: str, source: str = "--set") -> None:
    """Apply `dotted.path=value` in place; list items are addressed by index."""
    if "=" not in assignment:
        raise ScenarioError(f"{source}: expected dotted.path=value, got {assignment!r}")
    path, _, raw = assignment.partition("=")
    set_path(data, path.strip(), parse_value(raw), source)


def set_path(data: dict[str, Any], path: str, value: Any, source: str = "--set") -> None:
    """Set `dotted.path` to `value` in place (a value as it is, not parsed from text);
    list items are addressed by index."""
    keys = path.split(".")
    node: Any = data
    for depth, key in enumerate(keys):
        last = depth == len(keys) - 1
        where = ".".join(keys[: depth + 1])
        if isinstance(node, list):
            if not key.isdigit() or int(key) >= len(node):
                raise ScenarioError(f"{source}: {where}: no list item {key!r} (length {len(node)})")
            if last:
                node[int(key)] = value
            else:
                node = node[int(key)]
        elif isinstance(node, dict):
            if last:
                node[key] = value
            else:
                node = node.setdefault(key, {})
        else:
            raise ScenarioError(f"{source}: {where}: cannot descend into a {type(node).__name__}")


def load_scenario(
    ref: str, overrides: Iterable[str] | Mapping[str, Any] = (), seed: int | None = None
) -> Scenario:
    """Resolve a preset name or TOML path into a validated `Scenario`; `overrides`: `--set`
    assignments (`dotted.path=value`), or a mapping of dotted paths to values."""
    source, data = _read(ref)
    data.setdefault("name", Path(ref).stem)
    if isinstance(overrides, Mapping):
        for path, value in overrides.items():
            set_path(data, path, value, "overrides")
    else:
        for assignment in overrides:
            apply_override(data, assignment)
    if seed is not None:
        data["seed"] = seed
    base = str(Path(ref).parent) if not source.startswith("preset:") else str(resources.files(__package__) / PRESET_DIR)
    return validate(data, source, plugins=True, base=base)


def validate(data: dict[str, Any], source: str, plugins: bool = False, base: str | None = None) -> Scenario:
    """`data` as a Scenario, or ScenarioError (one line). `plugins`: a controller plug-in
    is imported and its params validated (where a scenario comes in, `load_scenario`); a
    scenario read back from a log or a run/meta is not held to its plug-in being here
    (the agents, which run it, import it). `base`: the folder that the files a scenario
    names (traces) are relative to (the scenario file's; None: the working directory)."""
    try:
        return Scenario.model_validate(data, context={"plugins": plugins, "base": base})
    except ValidationError as exn:
        err = exn.errors()[0]
        loc = [str(p) for p in err["loc"]]
        msg = err["msg"].removeprefix("Value error, ")
        if err["type"] == "extra_forbidden":
            msg = "unknown field"
        # a model-level check says which of its fields it means: "edges: why"
        head, sep, rest = msg.partition(": ")
        if sep and re.fullmatch(r"[A-Za-z_][\w.]*", head):
            loc.append(head)
            msg = rest
        field = ".".join(loc) or "(scenario)"
        more = f" (and {exn.error_count() - 1} more)" if exn.error_count() > 1 else ""
        raise ScenarioError(f"{source}: {field}: {msg}{more}") from exn
