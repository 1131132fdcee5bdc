"""Training callbacks: the paper's periodic evaluation with checkpoints, and progress output.

:class:`PaperEvalCallback` evaluates greedily every ``eval_freq`` env steps on the fixed
evaluation seeds (docs/training.md) through :func:`truck_lanes.envs.evaluation.evaluate`, logs
the results under ``eval/…`` to TensorBoard, appends a row to ``evaluations.csv`` and writes
a checkpoint through :mod:`truck_lanes.agents.checkpoints`, which owns the protocol
(docs/runs.md). The last step of a run is always evaluated, also when it is no multiple of
``eval_freq``. :class:`InterruptCallback` turns a Ctrl-C or a SIGTERM into a clean stop between two
steps. :class:`SafetyCountCallback` counts a safety layer's interventions during training
(``safety/…`` in TensorBoard, ``safety_interventions`` in ``run.json``).
"""

from __future__ import annotations

import logging
import math
import signal
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from truck_lanes.agents.checkpoints import ResumePoint, checkpoint_name, save_checkpoint
from truck_lanes.agents.policy import SB3Policy
from truck_lanes.agents.run_dir import (
    BEST_MODEL_FILE,
    EVAL_CSV,
    FINAL_MODEL_FILE,
    REPLAY_BUFFER_FILE,
    append_evaluation,
    read_evaluations,
    truncate_evaluations,
)
from truck_lanes.envs.evaluation import EvalResult, evaluate
from truck_lanes.sim.validation import check_range

log = logging.getLogger(__name__)

__all__ = [
    "BEST_MODEL_FILE",
    "EVAL_CSV",
    "FINAL_MODEL_FILE",
    "REPLAY_BUFFER_FILE",
    "InterruptCallback",
    "PaperEvalCallback",
    "ProgressCallback",
    "SafetyCountCallback",
    "TrainingInterrupted",
    "checkpoint_name",
    "format_duration",
    "read_evaluations",
    "truncate_evaluations",
]


# --------------------------------------------------------------------------- evaluation


EvaluateFn = Callable[..., EvalResult]


@dataclass
class EvalSummary:
    """The headline numbers of the latest evaluation, for progress output."""

    timesteps: int
    collision_free: float
    performance_index: float


class PaperEvalCallback(BaseCallback):
    """Greedy evaluation every ``eval_freq`` env steps, with checkpoints (docs/training.md).

    Args:
        run_dir: the run directory (Hydra's output dir).
        scenario: "highway" or "overtake", passed to the harness.
        eval_freq: env steps between evaluations (paper: 50,000).
        n_episodes: evaluation episodes (paper: 1,000), seeds ``seed_base + i``.
        action_names: names for ``eval/action_share/<name>``; default from the result.
        sim_overrides: nested SimParams overrides, as for ``gymnasium.make(..., sim=)``.
        seed_base: first evaluation seed; None = the harness default (EVAL_SEED_BASE).
        evaluate_fn: the harness; default :func:`truck_lanes.envs.evaluation.evaluate`
            (tests pass a stand-in).
        save_checkpoints: write ``model_<N>.zip``, ``best_model.zip`` and the record.
        save_replay_buffer: write ``replay_buffer.pkl`` (needed to resume with the buffer).
        on_checkpoint: called with each checkpoint written (``train_run`` updates
            ``run.json`` there).
        verbose: 1 logs a line per evaluation.
    """

    def __init__(
        self,
        run_dir: str | Path,
        *,
        scenario: str = "highway",
        eval_freq: int = 50_000,
        n_episodes: int = 1000,
        action_names: Sequence[str] | None = None,
        sim_overrides: dict[str, Any] | None = None,
        seed_base: int | None = None,
        evaluate_fn: EvaluateFn | None = None,
        save_checkpoints: bool = True,
        save_replay_buffer: bool = True,
        on_checkpoint: Callable[[ResumePoint], None] | None = None,
        verbose: int = 1,
    ) -> None:
        super().__init__(verbose=verbose)
        check_range(eval_freq > 0, "eval_freq", "> 0", eval_freq)
        self.run_dir = Path(run_dir)
        self.scenario = scenario
        self.eval_freq = eval_freq
        self.n_episodes = n_episodes
        self.action_names = tuple(action_names) if action_names is not None else None
        self.sim_overrides = sim_overrides
        self.seed_base = seed_base
        self.evaluate_fn: EvaluateFn = evaluate_fn or evaluate
        self.on_checkpoint = on_checkpoint
        self.save_checkpoints = save_checkpoints
        self.save_replay_buffer = save_replay_buffer
        self.best_score = (-math.inf, -math.inf)
        self.last: EvalSummary | None = None
        self.n_evaluations = 0
        self._next_eval = eval_freq
        self._last_evaluated = -1

    @property
    def csv_path(self) -> Path:
        """The run's ``evaluations.csv``."""
        return self.run_dir / EVAL_CSV

    def _init_callback(self) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        n = self.model.num_timesteps
        self._next_eval = (n // self.eval_freq + 1) * self.eval_freq
        # After a resume: the best score and the last evaluation from the rows kept.
        for r in read_evaluations(self.csv_path):
            score = (float(r["performance_index"]), float(r["collision_free"]))
            self.best_score = max(self.best_score, score)
            self.last = EvalSummary(int(float(r["timesteps"])), score[1], score[0])
            self._last_evaluated = self.last.timesteps

    # SB3 calls on_step after env.step but before the transition is stored, the target and ε
    # are updated and the gradient step is done. A checkpoint there would miss that work,
    # so evaluate when step N is complete: at the start of the next rollout, or at the end.
    def _on_step(self) -> bool:
        return True

    def _on_rollout_start(self) -> None:
        self._maybe_evaluate()

    def _on_training_end(self) -> None:
        self._maybe_evaluate()
        if self.model.num_timesteps != self._last_evaluated:
            self.evaluate_now()  # the run's last step, also off the eval_freq grid

    def _maybe_evaluate(self) -> None:
        n = self.model.num_timesteps
        if n >= self._next_eval:
            while self._next_eval <= n:
                self._next_eval += self.eval_freq
            self.evaluate_now()

    def evaluate_now(self) -> EvalSummary:
        """Evaluate the current model, log, append the csv row and checkpoint."""
        model: Any = self.model
        steps = self.num_timesteps = model.num_timesteps
        policy = SB3Policy(model, name=f"step{steps}")
        kwargs: dict[str, Any] = {"n_episodes": self.n_episodes, "sim": self.sim_overrides}
        if self.seed_base is not None:
            kwargs["seed_base"] = self.seed_base
        t0 = time.perf_counter()
        result = self.evaluate_fn(policy, self.scenario, **kwargs)
        eval_time = time.perf_counter() - t0

        row: dict[str, float] = {"timesteps": steps, **result.as_row()}
        self._log(result, row)
        append_evaluation(self.csv_path, row)

        score = (float(result.performance_index), float(result.collision_free))
        is_best = score > self.best_score
        if is_best:
            self.best_score = score
        if self.save_checkpoints:
            point = save_checkpoint(
                self.run_dir,
                model,
                is_best=is_best,
                save_replay_buffer=self.save_replay_buffer,
            )
            if self.on_checkpoint is not None:
                self.on_checkpoint(point)

        self._last_evaluated = steps
        self.n_evaluations += 1
        self.last = EvalSummary(steps, score[1], score[0])
        if self.verbose:
            log.info(
                "eval @ %d: collision-free %.3f, p̃ %.4f%s (%.1f s)",
                steps,
                score[1],
                score[0],
                " (best)" if is_best else "",
                eval_time,
            )
        return self.last

    def _log(self, result: EvalResult, row: dict[str, float]) -> None:
        rec = self.logger.record
        rec("eval/collision_free", float(result.collision_free))
        rec("eval/performance_index", float(result.performance_index))
        rec("eval/near_collisions", float(result.near_collisions))
        rec("eval/mean_speed", float(result.mean_speed))
        rec("eval/reference_collision_free", float(result.reference_collision_free))
        rec("eval/wall_time", float(result.wall_time))
        shares = dict(result.action_shares)
        names = self.action_names or tuple(shares)
        for name in names:
            rec(f"eval/action_share/{name}", float(shares.get(name, 0.0)))
        # The p̃ distribution of the 1,000 episodes, as a TensorBoard histogram.
        rec(
            "eval/performance_index_hist",
            np.asarray(result.pi, dtype=np.float64),
            exclude=("stdout", "log", "json", "csv"),
        )
        self.logger.dump(step=int(row["timesteps"]))


class SafetyCountCallback(BaseCallback):
    """Counts the safety layer's interventions in the training env's steps.

    Reads ``info["safety"]`` of each step (:class:`~truck_lanes.envs.safety.SafetyWrapper`).
    Logs, at each logger dump, ``safety/<kind>_rate`` (the share of the decisions since the
    last dump with that intervention) and ``safety/<kind>`` (the count so far, from
    ``from_step``); :attr:`totals` goes into ``run.json`` as ``safety_interventions``
    (docs/runs.md).

    Args:
        kinds: the layer's kinds of intervention (:data:`truck_lanes.envs.safety.KINDS`).
        start: the totals so far (a resumed run's ``run.json``); default zero. ``from_step``
            is the step the counts began at (0: the whole run).
    """

    def __init__(self, kinds: Sequence[str], start: dict[str, Any] | None = None) -> None:
        super().__init__()
        self.kinds = tuple(kinds)
        keys = ("from_step", "decisions", "episodes", *self.kinds)
        self.totals: dict[str, int] = dict.fromkeys(keys, 0)
        for key, value in (start or {}).items():
            if key in self.totals and isinstance(value, int):
                self.totals[key] = value

    def _on_step(self) -> bool:
        infos = self.locals.get("infos") or ()
        dones = self.locals.get("dones")
        for i, info in enumerate(infos):
            layer = info.get("safety")
            if layer is None:
                continue
            kind = layer.get("intervention", "")
            self.totals["decisions"] += 1
            if kind in self.totals:
                self.totals[kind] += 1
            if dones is not None and bool(dones[i]):
                self.totals["episodes"] += 1
            for k in self.kinds:
                self.logger.record_mean(f"safety/{k}_rate", float(kind == k))
        for k in self.kinds:
            self.logger.record(f"safety/{k}", self.totals[k])
        return True


class ProgressCallback(BaseCallback):
    """Prints steps, steps/s, ETA and the last evaluation every ``interval_s`` seconds.

    Args:
        total_timesteps: the run's target step count (for the ETA).
        eval_callback: where the last evaluation is read from.
        interval_s: seconds between lines.
        printer: where lines go; default ``logging.info`` of this module.
    """

    def __init__(
        self,
        total_timesteps: int,
        eval_callback: PaperEvalCallback | None = None,
        interval_s: float = 30.0,
        printer: Callable[[str], None] | None = None,
    ) -> None:
        super().__init__()
        self.total_timesteps = total_timesteps
        self.eval_callback = eval_callback
        self.interval_s = interval_s
        self.printer = printer or log.info
        self._t0 = 0.0
        self._n0 = 0
        self._next_print = 0.0

    def _on_training_start(self) -> None:
        self._t0 = time.perf_counter()
        self._n0 = self.model.num_timesteps
        self._next_print = self._t0 + self.interval_s

    def _on_step(self) -> bool:
        if self.n_calls & 255 == 0:  # read the clock only every 256 steps
            now = time.perf_counter()
            if now >= self._next_print:
                self._next_print = now + self.interval_s
                self.emit(now)
        return True

    def steps_per_second(self, now: float | None = None) -> float:
        """Env steps per second since this process started training."""
        now = time.perf_counter() if now is None else now
        return (self.model.num_timesteps - self._n0) / max(now - self._t0, 1e-9)

    def emit(self, now: float | None = None) -> str:
        """Print and return one progress line."""
        n = self.model.num_timesteps
        sps = self.steps_per_second(now)
        eta = (self.total_timesteps - n) / sps if sps > 0 else math.inf
        line = (
            f"step {n:,}/{self.total_timesteps:,} ({100 * n / self.total_timesteps:.1f}%)"
            f" | {sps:,.0f} steps/s | ETA {format_duration(eta)}"
        )
        last = self.eval_callback.last if self.eval_callback is not None else None
        if last is not None:
            line += (
                f" | last eval @ {last.timesteps:,}: collision-free {last.collision_free:.3f},"
                f" p̃ {last.performance_index:.3f}"
            )
        self.printer(line)
        return line


def format_duration(seconds: float) -> str:
    """``h:mm:ss`` (or ``?`` for an unknown duration)."""
    if not math.isfinite(seconds):
        return "?"
    s = round(seconds)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


class TrainingInterrupted(Exception):
    """Raised between two env steps after Ctrl-C or SIGTERM, so that the run can checkpoint."""


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
"""Ctrl-C, and what ``timeout``, ``kill`` and schedulers (SLURM's pre-emption) send."""


class InterruptCallback(BaseCallback):
    """Catches the first Ctrl-C (SIGINT) or SIGTERM and stops at the next complete step.

    SB3 stores a step's transition and trains after ``on_step``; the start of the next
    rollout is the first point where step N is complete, so the stop happens there, and
    ``train_run`` saves a checkpoint that resumes exactly. A second signal stops at once
    (KeyboardInterrupt, no checkpoint).
    """

    def __init__(self) -> None:
        super().__init__()
        self.requested = False
        self.signal_name: str | None = None
        """``"SIGINT"`` or ``"SIGTERM"``: the signal that asked for the stop."""
        self._previous: dict[int, Any] = {}

    def _handler(self, signum: int, frame: FrameType | None) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        self.signal_name = signal.Signals(signum).name

    def _on_training_start(self) -> None:
        for sig in STOP_SIGNALS:
            try:
                self._previous[sig] = signal.signal(sig, self._handler)
            except ValueError:  # not the main thread: leave the signals alone
                break

    def _on_training_end(self) -> None:
        self.restore()

    def restore(self) -> None:
        """Put the previous handlers back."""
        for sig, previous in self._previous.items():
            if previous is not None:  # None: a handler not set from Python
                signal.signal(sig, previous)
        self._previous = {}

    def _on_step(self) -> bool:
        return True

    def _on_rollout_start(self) -> None:
        if self.requested:
            raise TrainingInterrupted
