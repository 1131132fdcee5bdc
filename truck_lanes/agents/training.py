"""Build and run one training run from a :class:`~truck_lanes.agents.config.RunConfig`.

This is the Hydra-free core of ``python -m truck_lanes.run``: :func:`make_env`,
:func:`make_model` and :func:`train_run` take plain dataclasses and a run directory, so
tests and scripts can use them without composing a config.
"""

from __future__ import annotations

import importlib
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch as th
from stable_baselines3.common.logger import TensorBoardOutputFormat, configure

from truck_lanes.agents.callbacks import (
    EVAL_CSV,
    FINAL_MODEL_FILE,
    PaperEvalCallback,
    ProgressCallback,
    find_resume_point,
    format_duration,
    truncate_evaluations,
)
from truck_lanes.agents.config import RunConfig
from truck_lanes.agents.dqn import DoubleDQN
from truck_lanes.agents.networks import net_policy_kwargs
from truck_lanes.agents.per import PrioritizedReplayBuffer

log = logging.getLogger(__name__)

LOG_INTERVAL_EPISODES = 100
"""SB3 writes its rollout statistics (episode reward, length) every this many episodes."""


def configure_torch(threads: int = 1, flush_denormal: bool = True) -> None:
    """One intra-op thread and flushed denormals: the fast setting here (SPEC §9)."""
    th.set_num_threads(threads)
    th.set_flush_denormal(flush_denormal)


def resolve(spec: str) -> Any:
    """Import ``"package.module:attribute"``."""
    module, _, attr = spec.partition(":")
    try:
        return getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"cannot import {spec!r}: {exc}") from exc


def make_env(cfg: RunConfig) -> gym.Env:
    """The training env, ``gymnasium.make(env.id, agent=agent.name[, sim=env.sim])``."""
    import truck_lanes  # noqa: F401  (registers the Truck* ids)

    kwargs: dict[str, Any] = {"agent": cfg.agent.name}
    if cfg.env.sim:
        kwargs["sim"] = cfg.env.sim
    return gym.make(cfg.env.id, **kwargs)


def make_model(cfg: RunConfig, env: gym.Env | Any) -> DoubleDQN:
    """A fresh :class:`DoubleDQN` with the configured network and hyperparameters."""
    t = cfg.train
    policy_kwargs = net_policy_kwargs(
        cfg.net.name,
        hidden=cfg.net.hidden,
        n_filters=cfg.net.n_filters,
        impl=cfg.net.conv_impl,  # type: ignore[arg-type]  # validated by NetConfig
    )
    policy_kwargs["optimizer_class"] = th.optim.RMSprop
    policy_kwargs["optimizer_kwargs"] = {
        "alpha": t.rmsprop_alpha,
        "eps": t.rmsprop_eps,
        "foreach": True,
    }
    replay: dict[str, Any] = {}
    if cfg.replay.name == "per":
        r = cfg.replay
        replay["replay_buffer_class"] = PrioritizedReplayBuffer
        replay["replay_buffer_kwargs"] = dict(
            alpha=r.alpha, beta0=r.beta0, beta_steps=r.beta_steps, eps=r.eps
        )
    return DoubleDQN(
        policy="MlpPolicy",
        env=env,
        learning_rate=t.learning_rate,
        buffer_size=t.buffer_size,
        learning_starts=t.learning_starts,
        batch_size=t.batch_size,
        gamma=t.gamma,
        train_freq=t.train_freq,
        gradient_steps=t.gradient_steps,
        target_update_interval=t.target_update_interval,
        exploration_steps=t.exploration_steps,
        exploration_initial_eps=t.exploration_initial_eps,
        exploration_final_eps=t.exploration_final_eps,
        max_grad_norm=t.max_grad_norm,
        drop_last_transition=t.drop_last_transition,
        compile_update=t.compile_update,
        policy_kwargs=policy_kwargs,
        seed=cfg.seed,
        device=cfg.device,
        verbose=cfg.verbose,
        **replay,
    )


@dataclass(frozen=True)
class TrainSummary:
    """What a finished (or resumed-and-finished) run reports."""

    timesteps: int
    """Env steps at the end."""
    steps_this_process: int
    """Env steps done by this call (less than ``timesteps`` after a resume)."""
    wall_time: float
    """Seconds spent in this call."""
    resumed_from: int | None
    """Checkpoint step this call resumed from, if any."""
    n_evaluations: int
    """Evaluations done by this call."""
    last_collision_free: float | None
    last_performance_index: float | None
    best_performance_index: float | None
    run_dir: Path

    @property
    def steps_per_second(self) -> float:
        """Env steps per second in this call."""
        return self.steps_this_process / max(self.wall_time, 1e-9)

    def line(self) -> str:
        """The one-line summary printed at the end of a run."""
        s = (
            f"done: {self.timesteps:,} steps in {format_duration(self.wall_time)}"
            f" ({self.steps_per_second:,.0f} steps/s"
            + (f", resumed from {self.resumed_from:,}" if self.resumed_from is not None else "")
            + f"), {self.n_evaluations} evaluations"
        )
        if self.last_performance_index is not None:
            s += (
                f"; last eval collision-free {self.last_collision_free:.3f}, p̃"
                f" {self.last_performance_index:.4f}; best p̃ {self.best_performance_index:.4f}"
            )
        return s + f"; run dir {self.run_dir}"


def code_version() -> str:
    """``truck_lanes <version>``, plus the git commit when the package runs from a checkout.

    Written into each run's log, so that a result can be traced to the code that made it.
    """
    import subprocess

    import truck_lanes

    text = f"truck_lanes {truck_lanes.__version__}"
    here = Path(truck_lanes.__file__).parent

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", *args], cwd=here, capture_output=True, text=True, timeout=5, check=True
        ).stdout.strip()

    try:
        # Only a checkout that tracks this very file (not a repository that merely holds
        # an installed copy somewhere below it).
        git("ls-files", "--error-unmatch", "__init__.py")
        sha = git("rev-parse", "--short", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return text  # an installed package, or no git
    return f"{text}, git {sha}" + (" (with uncommitted changes)" if dirty else "")


def _has_run(run_dir: Path) -> bool:
    return (run_dir / EVAL_CSV).exists() or any(run_dir.glob("model_*.zip"))


def train_run(
    cfg: RunConfig,
    run_dir: str | Path,
    *,
    printer: Callable[[str], None] | None = None,
) -> TrainSummary:
    """Train (or continue) one run in ``run_dir``; see ``docs/CONTRACTS.md`` for its files.

    Args:
        cfg: the run's configuration.
        run_dir: where TensorBoard logs, checkpoints and ``evaluations.csv`` go.
        printer: where progress lines go (default: this module's logger).

    Returns:
        The run's summary.

    Raises:
        FileExistsError: ``run_dir`` already holds a run and ``cfg.resume`` is false.
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    out = printer or log.info
    configure_torch(cfg.torch_threads, cfg.flush_denormal)
    t0 = time.perf_counter()

    point = find_resume_point(run_dir) if cfg.resume else None
    if not cfg.resume and _has_run(run_dir):
        raise FileExistsError(
            f"{run_dir} already holds a run (evaluations.csv or model_*.zip); pass resume=true "
            "to continue it, or choose another seed or hydra.run.dir"
        )
    env = make_env(cfg)
    if point is not None:
        model = DoubleDQN.load(point.model_path, env=env, device=cfg.device)
        model.load_replay_buffer(point.replay_buffer_path)
        # How updates are computed is this process's choice, not the checkpoint's.
        model.compile_update = cfg.train.compile_update
        # A new process cannot continue the killed process's episode: start a fresh one.
        model._last_obs = None
        dropped = truncate_evaluations(run_dir / EVAL_CSV, point.timesteps)
        out(
            f"resuming from {point.model_path.name} (step {point.timesteps:,}, "
            f"{model.replay_buffer.size():,} transitions in replay)"  # type: ignore[union-attr]
            + (f"; dropped {dropped} evaluation row(s) after it" if dropped else "")
        )
    else:
        if cfg.resume:
            out(f"resume=true but {run_dir} has no checkpoint yet: starting from scratch")
            truncate_evaluations(run_dir / EVAL_CSV, 0)
        model = make_model(cfg, env)

    logger = configure(str(run_dir / "tb"), ["tensorboard"])
    if point is not None:
        # Hide the killed process's events after the checkpoint, so curves do not double.
        from torch.utils.tensorboard import SummaryWriter

        for fmt in logger.output_formats:
            if isinstance(fmt, TensorBoardOutputFormat):
                fmt.writer.close()
                fmt.writer = SummaryWriter(str(run_dir / "tb"), purge_step=point.timesteps + 1)
    model.set_logger(logger)

    total = cfg.train.total_timesteps
    eval_cb = PaperEvalCallback(
        run_dir,
        scenario=cfg.env.name,
        eval_freq=cfg.eval.freq,
        n_episodes=cfg.eval.n_episodes,
        sim_overrides=cfg.env.sim or None,
        seed_base=cfg.eval.seed_base,
        evaluate_fn=resolve(cfg.eval.harness),
        save_replay_buffer=cfg.eval.save_replay_buffer,
    )
    progress_cb = ProgressCallback(total, eval_cb, cfg.progress_interval_s, printer=out)
    start = model.num_timesteps
    remaining = total - start
    out(
        f"training {cfg.agent.name}-{cfg.net.name} on {cfg.env.name}, seed {cfg.seed}: "
        f"{remaining:,} of {total:,} steps to go; run dir {run_dir}; {code_version()}"
    )
    if remaining > 0:
        model.learn(
            total_timesteps=remaining,
            callback=[eval_cb, progress_cb],
            log_interval=LOG_INTERVAL_EPISODES,
            reset_num_timesteps=point is None,
        )
    model.save(run_dir / FINAL_MODEL_FILE)
    logger.close()
    env.close()
    last = eval_cb.last
    summary = TrainSummary(
        timesteps=model.num_timesteps,
        steps_this_process=model.num_timesteps - start,
        wall_time=time.perf_counter() - t0,
        resumed_from=point.timesteps if point is not None else None,
        n_evaluations=eval_cb.n_evaluations,
        last_collision_free=last.collision_free if last else None,
        last_performance_index=last.performance_index if last else None,
        best_performance_index=eval_cb.best_score[0] if last else None,
        run_dir=run_dir,
    )
    out(summary.line())
    return summary
