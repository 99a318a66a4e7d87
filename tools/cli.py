"""The `coopcruise` command line. Argument parsing only: each command calls a typed
function. Bad input (a scenario, a log, an option) is one line on stderr and exit 2."""

from __future__ import annotations

import argparse
import os
import sys

# One OpenBLAS thread in every coopcruise process, set before numpy loads (a value the
# user set stands): the solves' products are of a few dozen rows, and OpenBLAS's threads
# only take the cores from the other processes of a sweep or an emulation. Every process the
# command starts inherits it: sweep workers, emulated nodes, containers' commands.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from .commands import logs, nodes, runs, scenarios  # noqa: E402
from .commands.common import EXIT_USAGE, Interrupted, UsageError  # noqa: E402
from ..scenarios.load import ScenarioError  # noqa: E402
from ..settings import SettingsError  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="coopcruise", description="Cooperative cruise control by Nash-bargaining MPC")
    sub = ap.add_subparsers(dest="command", required=True)
    runs.add_simulate(sub)
    runs.add_emulate(sub)
    logs.add_view(sub)
    nodes.add_node(sub)
    nodes.add_router(sub)
    nodes.add_keys(sub)
    nodes.add_compose(sub)
    logs.add_replay(sub)
    logs.add_metrics(sub)
    logs.add_plot(sub)
    logs.add_export(sub)
    logs.add_merge(sub)
    runs.add_bench(sub)
    scenarios.add_presets(sub)
    scenarios.add_scenario(sub)
    runs.add_sweep(sub)
    runs.add_string_stability(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    from ..bus.zenoh.access import KeysError
    from .runlog import LogError

    args = build_parser().parse_args(argv)
    try:
        return args.fn(args)
    except (ScenarioError, LogError, UsageError, KeysError, SettingsError) as exn:
        print(f"coopcruise: {exn}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt as exn:  # Interrupted says where what was done so far is
        print(f"coopcruise: interrupted{'; ' + str(exn) if isinstance(exn, Interrupted) else ''}", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `coopcruise ... | head`: the reader has what it wanted
        sys.stderr.close()
        return 0
    except ModuleNotFoundError as exn:  # an extra this installation lacks (a node image is lean)
        top = (exn.name or "").split(".")[0]
        if top not in EXTRAS:
            raise
        print(f"coopcruise: {argv_command(argv)}: needs {top}, which comes with pip install "
              f"'coopcruise[{EXTRAS[top]}]'", file=sys.stderr)
        return EXIT_USAGE


# the modules of the extras (pyproject.toml), by the extra that brings each
EXTRAS = {"matplotlib": "analysis", "pyarrow": "analysis", "pandas": "analysis", "foxglove": "analysis",
          "dask": "cluster", "distributed": "cluster", "daqp": "examples", "jupytext": "notebook"}


def argv_command(argv: list[str] | None) -> str:
    words = [a for a in (sys.argv[1:] if argv is None else argv) if not a.startswith("-")]
    return words[0] if words else "coopcruise"


if __name__ == "__main__":
    sys.exit(main())
