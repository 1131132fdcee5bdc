"""Time ``BatchedSim.episode_end``, the end-of-decision check of every env step.

For one row (the env) and for 1,000 rows (the evaluation harness), best of 7 repeats of
``timeit``, in µs per call. Runs against any tree of the code::

    cd <tree> && PYTHONPATH=<tree> python /path/to/benchmarks/bench_episode_end.py
"""

from __future__ import annotations

import functools
import timeit

import numpy as np

import truck_lanes
from truck_lanes.sim import BatchedSim, SimParams


def main() -> None:
    rng = np.random.default_rng(0)
    for n in (1, 1000):
        sim = BatchedSim(SimParams(), batch_size=n)
        for row in range(n):
            sim.reset(row, rng)
        rows = np.arange(n, dtype=np.int64)
        sim.episode_end(rows)  # the first call compiles or loads the kernel
        number = 20_000 if n == 1 else 2_000
        call = functools.partial(sim.episode_end, rows)
        best = min(timeit.repeat(call, number=number, repeat=7))
        print(f"{truck_lanes.__file__}: episode_end, {n} rows: {best / number * 1e6:.2f} µs")


if __name__ == "__main__":
    main()
