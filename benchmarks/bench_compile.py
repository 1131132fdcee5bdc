"""How long ``torch.compile`` of the hand-written update takes at the first update.

For each net, a model as ``python -m truck_lanes.run net=<net>`` builds it (the composed Hydra
config through ``make_model``, compiled update on) collects ``--warmup`` random transitions;
then ``train()`` is called directly, once per update. The first call compiles; its wall time
less the median of the following calls is the compile time. Each repeat runs in a fresh
process with an empty inductor cache (``TORCHINDUCTOR_CACHE_DIR`` in a temporary folder), so
the figure is that of a first run on a machine, not of a cache hit.

Usage::

    python benchmarks/bench_compile.py --out results/benchmarks/compile.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent


def one(net: str, warmup: int, updates: int) -> dict[str, float]:
    """Compile and steady update time of one fresh model, in this process [s]."""
    import torch as th

    sys.path.insert(0, str(HERE))
    from bench_training import run_config

    from truck_lanes.agents.training import make_env, make_model

    th.set_num_threads(1)
    th.set_flush_denormal(True)
    cfg = run_config(net, warmup, "train.compile_update=true")
    model = make_model(cfg, make_env(cfg))
    model.learn(warmup)  # fills the buffer with random steps, no update yet
    times = []
    for _ in range(updates + 1):
        t0 = time.perf_counter()
        model.train(gradient_steps=1, batch_size=cfg.train.batch_size)
        times.append(time.perf_counter() - t0)
    steady = statistics.median(times[1:])
    return {"first_update_s": times[0], "steady_update_s": steady, "compile_s": times[0] - steady}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--nets", nargs="+", default=["cnn", "fcnn"], choices=["cnn", "fcnn"])
    ap.add_argument("--repeats", type=int, default=2, help="fresh processes per net")
    ap.add_argument("--warmup", type=int, default=200, help="random transitions before")
    ap.add_argument("--updates", type=int, default=50, help="timed updates after the first")
    ap.add_argument("--out", type=Path, default=None, help="write the figures as JSON")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(one(args.child, args.warmup, args.updates)))
        return
    import torch as th

    record: dict[str, Any] = {
        "command": "python benchmarks/bench_compile.py " + " ".join(sys.argv[1:]),
        "torch": th.__version__,
        "cpu_count": os.cpu_count(),
        "load_average_at_start": os.getloadavg(),
    }
    for net in args.nets:
        runs = []
        for _ in range(args.repeats):
            with tempfile.TemporaryDirectory() as cache:
                env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": cache}
                cmd = [sys.executable, __file__, "--child", net]
                cmd += ["--warmup", str(args.warmup), "--updates", str(args.updates)]
                out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True)
            runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
            print(f"[{net}] compile {runs[-1]['compile_s']:.1f} s", flush=True)
        compile_s = [r["compile_s"] for r in runs]
        record[net] = {
            "runs": runs,
            "compile_s_min": min(compile_s),
            "compile_s_max": max(compile_s),
        }
    record["load_average_at_end"] = os.getloadavg()
    text = json.dumps(record, indent=1)
    print(text)
    if args.out:
        args.out.write_text(text + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
