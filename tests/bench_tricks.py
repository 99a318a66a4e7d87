"""The speed tricks that replace a library call (or a default), each timed against it in the
same process: `simulate` of paper-emu-nonsymmetric (60 s, v2v 100 +- 20 ms uniform jitter,
5% loss), written to an MCAP file, with the trick and without it, alternated. Prints each
trick's median run time both ways and their ratio (docs/benchmarks.md). Each trick has its
test against the library it replaces (tests/test_network_draws.py, tests/test_logs.py,
tests/test_bargaining_solver.py).

    python tests/bench_tricks.py [--pairs 5]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer

from coopcruise.agents import exact
from coopcruise.bus.engine import network
from coopcruise.bus.log import recorder
from coopcruise.scenarios.load import load_scenario
from coopcruise.tools.simulate import simulate

OVERRIDES = ["duration_s=60", "network.v2v.delay_ms=100", "network.v2v.jitter_ms=20", "network.v2v.loss=0.05"]


@contextmanager
def numpys_generator():
    """A generator built per message, as the network model's definition has it."""
    def generator(self, lk, values, seq):
        return np.random.default_rng([*values, seq])

    real = network.NetworkModel._generator
    network.NetworkModel._generator = generator
    try:
        yield
    finally:
        network.NetworkModel._generator = real


@contextmanager
def public_solve():
    """np.linalg.solve, checks and all."""
    real, exact._solve1 = exact._solve1, None
    try:
        yield
    finally:
        exact._solve1 = real


@contextmanager
def librarys_writer():
    """The mcap library's writer, which writes the same bytes."""
    real = recorder.ChunkedWriter
    recorder.ChunkedWriter = lambda stream, chunk_size: Writer(stream, compression=CompressionType.NONE,
                                                               chunk_size=chunk_size)
    try:
        yield
    finally:
        recorder.ChunkedWriter = real


TRICKS = {
    "the network model's PCG64 stream in plain integers (network.Pcg64Stream)": numpys_generator,
    "LAPACK's solve without np.linalg.solve's checks (exact._lin_solve)": public_solve,
    "the lean MCAP writer (bus/log/mcap_writer.py)": librarys_writer,
}


def one_run(out: Path) -> float:
    sc = load_scenario("paper-emu-nonsymmetric", OVERRIDES)
    t0 = time.perf_counter()
    with recorder.McapRecorder.to_path(out) as rec:
        simulate(sc, rec.write)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=5)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run.mcap"
        one_run(out)  # imports and first-call costs, in neither column
        for name, without in TRICKS.items():
            on, off = [], []
            for _ in range(args.pairs):
                on.append(one_run(out))
                with without():
                    off.append(one_run(out))
            a, b = statistics.median(on), statistics.median(off)
            print(f"{name}: {a:.3f} s with it, {b:.3f} s without ({b / a:.3f}x; "
                  f"{min(on):.3f}-{max(on):.3f} against {min(off):.3f}-{max(off):.3f})", flush=True)


if __name__ == "__main__":
    main()
