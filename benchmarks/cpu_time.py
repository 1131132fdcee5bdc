"""Training or evaluation speed of one tree of the code, timed in the main thread's CPU time.

On a machine whose cores are busy with training runs, wall-clock figures mostly measure the
other processes. CPU time counts only this thread's own execution, so two trees timed this way
under the same load compare much better (what another process does to the shared caches still
shows). It runs ``benchmarks/bench_training.py`` of the given tree with its clock
(``time.perf_counter``) replaced by ``time.thread_time``: the same protocol, another clock::

    python benchmarks/cpu_time.py --tree ../before --kind double_dqn_compiled --net fcnn --reps 3
    python benchmarks/cpu_time.py --eval --net cnn --reps 3       # 1,000-episode evaluations
    python benchmarks/cpu_time.py --kind double_dqn_compiled --profile after.prof

Each line of output is one JSON record. ``--profile`` also writes a cProfile (CPU-time clock)
of one more repeat. Run it for two trees in turn, alternating, as ``before_after.sh`` does.
"""

from __future__ import annotations

import argparse
import cProfile
import importlib.util
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any


def load_bench(tree: Path) -> Any:
    """That tree's ``bench_training`` module, importing that tree's ``truck_lanes``."""
    sys.path.insert(0, str(tree))
    spec = importlib.util.spec_from_file_location("bench", tree / "benchmarks/bench_training.py")
    assert spec is not None and spec.loader is not None
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    return bench


def profile_timed_steps(bench: Any, prof: cProfile.Profile) -> None:
    """Have the bench's timer run ``prof`` over the timed steps only (past any compile)."""
    base = bench.Timer

    class ProfilingTimer(base):  # type: ignore[misc, valid-type]
        def _on_step(self) -> bool:
            if self.t0 is None and self.num_timesteps >= self.start_at:
                prof.enable()
            return bool(super()._on_step())

        def _on_training_end(self) -> None:
            prof.disable()
            super()._on_training_end()

    bench.Timer = ProfilingTimer


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tree", type=Path, default=Path(__file__).resolve().parent.parent)
    ap.add_argument("--kind", default="double_dqn_compiled", help="bench_training.run's kind")
    ap.add_argument("--net", choices=["cnn", "fcnn"], default="fcnn")
    ap.add_argument("--steps", type=int, default=3000, help="timed env steps per repeat")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--eval", action="store_true", help="time evaluations instead of training")
    ap.add_argument("--profile", type=Path, default=None, help="cProfile one more repeat")
    args = ap.parse_args()
    tree = args.tree.resolve()
    time.perf_counter = time.thread_time  # the bench's clock, for this process
    import torch as th

    th.set_num_threads(1)
    th.set_flush_denormal(True)
    bench = load_bench(tree)
    commit = subprocess.run(
        ["git", "-C", str(tree), "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    record: dict[str, Any] = {"tree": str(tree), "commit": commit, "net": args.net}

    if args.eval:
        _, model = bench.run("double_dqn", args.net, "linear", 10, 1000)

        def once() -> float:
            return float(bench.eval_time(model))

        record["eval_cpu_s"] = [once() for _ in range(args.reps)]
    else:
        record["kind"] = args.kind

        def once() -> float:
            return float(bench.run(args.kind, args.net, "linear", args.steps, 1000)[0])

        record["train_steps_per_cpu_s"] = [once() for _ in range(args.reps)]
    if args.profile is not None:
        prof = cProfile.Profile(time.thread_time)
        if args.eval:
            prof.enable()
            once()
            prof.disable()
        else:
            profile_timed_steps(bench, prof)
            once()
        prof.dump_stats(args.profile)
        record["profile"] = str(args.profile)
    print(json.dumps(record))


if __name__ == "__main__":
    main()
