"""Build and run one training run from a :class:`~truck_lanes.agents.config.RunConfig`.

This is the Hydra-free core of ``python -m truck_lanes.run``: :func:`make_env`,
:func:`make_model` and :func:`train_run` take plain dataclasses and a run directory, so
tests and scripts can use them without composing a config.
"""

from __future__ import annotations

import contextlib
import logging
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch as th
import yaml
from omegaconf import OmegaConf
from stable_baselines3.common.logger import Logger, TensorBoardOutputFormat

from truck_lanes.agents.callbacks import (
    InterruptCallback,
    PaperEvalCallback,
    ProgressCallback,
    SafetyCountCallback,
    TrainingInterrupted,
    format_duration,
)
from truck_lanes.agents.checkpoints import (
    ResumePoint,
    find_resume_point,
    load_checkpoint,
    save_checkpoint,
)
from truck_lanes.agents.config import RunConfig, config_differences
from truck_lanes.agents.dqn import DoubleDQN, paper_policy_kwargs
from truck_lanes.agents.ensemble import EnsembleDQN
from truck_lanes.agents.networks import net_policy_kwargs
from truck_lanes.agents.per import PrioritizedReplayBuffer
from truck_lanes.agents.run_dir import (
    CHECKPOINT_FILE,
    ENV_SPEC_ATTR,
    EVAL_CSV,
    FINAL_MODEL_FILE,
    HYDRA_CONFIG,
    RUN_JSON,
    EnvSpec,
    RunLock,
    RunRecord,
    RunRefused,
    RunWriteFailed,
    save_model_atomic,
    truncate_evaluations,
)
from truck_lanes.agents.vec_env import wrap_single_env
from truck_lanes.sim.validation import UserError

log = logging.getLogger(__name__)

LOG_INTERVAL_EPISODES = 100
"""SB3 writes its rollout statistics (episode reward, length) every this many episodes."""


def configure_torch(threads: int = 1, flush_denormal: bool = True) -> None:
    """One intra-op thread and flushed denormals: the fast setting here (docs/training.md)."""
    th.set_num_threads(threads)
    th.set_flush_denormal(flush_denormal)


def env_spec(cfg: RunConfig) -> EnvSpec:
    """The env of a run, as recorded in ``run.json`` and in each saved model."""
    return EnvSpec(
        env_id=cfg.env.env_id,
        scenario=cfg.env.name,
        agent=cfg.agent.name,
        sim=dict(cfg.env.sim),
        reward=dict(cfg.env.reward),
    )


def make_env(cfg: RunConfig) -> gym.Env:
    """The training env, ``gymnasium.make(env.id, agent=, sim=env.sim, reward=env.reward)``.

    With ``safety`` ``on`` or ``rules``, under :class:`~truck_lanes.envs.safety.SafetyWrapper`
    in that mode.
    """
    import truck_lanes  # noqa: F401  (registers the Truck* ids)

    spec = env_spec(cfg)
    kwargs: dict[str, Any] = {"agent": spec.agent}
    if spec.sim:
        kwargs["sim"] = spec.sim
    if spec.reward:
        kwargs["reward"] = spec.reward
    env = gym.make(spec.env_id, **kwargs)
    if cfg.safety != "off":
        from truck_lanes.envs.safety import SafetyWrapper

        env = SafetyWrapper(env, mode=cfg.safety)
    return env


def _shield_with_q_values(env: Any, model: DoubleDQN) -> None:
    """Give a shield under ``env`` the learner's Q-values.

    It then executes the highest-Q safe action, as it does for a model in evaluation
    (docs/safety.md).
    """
    from truck_lanes.envs.safety import SafetyWrapper

    inner = env.envs[0] if hasattr(env, "envs") else env
    while isinstance(inner, gym.Wrapper):
        if isinstance(inner, SafetyWrapper):
            inner.q_values = model.q_values_of
            return
        inner = inner.env


def policy_kwargs(cfg: RunConfig) -> dict[str, Any]:
    """SB3 ``policy_kwargs`` of the configured network with the configured RMSprop."""
    return paper_policy_kwargs(
        net_policy_kwargs(
            cfg.net.name,
            hidden=cfg.net.hidden,
            n_filters=cfg.net.n_filters,
            impl=cfg.net.conv_impl,  # type: ignore[arg-type]  # validated by NetConfig
        ),
        rmsprop_alpha=cfg.train.rmsprop_alpha,
        rmsprop_eps=cfg.train.rmsprop_eps,
    )


def model_class(cfg: RunConfig) -> type[DoubleDQN]:
    """The algorithm class of ``cfg.algo``: DoubleDQN or EnsembleDQN."""
    return EnsembleDQN if cfg.algo.name == "ensemble" else DoubleDQN


def make_model(cfg: RunConfig, env: gym.Env | Any, **overrides: Any) -> DoubleDQN:
    """A fresh model of ``cfg.algo`` with the configured network and hyperparameters.

    The hyperparameters come from :meth:`TrainConfig.algorithm_kwargs`, by field name.

    Args:
        cfg: the run's configuration (``cfg.train`` defaults to the paper's hyperparameters).
        env: the training env.
        **overrides: further model arguments, over the configured ones (benchmarks
            and tests, e.g. ``manual_grad=False``).
    """
    extra: dict[str, Any] = {}
    if cfg.replay.name == "per":
        r = cfg.replay
        extra["replay_buffer_class"] = PrioritizedReplayBuffer
        extra["replay_buffer_kwargs"] = dict(
            alpha=r.alpha, beta0=r.beta0, beta_steps=r.beta_steps, eps=r.eps
        )
    if cfg.algo.name == "ensemble":
        extra.update(n_members=cfg.algo.n_members, prior_scale=cfg.algo.prior_scale)
    kwargs: dict[str, Any] = dict(
        policy="MlpPolicy",
        env=env,
        **cfg.train.algorithm_kwargs(),
        policy_kwargs=policy_kwargs(cfg),
        seed=cfg.seed,
        device=cfg.device,
        verbose=cfg.verbose,
        **extra,
    )
    return model_class(cfg)(**{**kwargs, **overrides})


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


def git_commit() -> tuple[str | None, bool]:
    """``(short sha, dirty)`` of the checkout the package runs from; ``(None, False)`` if none."""
    import truck_lanes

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
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return None, False  # an installed package, or no git
    return sha, dirty


def code_version() -> str:
    """``truck_lanes <version>``, plus the git commit when the package runs from a checkout.

    Written into each run's log, so that a result can be traced to the code that made it.
    """
    import truck_lanes

    text = f"truck_lanes {truck_lanes.__version__}"
    sha, dirty = git_commit()
    if sha is None:
        return text
    return f"{text}, git {sha}" + (" (with uncommitted changes)" if dirty else "")


def check_device(device: str) -> None:
    """Fail on a torch device that this torch cannot use, instead of training elsewhere.

    Raises:
        UserError: naming the device, why, and the fix.
    """
    try:
        dev = th.device(device) if device != "auto" else th.device("cpu")
    except RuntimeError as exc:
        raise UserError(
            f"device={device!r} is no torch device ({exc}): use cpu, cuda or cuda:<n>"
        ) from None
    if dev.type == "cuda" and not th.cuda.is_available():
        why = (
            f"this torch ({th.__version__}) is built without CUDA"
            if th.version.cuda is None
            else "no CUDA GPU is visible"
        )
        raise UserError(f"device={device!r} cannot be used: {why}; use device=cpu")
    if dev.type == "cuda" and dev.index is not None and dev.index >= th.cuda.device_count():
        raise UserError(
            f"device={device!r} cannot be used: only {th.cuda.device_count()} GPU(s) visible"
        )


RESUME_MAY_CHANGE = (
    "resume",
    "train.total_timesteps",
    "train.compile_update",
    "train.precision",
    "progress_interval_s",
    "verbose",
    "torch_threads",
    "flush_denormal",
    "device",
    "experiment_name",
    "eval.harness",
)
"""Keys a resume may change: how this process runs, and how far the run goes. Every other
difference between the run's recorded config and the new one refuses the resume."""

CONFIG_RECORD = HYDRA_CONFIG


def config_tree(cfg: RunConfig) -> dict[str, Any]:
    """``cfg`` as a plain nested dict, the form of ``.hydra/config.yaml``.

    ``env.id`` holds the id in use, also where the config leaves it to the scenario (None).
    """
    tree = OmegaConf.to_container(OmegaConf.structured(cfg), resolve=True)
    assert isinstance(tree, dict)
    tree["env"]["id"] = cfg.env.env_id
    return tree  # type: ignore[return-value]


def resume_differences(cfg: RunConfig, run_dir: Path) -> list[str]:
    """How ``cfg`` differs from the config the run in ``run_dir`` was started with."""
    path = run_dir / CONFIG_RECORD
    old: dict[str, Any] | None = None
    if path.is_file():
        try:
            loaded = yaml.safe_load(path.read_text(encoding="utf-8"))
            old = loaded if isinstance(loaded, dict) else None
        except (OSError, yaml.YAMLError):
            old = None
    new = config_tree(cfg)
    diffs = []
    if old is not None and isinstance(old.get("safety"), bool):
        # Stored before the modes existed: false was no layer, true the rule layer.
        old["safety"] = "rules" if old["safety"] else "off"
    if old is not None:
        diffs = config_differences(old, new, config_tree(RunConfig()), RESUME_MAY_CHANGE)
    record = RunRecord.read(run_dir)
    if record is not None:
        mine = env_spec(cfg)
        for key, a, b in (
            ("env_id", record.env.env_id, mine.env_id),
            ("agent", record.env.agent, mine.agent),
            ("net", record.net, cfg.net.name),
            ("seed", record.seed, cfg.seed),
            ("env_kwargs.sim", record.env.sim, mine.sim),
            ("env_kwargs.reward", record.env.reward, mine.reward),
        ):
            if a != b and not any(key.split(".")[-1] in d for d in diffs):
                diffs.append(f"run.json {key}: {a!r} -> {b!r}")
    return diffs


SAFETY_COUNTS = "safety_interventions"
"""``run.json`` key of a run under a safety layer: its decisions, episodes and interventions
by kind during training since step ``from_step`` (docs/runs.md)."""


def _has_run(run_dir: Path) -> bool:
    return (
        (run_dir / EVAL_CSV).exists()
        or (run_dir / CHECKPOINT_FILE).exists()
        or (run_dir / RUN_JSON).exists()
        or any(run_dir.glob("model_*.zip"))
    )


class _TensorBoard(TensorBoardOutputFormat):
    """SB3's TensorBoard output with a ``purge_step``, opening one event file, not two."""

    def __init__(self, folder: str, purge_step: int | None) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(log_dir=folder, purge_step=purge_step)
        self._is_closed = False


def _tensorboard_logger(folder: Path, purge_step: int | None) -> Logger:
    """SB3's logger with one TensorBoard writer: one event file per process, no empty ones.

    After a resume, ``purge_step`` hides the killed process's events after the checkpoint,
    so curves do not double.
    """
    return Logger(folder=str(folder), output_formats=[_TensorBoard(str(folder), purge_step)])


def write_config_record(cfg: RunConfig, run_dir: Path) -> None:
    """Write ``.hydra/config.yaml`` (for runs started without Hydra)."""
    path = run_dir / CONFIG_RECORD
    path.parent.mkdir(exist_ok=True)
    path.write_text(OmegaConf.to_yaml(config_tree(cfg)), encoding="utf-8")


def train_run(
    cfg: RunConfig,
    run_dir: str | Path,
    *,
    printer: Callable[[str], None] | None = None,
    on_accept: Callable[[], None] | None = None,
    resume_command: str | None = None,
) -> TrainSummary:
    """Train (or continue) one run in ``run_dir``; docs/runs.md describes its files.

    Nothing in ``run_dir`` changes until every check has passed; then ``on_accept`` runs
    (the CLI writes ``.hydra/`` there) and training starts.

    Args:
        cfg: the run's configuration.
        run_dir: where TensorBoard logs, checkpoints and ``evaluations.csv`` go.
        printer: where progress lines go (default: this module's logger).
        on_accept: called once the run directory is accepted, before anything is written.
        resume_command: the command line that continues this run, printed after Ctrl-C,
            SIGTERM or a failed write.

    Returns:
        The run's summary.

    Raises:
        RunRefused: ``run_dir`` already holds a run and ``cfg.resume`` is false; a resume
            with a changed config; another process uses ``run_dir``; a file of the run
            cannot be written (naming it, and the command that resumes).
        ValueError: an unusable ``cfg.device``.
        KeyboardInterrupt: after Ctrl-C or SIGTERM, once the checkpoint is saved.
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    out = printer or log.info
    check_device(cfg.device)
    configure_torch(cfg.torch_threads, cfg.flush_denormal)
    t0 = time.perf_counter()
    with RunLock(run_dir) as lock:
        point = _accept(cfg, run_dir)
        if lock.stale_owner:
            out(f"took over the stale lock of {lock.stale_owner}")
        if point is not None and point.timesteps >= cfg.train.total_timesteps:
            return _already_done(cfg, run_dir, point, out, t0)  # and leave it as it is
        if on_accept is not None:
            on_accept()
        return _train(cfg, run_dir, point, out, t0, resume_command)


def _accept(cfg: RunConfig, run_dir: Path) -> ResumePoint | None:
    """The checks before anything is written; the checkpoint to resume from, if any."""
    if not cfg.resume:
        if _has_run(run_dir):
            raise RunRefused(
                f"{run_dir} already holds a run (evaluations.csv, run.json or model_*.zip): "
                "pass resume=true to continue it, or choose another seed or hydra.run.dir"
            )
        return None
    if not _has_run(run_dir):
        return None
    diffs = resume_differences(cfg, run_dir)
    if diffs:
        raise RunRefused(
            f"resume refused: the config differs from the one {run_dir} was started with "
            f"({'; '.join(diffs)}); resume with the run's settings, or start a new run "
            "in another folder"
        )
    return find_resume_point(run_dir)


def _already_done(
    cfg: RunConfig, run_dir: Path, point: ResumePoint, out: Callable[[str], None], t0: float
) -> TrainSummary:
    out(
        f"{run_dir} is already at step {point.timesteps:,} of {cfg.train.total_timesteps:,}: "
        "nothing to do (raise train.total_timesteps to train it further)"
    )
    return TrainSummary(
        timesteps=point.timesteps,
        steps_this_process=0,
        wall_time=time.perf_counter() - t0,
        resumed_from=point.timesteps,
        n_evaluations=0,
        last_collision_free=None,
        last_performance_index=None,
        best_performance_index=None,
        run_dir=run_dir,
    )


def _train(
    cfg: RunConfig,
    run_dir: Path,
    point: ResumePoint | None,
    out: Callable[[str], None],
    t0: float,
    resume_command: str | None,
) -> TrainSummary:
    import truck_lanes

    spec = env_spec(cfg)
    # SB3's Monitor in a VecEnv without DummyVecEnv's per-step deep copies (vec_env.py).
    env = wrap_single_env(make_env(cfg))
    previous = RunRecord.read(run_dir) if point is not None else None
    if point is not None:
        loaded = load_checkpoint(
            point,
            # force_reset: a new process cannot continue the killed one's episode.
            lambda p: model_class(cfg).load(p, env=env, device=cfg.device, force_reset=True),
        )
        model, point = loaded.model, loaded.point
        for note in loaded.notes:
            out(note)
        # How updates are computed is this process's choice, not the checkpoint's.
        model.compile_update = cfg.train.compile_update
        model.precision = cfg.train.precision
        dropped = truncate_evaluations(run_dir / EVAL_CSV, point.timesteps)
        out(
            f"resuming from {point.model_path.name} (step {point.timesteps:,}, "
            f"{model.replay_buffer.size():,} transitions in replay)"
            + (f"; dropped {dropped} evaluation row(s) after it" if dropped else "")
        )
    else:
        if cfg.resume and _has_run(run_dir):
            out(f"resume=true but {run_dir} has no checkpoint yet: starting from scratch")
        truncate_evaluations(run_dir / EVAL_CSV, -1)
        write_config_record(cfg, run_dir)
        model = make_model(cfg, env)
    setattr(model, ENV_SPEC_ATTR, spec.to_json())
    _shield_with_q_values(env, model)

    sha, _ = git_commit()
    record = RunRecord(
        env=spec,
        net=cfg.net.name,
        seed=cfg.seed,
        total_timesteps=cfg.train.total_timesteps,
        done_timesteps=point.timesteps if point is not None else 0,
        last_checkpoint=point.model_path.name if point is not None else None,
        truck_lanes_version=truck_lanes.__version__,
        git_commit=sha,
        # Readers such as experiments/ tell a PER or shielded run from a grid run by these.
        extra={"replay": cfg.replay.name, "safety": cfg.safety, "algo": cfg.algo.name},
    )
    wall_before = 0.0
    if previous is not None:
        record.started = previous.started
        record.extra = {**previous.extra, **record.extra}
        wall_before = previous.wall_time_s
    safety_cb = None
    if cfg.safety != "off":
        from truck_lanes.envs.safety import KINDS

        at = point.timesteps if point is not None else 0
        counted = record.extra.get(SAFETY_COUNTS)
        if previous is None or previous.done_timesteps != at or not isinstance(counted, dict):
            # No counts of this checkpoint (a run made before the counts, or a resume from
            # an older checkpoint than run.json's): count from here, and say so.
            counted = {"from_step": at}
        safety_cb = SafetyCountCallback(KINDS[cfg.safety], counted)
        record.extra[SAFETY_COUNTS] = dict(safety_cb.totals)
    record.write(run_dir)

    def on_checkpoint(p: ResumePoint) -> None:
        record.done_timesteps, record.last_checkpoint = p.timesteps, p.model_path.name
        record.wall_time_s = wall_before + time.perf_counter() - t0
        if safety_cb is not None:
            record.extra[SAFETY_COUNTS] = dict(safety_cb.totals)
        record.write(run_dir)

    logger = _tensorboard_logger(run_dir / "tb", point.timesteps + 1 if point else None)
    model.set_logger(logger)

    total = cfg.train.total_timesteps
    eval_cb = PaperEvalCallback(
        run_dir,
        scenario=cfg.env.name,
        eval_freq=cfg.eval.freq,
        n_episodes=cfg.eval.n_episodes,
        sim_overrides=cfg.env.sim or None,
        seed_base=cfg.eval.seed_base,
        save_replay_buffer=cfg.eval.save_replay_buffer,
        on_checkpoint=on_checkpoint,
    )
    progress_cb = ProgressCallback(total, eval_cb, cfg.progress_interval_s, printer=out)
    interrupt_cb = InterruptCallback()
    callbacks: list[Any] = [eval_cb, progress_cb, interrupt_cb]
    if safety_cb is not None:
        # First: a checkpoint written by eval_cb at step N then holds the counts up to N.
        callbacks.insert(0, safety_cb)
    start = model.num_timesteps
    remaining = total - start
    algo = f" ensemble of {cfg.algo.n_members}" if cfg.algo.name == "ensemble" else ""
    out(
        f"training {cfg.agent.name}-{cfg.net.name}{algo} on {cfg.env.name}, seed {cfg.seed}: "
        f"{remaining:,} of {total:,} steps to go; run dir {run_dir}; {code_version()}"
    )
    continue_with = resume_command or "the same command with resume=true"
    try:
        model.learn(
            total_timesteps=remaining,
            callback=callbacks,
            log_interval=LOG_INTERVAL_EPISODES,
            reset_num_timesteps=point is None,
        )
        save_model_atomic(model, run_dir / FINAL_MODEL_FILE)
    except TrainingInterrupted:
        p = save_checkpoint(run_dir, model, save_replay_buffer=cfg.eval.save_replay_buffer)
        interrupt_cb.restore()
        on_checkpoint(p)
        record.status = "interrupted"
        record.write(run_dir)
        logger.close()
        env.close()
        out(
            f"interrupted ({interrupt_cb.signal_name}) at step {p.timesteps:,}: saved "
            f"{p.model_path.name}; continue with: {continue_with}"
        )
        raise KeyboardInterrupt from None
    except RunWriteFailed as exc:
        # The files written before stay valid: checkpoint.json still names the last whole
        # checkpoint, from which resume=true continues.
        with contextlib.suppress(Exception):
            logger.close()
        env.close()
        raise RunRefused(f"{exc}: {continue_with}")  # noqa: B904  (see RunWriteFailed)
    finally:
        interrupt_cb.restore()
    record.done_timesteps = model.num_timesteps
    record.status = "finished"
    record.wall_time_s = wall_before + time.perf_counter() - t0
    if safety_cb is not None:
        record.extra[SAFETY_COUNTS] = dict(safety_cb.totals)
    try:
        record.write(run_dir)
    except RunWriteFailed as exc:
        raise RunRefused(f"{exc}: {continue_with}")  # noqa: B904  (see RunWriteFailed)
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
