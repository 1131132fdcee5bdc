"""Training or evaluation speed of one tree of the code, timed in the main thread's CPU time.

On a machine whose cores are busy with training runs, wall-clock figures mostly measure the
other processes. CPU time counts only this thread's own execution, so two trees timed this way
under the same load compare much better (what another process does to the shared caches still
shows). It runs ``benchmarks/bench_training.py`` of the given tree with its clock
(``time.perf_counter``) replaced by ``time.thread_time``: the same protocol, another clock::

    python benchmarks/cpu_time.py --tree ../before --kind double_dqn_compiled --net fcnn --reps 3
    python benchmarks/cpu_time.py --eval --net cnn --reps 3       # 1,000-episode evaluations
    python benchmarks/cpu_time.py --sim --reps 3                  # bench_env.py's figures
    python benchmarks/cpu_time.py --kind double_dqn_compiled --profile after.prof
    python benchmarks/cpu_time.py --summarize ab.jsonl            # medians of a cpu_time_ab run

Each line of output is one JSON record. ``--profile`` also writes a cProfile (CPU-time clock)
of one more repeat. Run it for two trees in turn, alternating, as ``before_after.sh`` does.
"""

from __future__ import annotations

import argparse
import cProfile
import importlib.util
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any


def load_bench(tree: Path, script: str = "bench_training") -> Any:
    """That tree's ``benchmarks/<script>.py`` module, importing that tree's ``truck_lanes``.

    The tree goes first on ``sys.path``. That wins over an editable install of another
    checkout, whose finder setuptools appends to ``sys.meta_path`` after the path finder; but
    not over a ``truck_lanes`` this process has already imported. So the module actually
    imported is checked, and a mismatch stops the run rather than timing the wrong tree.

    Raises:
        SystemExit: ``truck_lanes`` was imported from outside ``tree``.
    """
    sys.path.insert(0, str(tree))
    spec = importlib.util.spec_from_file_location("bench", tree / f"benchmarks/{script}.py")
    assert spec is not None and spec.loader is not None
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    where = imported_package()
    if not where.is_relative_to(tree.resolve()):
        raise SystemExit(f"--tree {tree}: truck_lanes was imported from {where}, not that tree")
    return bench


def imported_package() -> Path:
    """The directory of the ``truck_lanes`` this process uses (importing it if need be)."""
    import truck_lanes

    assert truck_lanes.__file__ is not None
    return Path(truck_lanes.__file__).resolve().parent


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


def sim_cpu_times(bench: Any, args: argparse.Namespace) -> dict[str, list[float]]:
    """A tree's ``bench_env`` figures in CPU time, ``args.reps`` repeats of each.

    The first, compiling call of each kernel is made before any timing.
    """
    from truck_lanes import ENV_IDS as envs  # the tree's own package, which bench imported

    cases = [(s, a) for s in ("highway", "overtake") for a in ("agent1", "agent2")]
    t0 = time.thread_time()
    for s, a in cases:
        bench.env_steps_per_second(envs[s], a, 100)
        bench.eval_wall_time(s, "reference", 10)
    # With an empty NUMBA_CACHE_DIR, this is the cold compile of the simulator's kernels.
    out: dict[str, list[float]] = {
        "first calls (compile or cache load), cpu s": [time.thread_time() - t0]
    }
    for _ in range(args.reps):
        for s, a in cases:
            r = bench.env_steps_per_second(envs[s], a, args.sim_steps)
            out.setdefault(f"{s} {a} env steps/cpu s", []).append(float(r["steps_per_s"]))
        for s in ("highway", "overtake"):
            for policy in ("reference", "stay"):
                e = bench.eval_wall_time(s, policy, 1000)
                key = f"evaluate {policy} {s} x1000, cpu s, v̄_ref cached"
                out.setdefault(key, []).append(float(e["seconds_reference_cached"]))
    return out


# Fields that say where a record was measured, not what was measured.
_IDENTITY = ("tree", "commit", "truck_lanes", "profile")


def _values(rows: list[dict[str, Any]], settings: dict[str, Any], key: str) -> list[float]:
    """Every repeat of figure ``key`` in the records measured with ``settings``."""
    same = [r for r in rows if all(r.get(n) == v for n, v in settings.items())]
    return [float(x) for r in same for x in r.get(key, [])]


def _share_greater(after: list[float], before: list[float]) -> str:
    """Of all (after, before) pairs of repeats, the share where after is larger (ties: half).

    Mann-Whitney's U over the number of pairs: 0.5 when the two sets mix evenly, 0 or 1 when
    they do not overlap at all. It says how far the trees separate beyond the noise.
    """
    if not after or not before:
        return "–"
    wins = sum((a > b) + 0.5 * (a == b) for a in after for b in before)
    return f"{wins / (len(after) * len(before)):.2f}"


def summarize(path: Path, after_tree: Path) -> str:
    """The medians of a ``cpu_time_ab.sh`` output, before against after, as a markdown table.

    Rows measured in ``after_tree`` are "after"; those of the one other tree are "before".
    """
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.startswith("{")]
    trees = {r["tree"] for r in rows}
    if str(after_tree) not in trees or len(trees) != 2:
        raise SystemExit(f"{path}: expected rows of {after_tree} and one other tree, got {trees}")
    after = [r for r in rows if r["tree"] == str(after_tree)]
    before = [r for r in rows if r["tree"] != str(after_tree)]
    # A figure is a list-valued field of the records with the same settings (net, kind, ...):
    # one file may hold several, e.g. evaluations and training steps of two nets.
    figures: dict[str, tuple[dict[str, Any], str]] = {}
    for r in rows:
        settings = {k: v for k, v in r.items() if not isinstance(v, list) and k not in _IDENTITY}
        for k, v in r.items():
            if isinstance(v, list):
                label = k + "".join(f", {name} {value}" for name, value in settings.items())
                figures.setdefault(label, (settings, k))
    out = [
        # Records written before the commit was recorded name only their tree.
        f"{path.name}: before {before[0].get('commit', before[0]['tree'])}, "
        f"after {after[0].get('commit', after[0]['tree'])} "
        f"({len(before)} and {len(after)} processes)",
        "| figure (CPU time) | before (median) | after (median) | after/before "
        "| share of repeat pairs with after > before |",
        "|---|---|---|---|---|",
    ]
    for label, (settings, k) in figures.items():
        bs, as_ = _values(before, settings, k), _values(after, settings, k)
        b = f"{statistics.median(bs):,.3f}" if bs else "–"
        a = f"{statistics.median(as_):,.3f}" if as_ else "–"
        ratio = f"{statistics.median(as_) / statistics.median(bs):.3f}" if bs and as_ else "–"
        out.append(f"| {label} | {b} | {a} | {ratio} | {_share_greater(as_, bs)} |")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tree", type=Path, default=Path(__file__).resolve().parent.parent)
    ap.add_argument("--kind", default="double_dqn_compiled", help="bench_training.run's kind")
    ap.add_argument("--net", choices=["cnn", "fcnn"], default="fcnn")
    ap.add_argument("--steps", type=int, default=3000, help="timed env steps per repeat")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--eval", action="store_true", help="time evaluations instead of training")
    ap.add_argument(
        "--sim",
        action="store_true",
        help="time bench_env.py's env steps and reference-policy evaluations instead",
    )
    ap.add_argument("--sim-steps", type=int, default=50_000, help="random env steps per env")
    ap.add_argument("--profile", type=Path, default=None, help="cProfile one more repeat")
    ap.add_argument(
        "--summarize", type=Path, default=None, help="print the medians of a cpu_time_ab output"
    )
    args = ap.parse_args()
    if args.summarize is not None:
        print(summarize(args.summarize, args.tree.resolve()))
        return
    if args.sim and (args.eval or args.profile is not None):
        ap.error("--sim takes neither --eval nor --profile")
    tree = args.tree.resolve()
    time.perf_counter = time.thread_time  # the bench's clock, for this process
    import torch as th

    th.set_num_threads(1)
    th.set_flush_denormal(True)
    commit = subprocess.run(
        ["git", "-C", str(tree), "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    if subprocess.run(["git", "-C", str(tree), "diff", "--quiet", "HEAD"]).returncode:
        commit += "+changes"  # the working tree differs from the commit
    bench = load_bench(tree, "bench_env" if args.sim else "bench_training")
    record: dict[str, Any] = {
        "tree": str(tree),
        "commit": commit,
        "truck_lanes": str(imported_package()),
    }
    if args.sim:
        print(json.dumps({**record, **sim_cpu_times(bench, args)}))
        return
    record["net"] = args.net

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
