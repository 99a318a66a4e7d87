"""Every `COOPCRUISE_*` environment variable that coopcruise reads, in one place.

`settings()` reads them afresh on each call (a node the starter forked, or a container,
has an environment of its own), an empty value counting as unset, into a pydantic model:
a value that does not parse is one line naming the variable (`SettingsError`, exit 2).
The documentation's table of variables is made from this model at build time
(docs/reference/environment.md). Command-line options take precedence over these wherever both exist. One
variable is also read before this module is imported: `COOPCRUISE_WARM_START`, by the
console command (tools.starter.enabled), so that the node starter's imports begin before
any of its own. (pydantic-settings does what `settings()` does, but costs every process
started cold more imports: docs/benchmarks.md.)
"""

from __future__ import annotations

import os
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

PREFIX = "COOPCRUISE_"


class SettingsError(ValueError):
    """A variable that does not parse; the message is one line."""


class Settings(BaseModel):
    model_config = ConfigDict(frozen=True, extra="ignore")

    run_id: str | None = Field(None, description="the run's id, its key space `coopcruise/<run id>/**` "
                               "(`node`, `router --exit-after-run`, `view`)")
    scenario: str = Field("paper-emu-nonsymmetric", description="coordinator: a preset or scenario file")
    set: str = Field("", description="coordinator: whitespace-separated `PATH=VALUE` overrides, as `--set`")
    seed: int | None = Field(None, description="coordinator: the network model's seed (default: the scenario's)")
    clock: Literal["realtime", "lockstep"] = Field("realtime", description="coordinator: the run's clock")
    zenoh_mode: Literal["peer", "client"] = Field("peer", description="Zenoh mode of a node, view or replay --bus")
    zenoh_connect: str = Field("", description="comma-separated endpoints to connect to, e.g. `tcp/router:7447`")
    zenoh_listen: str = Field("", description="comma-separated endpoints to listen on")
    zenoh_config: str | None = Field(None, description="a Zenoh JSON5 config file (then only the "
                                     "authentication is added to it)")
    zenoh_gossip: bool = Field(True, description="Zenoh gossip scouting (`0`: off, as the launcher's explicit mesh)")
    zenoh_keys: str | None = Field(None, description="a keys folder (`coopcruise keys`): authenticate as the node "
                                   "and, holding the dictionary, check the others and apply the access rules")
    linger: bool = Field(False, description="`1` (containers): a node waits for the coordinator's last word and "
                         "exits after it, so that the coordinator exits first")
    warm_start: bool = Field(True, description="`0`: every emulated node a fresh process instead of a fork of "
                             "the warm node starter")
    pin: bool = Field(True, description="`0`: no lockstep agent pinned to a processor")
    trace: str | None = Field(None, description="a folder: the plant and agents stamp each lockstep window's "
                              "moments there (`bench emulate`'s window split)")
    profile: str | None = Field(None, description="a folder: every node writes its cProfile statistics there")
    exit_at: str = Field("", description="fault injection: `NODE@K[,NODE@K...]`, e.g. `agent/1@40`: that "
                         "lockstep node exits with status 70 as its window K begins (a controller that dies at a "
                         "known instant; `--restart` brings it back)")
    debug_starter: bool = Field(False, description="the node starter says what it forks, on stderr")
    forked: bool = Field(False, description="set by the node starter in every node it forked (not for users)")


def settings(*names: str) -> Settings:
    """The variables as they are now; with `names` (fields), only those are read, the rest
    left at their defaults, so that a bad variable fails only where it is read (a bad
    COOPCRUISE_CLOCK stops the coordinator after it has told the waiting nodes, not the
    Zenoh endpoints it needs to tell them)."""
    unknown = set(names) - set(Settings.model_fields)
    if unknown:
        raise ValueError(f"no such setting: {sorted(unknown)}")
    given = {k[len(PREFIX):].lower(): v for k, v in os.environ.items() if k.startswith(PREFIX) and v != ""}
    if names:
        given = {k: v for k, v in given.items() if k in names}
    try:
        return Settings.model_validate(given)
    except ValidationError as exn:
        err = exn.errors()[0]
        name = f"COOPCRUISE_{str(err['loc'][0]).upper()}"
        raise SettingsError(f"{name}: {err.get('input')!r}: {err['msg'].lower()}") from None


def table() -> str:
    """The variables as a Markdown table (the documentation's)."""
    rows = ["| variable | default | what it does |", "| --- | --- | --- |"]
    for name, field in Settings.model_fields.items():
        default = field.default
        shown = "" if default in (None, "") else ("1" if default is True else "0" if default is False else default)
        rows.append(f"| `COOPCRUISE_{name.upper()}` | {f'`{shown}`' if shown != '' else ''} | {field.description} |")
    return "\n".join(rows) + "\n"
