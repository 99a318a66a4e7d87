"""The `coopcruise` console command. `coopcruise emulate` (and `bench emulate`) start the
node starter (tools.starter) first, before the command line's own imports, which take a
quarter of a second: the starter's imports go on beside them, and the nodes are forked
that much sooner. Every other command goes straight to `tools.cli`."""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if _launches_nodes(argv):
        from ..bus.engine.clock import stalls_count
        from . import starter

        if starter.enabled():
            starter.shared(solvers=stalls_count(_clock(argv)))
    from .cli import main as cli_main

    return cli_main(argv)


def _launches_nodes(argv: list[str]) -> bool:
    return (argv[:1] == ["emulate"] or argv[:2] == ["bench", "emulate"]) and not {"-h", "--help"} & set(argv)


def _clock(argv: list[str]) -> str:
    """The run's clock: `lockstep` where the command line says so in full, else `realtime`,
    the default (a clock it does not read here costs only time: the starter imports the
    solvers' backends too)."""
    lockstep = "--clock=lockstep" in argv or any(a == "--clock" and b == "lockstep" for a, b in zip(argv, argv[1:]))
    return "lockstep" if lockstep else "realtime"


if __name__ == "__main__":
    sys.exit(main())
