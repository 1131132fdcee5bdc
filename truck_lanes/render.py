"""Render one episode of a policy to a GIF or MP4 (docs/runs.md, "Evaluating a run").

Usage::

    python -m truck_lanes.render env=highway policy=reference seed=7 out=ep.gif
    python -m truck_lanes.render env=overtake policy=random agent=agent2 out=ep.mp4 fps=2

The file is written relative to the caller's folder; this CLI makes no Hydra run folder and
no log files. There is one frame per decision (the simulator advances 1 s per step) plus the
initial state, so the default of 4 fps plays the episode at 4x real time.

A model is rendered on the env it was trained on, as ``truck_lanes.evaluate`` does
(docs/runs.md, "Evaluating a run"). ``out``, ``fps`` and ``max_steps`` are checked before
the episode runs, and no folder is created.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import hydra
import numpy as np
from hydra.core.config_store import ConfigStore

from truck_lanes.cli_common import (
    UserError,
    announce_compile,
    build_policy,
    check_known_keys,
    check_writable_file,
    cli_main,
    describe_fields,
    quiet_defaults,
    quiet_hydra,
    report_user_errors,
    resolve_env,
)
from truck_lanes.envs import ENV_IDS, SCENARIOS
from truck_lanes.envs.policies import Policy

VIDEO_SUFFIXES = (".gif", ".mp4")


@dataclass
class RenderConfig:
    """Schema of the render CLI; unknown keys or wrong types fail when Hydra composes it."""

    env: str | None = None
    """Scenario: ``highway`` or ``overtake``; default: the model's, else highway."""
    policy: str = "reference"
    """``reference``, ``stay``, ``random`` or a path to a trained model (``.zip``)."""
    agent: str | None = None
    """``agent1`` or ``agent2`` where the policy leaves it open (``random``)."""
    seed: int = 0
    """Seed of the episode (``env.reset(seed=...)``) and of a random policy."""
    out: str = "episode.gif"
    """Output file, relative to the caller's folder; ``.gif`` or ``.mp4``."""
    fps: int = 4
    """Frames per second of the video; one frame is one 1 s decision."""
    max_steps: int | None = None
    """Stop after this many decisions; ``None`` runs to the episode's end."""
    sim: dict[str, Any] = field(default_factory=dict)
    """SimParams overrides, on top of a model's training env, e.g. {idm: {T: 1.2}}."""
    force: bool = False
    """Render even when env/sim change what the model sees (its observation)."""
    uncertainty: str | None = None
    """An ensemble model's rule: ``mean`` or ``cv`` (docs/ensemble.md); default: mean Q."""
    threshold: float = 0.02
    """The ``cv`` rule's largest coefficient of variation of an action [-]."""
    defaults: list[Any] = field(default_factory=quiet_defaults)
    hydra: Any = field(default_factory=quiet_hydra)


ConfigStore.instance().store(name="render", node=RenderConfig)


@dataclass(frozen=True)
class EpisodeSummary:
    """What :func:`record_episode` reports about the episode it rendered."""

    steps: int
    """Decisions taken [-]."""
    distance: float
    """Distance driven by the ego [m]."""
    mean_speed: float
    """Mean speed of the ego [m/s]."""
    collision: bool
    """Whether the episode ended in a collision."""
    off_road: bool
    """Whether the episode ended by a lane change off the road."""
    infos: tuple[dict[str, Any], ...] = ()
    """The env's ``info`` of each step; with an ensemble's rule, plus ``cv`` (c_v of the
    executed action) and ``fallback`` (whether the decision fell back)."""


def record_episode(
    scenario: str,
    policy: Policy,
    seed: int = 0,
    max_steps: int | None = None,
    sim: dict[str, Any] | None = None,
) -> tuple[list[np.ndarray], EpisodeSummary]:
    """Run one episode of ``policy`` and draw a frame before the first and after each step.

    Args:
        scenario: ``"highway"`` or ``"overtake"``.
        policy: Any :class:`~truck_lanes.envs.policies.Policy`; its ``agent`` picks the
            action space.
        seed: Seed of ``env.reset``.
        max_steps: Stop after this many decisions; ``None`` runs to the episode's end.
        sim: SimParams overrides of the env.

    Returns:
        The frames (``steps + 1`` of them, each ``(H, W, 3)`` uint8) and a summary.

    Raises:
        ValueError: An unknown scenario.
    """
    if scenario not in ENV_IDS:
        raise ValueError(f"env={scenario!r} is not allowed: choose one of {', '.join(SCENARIOS)}")
    kwargs: dict[str, Any] = {"sim": sim} if sim else {}
    env = gym.make(ENV_IDS[scenario], agent=policy.agent, render_mode="rgb_array", **kwargs)
    try:
        obs, info = env.reset(seed=seed)
        bsim, rows = env.unwrapped.sim, np.zeros(1, dtype=np.int64)  # type: ignore[attr-defined]
        frames = [env.render()]
        steps, done = 0, False
        infos: list[dict[str, Any]] = []
        while not done and (max_steps is None or steps < max_steps):
            action = policy.act(obs[None], bsim, rows)
            obs, _, terminated, truncated, info = env.step(int(action[0]))
            last_cv = getattr(policy, "last_cv", None)
            if last_cv is not None:
                info = {
                    **info,
                    "cv": float(last_cv[0]),
                    "fallback": bool(policy.last_fallback[0]),  # type: ignore[attr-defined]
                }
            infos.append(info)
            frames.append(env.render())
            steps += 1
            done = terminated or truncated
    finally:
        env.close()
    summary = EpisodeSummary(
        steps=steps,
        distance=float(info["distance"]),
        mean_speed=float(info["mean_speed"]),
        collision=bool(info["collision"]),
        off_road=bool(info["off_road"]),
        infos=tuple(infos),
    )
    return frames, summary  # type: ignore[return-value]


def check_out(out: str | Path) -> Path:
    """``out`` as a path, once it is known that :func:`write_video` can write it.

    Raises:
        ValueError: A suffix other than ``.gif`` or ``.mp4``.
        ImportError: An MP4 without the ``imageio-ffmpeg`` package.
    """
    path = Path(out)
    suffix = path.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise ValueError(
            f"out={str(out)!r} has an unsupported suffix: use one of {', '.join(VIDEO_SUFFIXES)}"
        )
    if suffix == ".mp4" and importlib.util.find_spec("imageio_ffmpeg") is None:
        raise ImportError(
            "writing .mp4 needs the imageio-ffmpeg package: "
            "pip install imageio-ffmpeg, or write a .gif instead"
        )
    return path


def write_video(frames: list[np.ndarray], out: str | Path, fps: int) -> Path:
    """Write ``frames`` to ``out``, a GIF (Pillow) or an MP4 (imageio-ffmpeg), by suffix.

    Raises:
        ValueError: Another suffix, or no frames.
        ImportError: An MP4 without the ``imageio-ffmpeg`` package.
    """
    path = check_out(out)
    if not frames:
        raise ValueError("no frames to write")
    check_fps(fps)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        import imageio.v3 as iio

        # Pillow's GIF writer takes the frame duration in milliseconds; loop=0 repeats forever.
        iio.imwrite(path, np.stack(frames), extension=".gif", duration=1000.0 / fps, loop=0)
    else:
        import imageio.v2 as iio2

        ims: list[Any] = list(frames)
        iio2.mimwrite(
            path, ims, format="FFMPEG", fps=fps, codec="libx264", quality=8, macro_block_size=16
        )
    return path


def check_fps(fps: int) -> None:
    """Raises ValueError unless ``fps >= 1``."""
    if not isinstance(fps, int) or fps < 1:
        raise ValueError(f"fps={fps!r} is out of range: allowed an integer >= 1")


def render(cfg: RenderConfig) -> tuple[Path, EpisodeSummary]:
    """Build the policy named in ``cfg``, record one episode and write it to ``cfg.out``.

    ``env``, ``out``, ``fps`` and ``max_steps`` are checked before the episode runs.

    Returns:
        The written file and the episode's summary.
    """
    if cfg.env is not None and cfg.env not in SCENARIOS:
        raise ValueError(f"env={cfg.env!r} is not allowed: choose one of {', '.join(SCENARIOS)}")
    check_writable_file(check_out(cfg.out), "out")  # no folder is created for the user
    check_fps(cfg.fps)
    if cfg.max_steps is not None and cfg.max_steps < 1:
        raise UserError(
            f"max_steps={cfg.max_steps!r} is out of range: allowed >= 1, or null for the whole "
            "episode"
        )
    scenario, sim = resolve_env(cfg.policy, cfg.env, cfg.agent, cfg.sim, cfg.force)
    policy = build_policy(
        cfg.policy,
        scenario,
        cfg.agent,
        seed=cfg.seed,
        uncertainty=cfg.uncertainty,
        threshold=cfg.threshold,
    )
    announce_compile()
    frames, summary = record_episode(
        scenario, policy, seed=cfg.seed, max_steps=cfg.max_steps, sim=sim
    )
    return write_video(frames, cfg.out, cfg.fps), summary


def help_text() -> str:
    """``--help``: what the command does and every field with its meaning."""
    return (
        (__doc__ or "").strip()
        + "\n\nFields (key=default  meaning):\n"
        + "\n".join(describe_fields(RenderConfig, skip=("defaults", "hydra")))
        + "\n\n--debug (or HYDRA_FULL_ERROR=1) shows the full trace of an error."
    )


@hydra.main(version_base="1.3", config_path=None, config_name="render")
def _hydra_main(cfg: RenderConfig) -> None:
    def task() -> None:
        check_known_keys(cfg)  # type: ignore[arg-type]
        path, s = render(cfg)
        print(
            f"wrote {path.resolve()} ({s.steps + 1} frames at {cfg.fps} fps): {s.steps} "
            f"steps, distance {s.distance:.1f} m, mean speed {s.mean_speed:.2f} m/s, "
            f"collision {s.collision}" + (", off road" if s.off_road else "")
        )

    report_user_errors(task)


def main() -> None:
    """Entry point (``truck-lanes-render``): see the module docstring."""
    cli_main(_hydra_main, help_text)


if __name__ == "__main__":
    main()
