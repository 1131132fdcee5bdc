"""End-to-end training speed of DoubleDQN against stock SB3 DQN.

Both run in this process, one after the other, on TruckHighway-v0 with Agent2, one thread,
flushed denormals. Every DoubleDQN is the model ``python -m truck_lanes.run net=<net>`` trains
(the composed Hydra config, through ``make_model``), with a 100,000-transition replay memory
and learning from step ``--warmup``; only the update engine differs between the rows. Stock
SB3 DQN gets the same hyperparameters, network and RMSProp from that config and is run as
shipped otherwise (its max-over-target update, its predict path, its buffer and its default
gradient clipping): that is the baseline the speed-up is measured against.

Measured: training steps/s after ``learning_starts`` (the steady state of a 2M-step run), and
the time of one full evaluation (1,000 episodes, greedy). A 2M-step run evaluates 40 times, so

    projected run time = warm-up + (2M − warm-up) / train steps/s + 40 · evaluation time

and "end-to-end steps/s" is 2M over that. For the FCNN the script also times single-thread
sgemm on the net's own shapes, to say how close training comes to this core's matmul rate.

Usage::

    python benchmarks/bench_training.py                # CNN and FCNN, ~2 minutes
    python benchmarks/bench_training.py --nets cnn --steps 6000
    python benchmarks/bench_training.py --only-compiled --eps 0.1   # the late phase

``--only-compiled`` times the CLI's configurations side by side in one process: the compiled
update on SB3's ``DummyVecEnv``, on ``SingleEnvVecEnv`` (the training run's VecEnv) and,
with it, ``train.precision=bf16``. ``--eps 0.1`` fixes ε at its final value for the timed
steps (three quarters of a 2M-step run), where the greedy action comes from the update; by
default ε ≈ 1 (the first steps after learning starts).
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import torch as th
from hydra import compose, initialize_config_dir, initialize_config_module
from omegaconf import OmegaConf
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import BaseCallback

import truck_lanes  # noqa: F401
from truck_lanes.agents import SB3Policy
from truck_lanes.agents.config import RunConfig
from truck_lanes.agents.training import make_env, make_model, policy_kwargs
from truck_lanes.agents.vec_env import wrap_single_env
from truck_lanes.envs.evaluation import evaluate
from truck_lanes.run import CONFIG_PATH

PAPER_STEPS = 2_000_000
PAPER_EVALS = 40
BUFFER_SIZE = 100_000


class Timer(BaseCallback):
    """Wall time between the first training step and the end."""

    def __init__(self, start_at: int) -> None:
        super().__init__()
        self.start_at = start_at
        self.t0: float | None = None
        self.n0 = 0
        self.t1 = 0.0
        self.n1 = 0

    def _on_step(self) -> bool:
        if self.t0 is None and self.num_timesteps >= self.start_at:
            self.t0, self.n0 = time.perf_counter(), self.num_timesteps
        return True

    def _on_training_end(self) -> None:
        self.t1, self.n1 = time.perf_counter(), self.model.num_timesteps

    @property
    def steps_per_second(self) -> float:
        assert self.t0 is not None
        return (self.n1 - self.n0) / (self.t1 - self.t0)


def _hydra_config() -> Any:
    """Hydra's config search path of ``python -m truck_lanes.run``."""
    if CONFIG_PATH.startswith("pkg://"):
        return initialize_config_module(CONFIG_PATH.removeprefix("pkg://"), version_base="1.3")
    return initialize_config_dir(config_dir=CONFIG_PATH, version_base="1.3")


def run_config(net: str, learning_starts: int, *overrides: str) -> RunConfig:
    """The config ``python -m truck_lanes.run`` composes for Agent2-``net`` on the highway."""
    with _hydra_config():
        cfg = compose(
            "config",
            overrides=[
                "agent=agent2",
                f"net={net}",
                "env=highway",
                "seed=0",
                f"train.buffer_size={BUFFER_SIZE}",
                f"train.learning_starts={learning_starts}",
                *overrides,
            ],
        )
    run_cfg = OmegaConf.to_object(cfg)
    assert isinstance(run_cfg, RunConfig)
    return run_cfg


def stock_dqn(cfg: RunConfig, env: Any) -> DQN:
    """SB3's own DQN with the config's hyperparameters, network and RMSProp.

    The arguments are the ones ``make_model`` gives DoubleDQN, where stock DQN has them,
    except ``max_grad_norm``: stock DQN keeps its default clipping (as shipped).
    """
    accepted = set(inspect.signature(DQN).parameters) - {"max_grad_norm"}
    kwargs = {k: v for k, v in cfg.train.algorithm_kwargs().items() if k in accepted}
    return DQN(
        "MlpPolicy",
        env,
        **kwargs,
        # SB3's schedule is a fraction of the run: 1 → 0.1 within the timed steps.
        exploration_fraction=0.25,
        policy_kwargs=policy_kwargs(cfg),
        seed=cfg.seed,
        device=cfg.device,
    )


def run(
    kind: str, net: str, impl: str, steps: int, warmup: int, eps: float | None = None
) -> tuple[float, Any]:
    """Train steps/s of one kind of model, timed after learning starts (and any compile).

    Args:
        kind: ``"stock"`` (SB3's DQN), ``"double_dqn"`` (the hand-written update,
            uncompiled), ``"double_dqn_autograd"`` (SB3's autograd update) or
            ``"double_dqn_compiled[_lean][_bf16]"``: the compiled update, on SB3's
            ``DummyVecEnv`` or, with ``_lean``, on the training run's ``SingleEnvVecEnv``;
            ``_bf16`` adds ``train.precision=bf16``.
        net: ``"cnn"`` or ``"fcnn"``.
        impl: The CNN's implementation for stock SB3 (``"conv1d"`` or ``"linear"``).
        steps: Timed env steps.
        warmup: ``learning_starts`` of the bench.
        eps: A fixed ε for the whole run (None: the paper's schedule, ε ≈ 1 here).
    """
    overrides = [f"net.conv_impl={impl}"] if kind == "stock" else []
    if eps is not None:
        overrides += [f"train.exploration_initial_eps={eps}", f"train.exploration_final_eps={eps}"]
    if kind == "stock":
        cfg = run_config(net, warmup, *overrides)
        model: DQN = stock_dqn(cfg, make_env(cfg))
        if eps is not None:
            model.exploration_schedule = lambda _progress: eps
    else:
        compiled = kind.startswith("double_dqn_compiled")
        overrides.append(f"train.compile_update={str(compiled).lower()}")
        if kind.endswith("_bf16"):
            overrides.append("train.precision=bf16")
        cfg = run_config(net, warmup, *overrides)
        extra = {"manual_grad": False} if kind == "double_dqn_autograd" else {}
        env = wrap_single_env(make_env(cfg)) if "_lean" in kind else make_env(cfg)
        model = make_model(cfg, env, **extra)
    # The timer starts 200 updates after learning starts: past any compile.
    timer = Timer(warmup + 200)
    model.learn(warmup + 200 + steps, callback=timer)
    return timer.steps_per_second, model


def eval_time(model: DQN) -> float:
    evaluate(SB3Policy(model), "highway", 1000)  # caches the reference driver's episodes
    t0 = time.perf_counter()
    evaluate(SB3Policy(model), "highway", 1000)
    return time.perf_counter() - t0


def projected(train_sps: float, warmup_sps: float, t_eval: float) -> float:
    learning_starts = RunConfig().train.learning_starts
    return (
        learning_starts / warmup_sps
        + (PAPER_STEPS - learning_starts) / train_sps
        + PAPER_EVALS * t_eval
    )


def warmup_sps(n: int = 5000) -> float:
    cfg = run_config("cnn", 10**9)
    m = make_model(cfg, make_env(cfg))
    t0 = time.perf_counter()
    m.learn(n)
    return n / (time.perf_counter() - t0)


def sgemm_gflops(rows: int = 32, reps: int = 3000) -> float:
    """Single-thread matmul rate on the FCNN's big layer (rows×512 @ 512×512)."""
    a, w = th.randn(rows, 512), th.randn(512, 512)
    for _ in range(200):
        a @ w
    t0 = time.perf_counter()
    for _ in range(reps):
        a @ w
    return 2 * rows * 512 * 512 * reps / (time.perf_counter() - t0) / 1e9


def fcnn_flops_per_step(n_actions: int = 6, batch: int = 32) -> float:
    """Multiply-add FLOPs per env step of DoubleDQN with the FCNN (see the module doc)."""
    per_row = 2 * (27 * 512 + 512 * 512 + 512 * n_actions)
    # online fwd (s) + online fwd (s', no grad) + target fwd (s') + backward ≈ 2 fwd
    # (the first layer's input gradient is skipped, a small saving ignored here),
    # plus the greedy action's forward on one row.
    return per_row * (batch * 5 + 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--nets", nargs="+", default=["cnn", "fcnn"], choices=["cnn", "fcnn"])
    ap.add_argument("--steps", type=int, default=0, help="timed steps (default per net)")
    ap.add_argument("--warmup", type=int, default=1000, help="learning_starts of the bench")
    ap.add_argument("--skip-stock", action="store_true")
    ap.add_argument("--out", type=Path, default=None, help="write the figures as JSON")
    ap.add_argument("--only-compiled", action="store_true", help="the compiled variants only")
    ap.add_argument("--eps", type=float, default=None, help="fixed ε (default: the schedule)")
    args = ap.parse_args()
    record: dict[str, Any] = {
        "command": "python benchmarks/bench_training.py " + " ".join(sys.argv[1:]),
        "torch": th.__version__,
        "load_average_at_start": os.getloadavg(),
    }
    th.set_num_threads(1)
    th.set_flush_denormal(True)
    print(f"torch {th.__version__}, threads {th.get_num_threads()}, flush_denormal on")
    w_sps = warmup_sps()
    record["warmup_steps_per_s"] = w_sps
    print(f"warm-up (random actions, no training): {w_sps:,.0f} steps/s")
    if args.only_compiled:
        only_compiled(args, record)
        return
    for net in args.nets:
        steps = args.steps or (8000 if net == "cnn" else 3000)
        ours, model = run("double_dqn", net, "linear", steps, args.warmup)
        t_eval = eval_time(model)
        total = projected(ours, w_sps, t_eval)
        print(
            f"\n[{net}] DoubleDQN, hand-written update uncompiled (train.compile_update=false):"
            f" {ours:,.0f} train steps/s; evaluation (1000 episodes)"
            f" {t_eval:.2f} s; projected 2M-step run {total / 60:.1f} min"
            f" = {PAPER_STEPS / total:,.0f} end-to-end steps/s"
        )
        rec: dict[str, Any] = {
            # The hand-written engine, uncompiled.
            "double_dqn_train_steps_per_s": ours,
            "eval_s": t_eval,
            "projected_2m_min": total / 60,
            "projected_end_to_end_steps_per_s": PAPER_STEPS / total,
        }
        comp, cmodel = run("double_dqn_compiled", net, "linear", steps, args.warmup)
        t_eval_c = eval_time(cmodel)
        total_c = projected(comp, w_sps, t_eval_c)
        rec.update(
            double_dqn_compiled_train_steps_per_s=comp,
            compiled_projected_2m_min=total_c / 60,
            compile_gain_train=comp / ours,
        )
        print(
            f"[{net}] DoubleDQN, compiled update (the default): {comp:,.0f} train steps/s;"
            f" projected 2M-step run {total_c / 60:.1f} min; {comp / ours:.2f}x uncompiled"
        )
        auto, _ = run("double_dqn_autograd", net, "linear", max(steps // 2, 1500), args.warmup)
        rec["double_dqn_autograd_train_steps_per_s"] = auto
        print(f"[{net}] DoubleDQN with autograd (manual_grad=False): {auto:,.0f} train steps/s")
        if not args.skip_stock:
            impl = "conv1d" if net == "cnn" else "linear"
            stock, smodel = run("stock", net, impl, max(steps // 3, 1500), args.warmup)
            stock_total = projected(stock, w_sps, eval_time(smodel))
            rec.update(
                stock_train_steps_per_s=stock,
                stock_projected_2m_min=stock_total / 60,
                speedup_train=ours / stock,
                speedup_end_to_end=stock_total / total,
                speedup_train_compiled=comp / stock,
                speedup_end_to_end_compiled=stock_total / total_c,
            )
            if net == "cnn":
                # Control: stock SB3 on our shared-linear form of the same CNN.
                lin, _ = run("stock", net, "linear", max(steps // 3, 1500), args.warmup)
                rec["stock_linear_extractor_train_steps_per_s"] = lin
                print(
                    f"[cnn] stock SB3 DQN on the shared-linear extractor: {lin:,.0f} train steps/s"
                )
            print(
                f"[{net}] stock SB3 DQN ({'Conv1d' if impl == 'conv1d' else 'MLP'}): "
                f"{stock:,.0f} train steps/s; projected 2M-step run {stock_total / 60:.1f} min"
                f"\n[{net}] speed-up: {ours / stock:.2f}x (training),"
                f" {stock_total / total:.2f}x (end to end); compiled update:"
                f" {comp / stock:.2f}x, {stock_total / total_c:.2f}x"
            )
        if net == "fcnn":
            peak = sgemm_gflops()
            achieved = fcnn_flops_per_step() * max(ours, comp) / 1e9  # the faster path
            rec.update(
                gflops_achieved=achieved, sgemm_gflops=peak, fraction_of_sgemm=achieved / peak
            )
            print(
                f"[fcnn] arithmetic: {fcnn_flops_per_step() / 1e6:.1f} MFLOP per step →"
                f" {achieved:.1f} GFLOP/s; single-thread sgemm (32×512·512×512):"
                f" {peak:.1f} GFLOP/s → {100 * achieved / peak:.0f}% of it"
            )
        record[net] = rec
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(record, indent=2))
        print(f"wrote {args.out}")


COMPILED_KINDS = (
    "double_dqn_compiled",
    "double_dqn_compiled_lean",
    "double_dqn_compiled_lean_bf16",
)


def only_compiled(args: argparse.Namespace, record: dict[str, Any]) -> None:
    """The compiled configurations, interleaved twice, best of the two (a loaded machine)."""
    record["eps"] = args.eps
    for net in args.nets:
        steps = args.steps or (8000 if net == "cnn" else 3000)
        rec: dict[str, Any] = {k: [] for k in COMPILED_KINDS}
        for _ in range(2):
            for kind in COMPILED_KINDS:
                sps, _ = run(kind, net, "linear", steps, args.warmup, args.eps)
                rec[kind].append(sps)
                print(f"[{net}] {kind}: {sps:,.0f} train steps/s", flush=True)
        best = {k: max(v) for k, v in rec.items()}
        base = best["double_dqn_compiled"]
        record[net] = {
            "train_steps_per_s": rec,
            "best_train_steps_per_s": best,
            "ratio_to_dummy_vec_env_fp32": {k: v / base for k, v in best.items()},
        }
        print(
            f"[{net}] best of two, ratio to DummyVecEnv fp32: "
            + ", ".join(f"{k} {v / base:.2f}x" for k, v in best.items())
        )
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(record, indent=2))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
