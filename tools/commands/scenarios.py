"""The commands that show scenarios: presets and scenario."""

from __future__ import annotations

import json

from ...scenarios.load import load_scenario, preset_names
from .common import add_scenario_args


def cmd_presets(args) -> int:
    for name in preset_names():
        print(name)
    return 0


def cmd_scenario(args) -> int:
    sc = load_scenario(args.scenario, args.overrides, args.seed)
    print(json.dumps(sc.model_dump(mode="json"), indent=2))
    return 0


def add_presets(sub) -> None:
    p = sub.add_parser("presets", help="list the built-in scenarios")
    p.set_defaults(fn=cmd_presets)


def add_scenario(sub) -> None:
    p = sub.add_parser("scenario", help="print a scenario fully resolved (after --set)")
    add_scenario_args(p)
    p.set_defaults(fn=cmd_scenario)
