"""Kernels of the FCNN update in isolation: matmul layouts, bfloat16, RMSprop.

Thread CPU time (``time.thread_time``), best of several trials, one thread, flushed
denormals, so that time slices lost to other processes on a loaded machine do not count.

    python benchmarks/bench_fcnn_kernels.py
"""

from __future__ import annotations

import time
from collections.abc import Callable

import torch as th


def bench(fns: dict[str, Callable[[], object]], trials: int = 9, reps: int = 200) -> None:
    res: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(trials):
        for k, fn in fns.items():
            for _ in range(10):
                fn()
            t0 = time.thread_time()
            for _ in range(reps):
                fn()
            res[k].append((time.thread_time() - t0) / reps * 1e6)
    for k, v in res.items():
        print(f"{k:44s} min {min(v):7.1f} µs   median {sorted(v)[len(v) // 2]:7.1f} µs")


def main() -> None:
    th.set_num_threads(1)
    th.set_flush_denormal(True)
    w = th.randn(512, 512)
    wt = w.t().contiguous()
    h32, h64, gfm = th.randn(512, 32), th.randn(512, 64), th.randn(512, 32)
    a32, a64, g = th.randn(32, 512), th.randn(64, 512), th.randn(32, 512)
    print("fp32, 512x512 layer, M rows of the batch:")
    bench(
        {
            "forward  a32 @ W.t()  (SB3 layout, NT)": lambda: a32 @ w.t(),
            "forward  a64 @ W.t()  (SB3 layout, NT)": lambda: a64 @ w.t(),
            "forward  a32 @ Wt     (NN)": lambda: a32 @ wt,
            "forward  a64 @ Wt     (NN)": lambda: a64 @ wt,
            "forward  W @ H32      (feature-major, NN)": lambda: w @ h32,
            "forward  W @ H64      (feature-major, NN)": lambda: w @ h64,
            "input grad  g @ W     (NN)": lambda: g @ w,
            "input grad  W.t() @ G (feature-major, TN)": lambda: w.t() @ gfm,
            "weight grad g.t() @ a (TN, inner dim 32)": lambda: g.t() @ a32,
            "weight grad G @ H.t() (feature-major, NT)": lambda: gfm @ h32.t(),
            "greedy  1 row @ W.t()": lambda: a32[:1] @ w.t(),
        }
    )
    wb, ab, a32b, gb = w.bfloat16(), a64.bfloat16(), a32.bfloat16(), g.bfloat16()
    print("bfloat16 (oneDNN; AMX where the CPU has it):")
    bench(
        {
            "forward  a64 @ W.t()": lambda: ab @ wb.t(),
            "forward  a32 @ W.t()": lambda: a32b @ wb.t(),
            "input grad  g @ W": lambda: gb @ wb,
            "weight grad g.t() @ a": lambda: gb.t() @ a32b,
            "cast of W, float32 -> bfloat16": lambda: w.bfloat16(),
        }
    )
    n = 280_070  # Agent2-FCNN parameters
    flat, sq, gr, lr = th.randn(n), th.rand(n), th.randn(n) * 1e-3, th.tensor(2.5e-4)

    def rms(flat: th.Tensor, sq: th.Tensor, g: th.Tensor, lr: th.Tensor) -> None:
        sq.mul_(0.9).add_(g * g * 0.1)
        flat.sub_(lr * g / (sq.sqrt() + 1e-7))

    compiled = th.compile(rms, fullgraph=True, options={"cpp_wrapper": True})

    def eager() -> None:
        sq.mul_(0.9).addcmul_(gr, gr, value=0.1)
        flat.addcdiv_(gr, sq.sqrt().add_(1e-7), value=-2.5e-4)

    print(f"RMSprop over {n:,} parameters:")
    bench(
        {
            "compiled (one fused loop)": lambda: compiled(flat, sq, gr, lr),
            "eager (three in-place ops)": eager,
            "a copy of the parameters": lambda: gr.clone(),
        }
    )


if __name__ == "__main__":
    main()
