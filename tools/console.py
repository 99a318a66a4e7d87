"""The `coopcruise` console command. `coopcruise emulate` (and `bench emulate`) start the
node starter (tools.starter) first, before the command line's own imports, which take a
quarter of a second: the starter's imports go on beside them, and the nodes are forked
that much sooner. Every other command goes straight to `tools.cli`."""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if _launches_nodes(argv):
        from . import starter

        if starter.enabled():
            starter.shared(solvers=not _lockstep(argv))
    from .cli import main as cli_main

    return cli_main(argv)


def _launches_nodes(argv: list[str]) -> bool:
    return (argv[:1] == ["emulate"] or argv[:2] == ["bench", "emulate"]) and not {"-h", "--help"} & set(argv)


def _lockstep(argv: list[str]) -> bool:
    """`--clock lockstep` as written in full (otherwise the starter imports the solvers
    too, which costs only time)."""
    return "--clock=lockstep" in argv or any(a == "--clock" and b == "lockstep" for a, b in zip(argv, argv[1:]))


if __name__ == "__main__":
    sys.exit(main())
