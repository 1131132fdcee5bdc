"""Training callbacks: the paper's periodic evaluation with checkpoints, and progress output.

:class:`PaperEvalCallback` evaluates greedily every ``eval_freq`` env steps on the fixed
evaluation seeds (SPEC §6) through :func:`truck_lanes.envs.evaluation.evaluate`, logs the
results under ``eval/…`` to TensorBoard, appends a row to ``evaluations.csv`` and writes a
checkpoint that :func:`find_resume_point` can continue from.

Checkpoint protocol (so that a killed run loses and duplicates no evaluation row):

1. append the row for step N to ``evaluations.csv`` (flushed);
2. write ``model_N.zip`` (and ``best_model.zip`` when it is the best so far);
3. write ``replay_buffer.pkl``, which records N in ``saved_at_timesteps``; the file is
   written to a temporary name and renamed, so it is always complete.

The buffer is the last thing written, so it names the newest consistent state: resume loads
``model_<saved_at_timesteps>.zip`` and that buffer, and drops every csv row after N (a row
written before a kill that came before step 3).
"""

from __future__ import annotations

import csv
import logging
import math
import os
import pickle
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from truck_lanes.agents.policy import SB3Policy

log = logging.getLogger(__name__)

EVAL_CSV = "evaluations.csv"
REPLAY_BUFFER_FILE = "replay_buffer.pkl"
BEST_MODEL_FILE = "best_model.zip"
FINAL_MODEL_FILE = "final_model.zip"


def checkpoint_name(timesteps: int) -> str:
    """File name of the checkpoint after ``timesteps`` env steps."""
    return f"model_{timesteps}.zip"


# --------------------------------------------------------------------------- csv helpers


def read_evaluations(path: Path) -> list[dict[str, str]]:
    """Rows of an ``evaluations.csv`` (empty if the file does not exist)."""
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def append_evaluation(path: Path, row: dict[str, float]) -> None:
    """Append one row, writing the header first for a new file; flushed to disk."""
    new = not path.is_file() or path.stat().st_size == 0
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(row))
        if new:
            writer.writeheader()
        writer.writerow(row)
        f.flush()
        os.fsync(f.fileno())


def truncate_evaluations(path: Path, max_timesteps: int) -> int:
    """Drop the rows after ``max_timesteps``; returns how many were dropped."""
    rows = read_evaluations(path)
    keep = [r for r in rows if int(float(r["timesteps"])) <= max_timesteps]
    if len(keep) == len(rows):
        return 0
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as f:
        if rows:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(keep)
    os.replace(tmp, path)
    return len(rows) - len(keep)


# --------------------------------------------------------------------------- resume


@dataclass(frozen=True)
class ResumePoint:
    """A consistent checkpoint to continue from."""

    timesteps: int
    """Env steps done at the checkpoint."""
    model_path: Path
    """The ``model_<timesteps>.zip``."""
    replay_buffer_path: Path
    """The ``replay_buffer.pkl`` saved right after it."""


def find_resume_point(run_dir: Path) -> ResumePoint | None:
    """The newest consistent checkpoint in ``run_dir``, or None if there is none.

    Raises:
        FileNotFoundError: the buffer names a checkpoint file that is missing.
    """
    buf = run_dir / REPLAY_BUFFER_FILE
    if not buf.is_file():
        return None
    with buf.open("rb") as f:
        buffer = pickle.load(f)
    steps = int(getattr(buffer, "saved_at_timesteps", -1))
    if steps < 0:
        raise ValueError(f"{buf} does not record the step it was saved at")
    model = run_dir / checkpoint_name(steps)
    if not model.is_file():
        raise FileNotFoundError(f"{buf} belongs to step {steps}, but {model} is missing")
    return ResumePoint(steps, model, buf)


def _save_pickle_atomic(obj: Any, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("wb") as f:
        pickle.dump(obj, f, protocol=pickle.HIGHEST_PROTOCOL)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


# --------------------------------------------------------------------------- evaluation


EvaluateFn = Callable[..., Any]


def _default_evaluate() -> EvaluateFn:
    from truck_lanes.envs.evaluation import evaluate  # the lead's harness (CONTRACTS.md)

    return evaluate


@dataclass
class EvalSummary:
    """The headline numbers of the latest evaluation, for progress output."""

    timesteps: int
    collision_free: float
    performance_index: float


class PaperEvalCallback(BaseCallback):
    """Greedy evaluation every ``eval_freq`` env steps, with checkpoints (SPEC §6).

    Args:
        run_dir: the run directory (Hydra's output dir).
        scenario: "highway" or "overtake", passed to the harness.
        eval_freq: env steps between evaluations (paper: 50,000).
        n_episodes: evaluation episodes (paper: 1,000), seeds ``seed_base + i``.
        action_names: names for ``eval/action_share/<name>``; default from the result.
        sim_overrides: nested SimParams overrides, as for ``gymnasium.make(..., sim=)``.
        seed_base: first evaluation seed; None = the harness default (EVAL_SEED_BASE).
        evaluate_fn: the harness; default :func:`truck_lanes.envs.evaluation.evaluate`.
        save_checkpoints: write ``model_<N>.zip`` and ``best_model.zip``.
        save_replay_buffer: write ``replay_buffer.pkl`` (needed to resume).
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
        verbose: int = 1,
    ) -> None:
        super().__init__(verbose=verbose)
        if eval_freq <= 0:
            raise ValueError(f"eval_freq={eval_freq}: must be > 0")
        self.run_dir = Path(run_dir)
        self.scenario = scenario
        self.eval_freq = eval_freq
        self.n_episodes = n_episodes
        self.action_names = tuple(action_names) if action_names is not None else None
        self.sim_overrides = sim_overrides
        self.seed_base = seed_base
        self.evaluate_fn = evaluate_fn
        self.save_checkpoints = save_checkpoints
        self.save_replay_buffer = save_replay_buffer
        self.best_score = (-math.inf, -math.inf)
        self.last: EvalSummary | None = None
        self.n_evaluations = 0
        self._next_eval = eval_freq

    @property
    def csv_path(self) -> Path:
        """The run's ``evaluations.csv``."""
        return self.run_dir / EVAL_CSV

    def _init_callback(self) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if self.evaluate_fn is None:
            self.evaluate_fn = _default_evaluate()
        n = self.model.num_timesteps
        self._next_eval = (n // self.eval_freq + 1) * self.eval_freq
        # After a resume: the best score and the last evaluation from the rows kept.
        for r in read_evaluations(self.csv_path):
            score = (float(r["performance_index"]), float(r["collision_free"]))
            self.best_score = max(self.best_score, score)
            self.last = EvalSummary(int(float(r["timesteps"])), score[1], score[0])

    # SB3 calls on_step after env.step but before the transition is stored, the target and ε
    # are updated and the gradient step is done. A checkpoint there would miss that work,
    # so evaluate when step N is complete: at the start of the next rollout, or at the end.
    def _on_step(self) -> bool:
        return True

    def _on_rollout_start(self) -> None:
        self._maybe_evaluate()

    def _on_training_end(self) -> None:
        self._maybe_evaluate()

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
        assert self.evaluate_fn is not None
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
            path = self.run_dir / checkpoint_name(steps)
            self.model.save(path)
            if is_best:
                shutil.copyfile(path, self.run_dir / BEST_MODEL_FILE)
        if self.save_replay_buffer and model.replay_buffer is not None:
            buffer = model.replay_buffer
            buffer.saved_at_timesteps = steps
            _save_pickle_atomic(buffer, self.run_dir / REPLAY_BUFFER_FILE)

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

    def _log(self, result: Any, row: dict[str, float]) -> None:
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
        self.lines: list[str] = []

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
        self.lines.append(line)
        self.printer(line)
        return line


def format_duration(seconds: float) -> str:
    """``h:mm:ss`` (or ``?`` for an unknown duration)."""
    if not math.isfinite(seconds):
        return "?"
    s = round(seconds)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"
