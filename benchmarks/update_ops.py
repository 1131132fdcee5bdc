"""ATen operations per uncompiled DoubleDQN update, counted by the torch profiler.

Unlike wall time, the count does not depend on the machine's load, so it compares two trees
of the code even while other processes share the cores. The model is the one
``benchmarks/bench_training.py`` of the tree times as ``double_dqn`` (the hand-written update,
uncompiled), past its warm-up; the count is over 100 updates.

    python benchmarks/update_ops.py                    # this checkout
    python benchmarks/update_ops.py --tree ../before   # another worktree (e.g. 7c916d1)
    python benchmarks/update_ops.py --net fcnn --table # also the most frequent operations
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch as th
from cpu_time import load_bench  # the sibling script: one way to import another tree
from torch.profiler import ProfilerActivity, profile


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tree", type=Path, default=Path(__file__).resolve().parent.parent)
    ap.add_argument("--net", choices=["cnn", "fcnn"], default="cnn")
    ap.add_argument("--updates", type=int, default=100)
    ap.add_argument("--table", action="store_true", help="print the 25 most frequent ops")
    args = ap.parse_args()
    tree = args.tree.resolve()
    bench = load_bench(tree)  # that tree's truck_lanes, not the installed one
    th.set_num_threads(1)
    _, model = bench.run("double_dqn", args.net, "linear", 300, 1000)
    model.train(gradient_steps=50, batch_size=32)  # warm
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        model.train(gradient_steps=args.updates, batch_size=32)
    events = prof.key_averages()
    n_ops = sum(e.count for e in events) / args.updates
    print(f"{tree}: {args.net}, {n_ops:.0f} ATen operations per update (mean of {args.updates})")
    if args.table:
        print(events.table(sort_by="count", row_limit=25))


if __name__ == "__main__":
    main()
