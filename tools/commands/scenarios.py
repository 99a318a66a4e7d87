"""The commands that show scenarios: presets and scenario."""

from __future__ import annotations

import json
import sys

from ...scenarios.load import load_scenario, preset_names
from ...scenarios.schema import Scenario
from .common import add_scenario_args


def cmd_presets(args) -> int:
    for name in preset_names():
        print(name)
    return 0


def cmd_scenario(args) -> int:
    sc = load_scenario(args.scenario, args.overrides, args.seed)
    print(json.dumps(sc.model_dump(mode="json"), indent=2))
    for line in network_notes(sc):
        print(line, file=sys.stderr)
    return 0


def network_notes(sc: Scenario) -> list[str]:
    """What the bursty-loss chains of a scenario amount to: each one's stationary loss and
    mean burst length."""
    net = sc.network
    chains = [(f"network.{name}", getattr(net, name)) for name in ("sensor", "actuation", "v2v")]
    chains += [(f"network.links.{k} ({o.sender} -> {o.receiver})", o) for k, o in enumerate(net.links)]
    return [f"{where}.burst: stationary loss {lk.burst.stationary_loss:.2%}, mean burst "
            f"{lk.burst.mean_burst:.3g} messages" for where, lk in chains if lk.burst is not None]


def add_presets(sub) -> None:
    p = sub.add_parser("presets", help="list the built-in scenarios")
    p.set_defaults(fn=cmd_presets)


def add_scenario(sub) -> None:
    p = sub.add_parser("scenario", help="print a scenario fully resolved (after --set)")
    add_scenario_args(p)
    p.set_defaults(fn=cmd_scenario)
