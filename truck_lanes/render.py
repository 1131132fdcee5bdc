"""Render one episode of a policy to a GIF or MP4 (docs/runs.md, "Evaluating a run").

Usage::

    python -m truck_lanes.render env=highway policy=reference seed=7 out=ep.gif
    python -m truck_lanes.render env=overtake policy=random agent=agent2 out=ep.mp4 fps=2
    python -m truck_lanes.render env=highway variant=standstill seed=3 out=standstill.gif

The file is written relative to the caller's folder; this CLI makes no Hydra run folder and
no log files. There is one frame per decision (the simulator advances 1 s per step) plus the
initial state, so the default of 4 fps plays the episode at 4x real time.

A model is rendered on the env it was trained on, as ``truck_lanes.evaluate`` does
(docs/runs.md, "Evaluating a run"). ``out``, ``fps``, ``seed`` and ``max_steps`` are checked
before the episode runs, and no folder is created; an existing ``out`` is kept unless
``force=true``. An MP4 needs the ``video`` extra: ``pip install "truck_lanes[video]"``.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from truck_lanes.cli_common import (
    UserError,
    announce_compile,
    build_policy,
    check_env_name,
    check_safety,
    check_variant,
    check_writable_file,
    quiet_cli,
    quiet_defaults,
    quiet_hydra,
    resolve_env,
)
from truck_lanes.envs import ACTION_NAMES, ENV_IDS, SCENARIOS
from truck_lanes.envs.policies import Policy
from truck_lanes.envs.safety import SafetyLayer
from truck_lanes.sim.params import TRAIN_VARIANT
from truck_lanes.sim.validation import ParamError, check_choice, check_range

VIDEO_SUFFIXES = (".gif", ".mp4")


@dataclass
class RenderConfig:
    """Schema of the render CLI; unknown keys or wrong types fail when Hydra composes it."""

    env: str | None = None
    """Scenario: ``highway``, ``overtake`` or ``crossing``; default: the model's, else highway."""
    policy: str = "reference"
    """``reference``, ``stay``, ``random``, ``scripted`` or a path to a trained model (``.zip``)."""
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
    variant: str = TRAIN_VARIANT
    """Situation: ``train`` (the training distribution), or outside it: ``standstill``,
    ``fast_cars`` (highway), ``fast_oncoming``, ``oncoming_platoon`` (overtake)."""
    force: bool = False
    """Overwrite an existing ``out``, and render even when env/sim change what the model
    sees (its observation)."""
    safety: str = "off"
    """The safety layer under the policy (docs/safety.md): ``off``, ``on`` (the lookahead
    shield) or ``rules`` (the rule layer); each step's ``info["safety"]`` says what it did."""
    uncertainty: str | None = None
    """An ensemble model's rule: ``mean`` or ``cv`` (docs/ensemble.md); default: mean Q."""
    threshold: float = 0.02
    """The ``cv`` rule's largest coefficient of variation of an action [-]."""
    defaults: list[Any] = field(default_factory=quiet_defaults)
    hydra: Any = field(default_factory=quiet_hydra)


@dataclass(frozen=True)
class EpisodeSummary:
    """What :func:`record_episode` reports about the episode it rendered."""

    agent: str
    """The action space: ``agent1`` or ``agent2`` (names in ``ACTION_NAMES``)."""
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
    executed action) and ``fallback`` (whether the decision fell back); under a safety
    layer, plus ``safety`` as :class:`~truck_lanes.envs.safety.SafetyWrapper` gives it
    (``wanted`` by the policy, ``action`` executed, ``intervention`` kind or ``""``, this
    episode's ``counts``)."""
    interventions: dict[str, int] = field(default_factory=dict)
    """Under a safety layer: the episode's interventions by kind; else empty."""


def record_episode(
    scenario: str,
    policy: Policy,
    seed: int = 0,
    max_steps: int | None = None,
    sim: dict[str, Any] | None = None,
    variant: str = TRAIN_VARIANT,
) -> tuple[list[np.ndarray], EpisodeSummary]:
    """Run one episode of ``policy`` and draw a frame before the first and after each step.

    Args:
        scenario: ``"highway"``, ``"overtake"`` or ``"crossing"``.
        policy: Any :class:`~truck_lanes.envs.policies.Policy`; its ``agent`` picks the
            action space.
        seed: Seed of ``env.reset``.
        max_steps: Stop after this many decisions; ``None`` runs to the episode's end.
        sim: SimParams overrides of the env.
        variant: The env's ``variant`` (docs/environments.md).

    Returns:
        The frames (``steps + 1`` of them, each ``(H, W, 3)`` uint8) and a summary.

    Raises:
        ParamError: An unknown scenario, or an Agent1 policy at the crossing.
    """
    check_choice("env", scenario, SCENARIOS)
    if scenario == "crossing" and policy.agent != "agent2":
        raise ParamError(
            f"policy {policy.name!r} drives the crossing as {policy.agent} (IDM, through the "
            "simulator), but its env takes Agent2's actions: render policy=scripted or a model"
        )
    kwargs: dict[str, Any] = {"sim": sim} if sim else {}
    if variant != TRAIN_VARIANT:
        kwargs["variant"] = variant
    env = gym.make(ENV_IDS[scenario], agent=policy.agent, render_mode="rgb_array", **kwargs)
    try:
        obs, info = env.reset(seed=seed)
        bsim, rows = env.unwrapped.sim, np.zeros(1, dtype=np.int64)  # type: ignore[attr-defined]
        frames = [env.render()]
        steps, done = 0, False
        infos: list[dict[str, Any]] = []
        layer = policy if isinstance(policy, SafetyLayer) else None
        counts: dict[str, int] = {}
        while not done and (max_steps is None or steps < max_steps):
            action = policy.act(obs[None], bsim, rows)
            obs, _, terminated, truncated, info = env.step(int(action[0]))
            if layer is not None:
                # The layer's counts restart with each simulator: this episode's alone.
                counts = {k: int(c[0]) for k, c in layer.interventions.counts.items()}
                info = {
                    **info,
                    "safety": {
                        "wanted": int(layer.last_wanted[0]),
                        "action": int(action[0]),
                        "intervention": layer.last_kinds[0],
                        "counts": counts,
                    },
                }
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
        agent=policy.agent,
        steps=steps,
        distance=float(info["distance"]),
        mean_speed=float(info["mean_speed"]),
        collision=bool(info["collision"]),
        off_road=bool(info["off_road"]),
        infos=tuple(infos),
        interventions=counts,
    )
    return frames, summary  # type: ignore[return-value]


def check_out(out: str | Path) -> Path:
    """``out`` as a path, once it is known that :func:`write_video` can write it.

    Raises:
        ParamError: A suffix other than ``.gif`` or ``.mp4``.
        UserError: An MP4 without the ``video`` extra (the imageio-ffmpeg package).
    """
    path = Path(out)
    suffix = path.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise ParamError(
            f"out={str(out)!r} is not allowed: choose a name ending in one of "
            f"{', '.join(VIDEO_SUFFIXES)}"
        )
    if suffix == ".mp4" and importlib.util.find_spec("imageio_ffmpeg") is None:
        raise UserError(
            f"out={str(out)!r}: writing .mp4 needs the video extra (imageio-ffmpeg): "
            'pip install "truck_lanes[video]", or write a .gif instead'
        )
    return path


def write_video(frames: list[np.ndarray], out: str | Path, fps: int) -> Path:
    """Write ``frames`` to ``out``, a GIF (Pillow) or an MP4 (imageio-ffmpeg), by suffix.

    Raises:
        UserError: Another suffix, or an MP4 without the ``video`` extra.
        ValueError: No frames.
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
    """Raises ParamError unless ``fps`` is an integer ``>= 1``."""
    check_range(isinstance(fps, int) and fps >= 1, "fps", "an integer >= 1", fps)


def render(cfg: RenderConfig) -> tuple[Path, EpisodeSummary]:
    """Build the policy named in ``cfg``, record one episode and write it to ``cfg.out``.

    ``env``, ``out``, ``fps``, ``seed`` and ``max_steps`` are checked before the episode runs.

    Returns:
        The written file and the episode's summary.

    Raises:
        UserError: a bad value, or an existing ``out`` without ``force``.
    """
    check_env_name(cfg.env)
    out = check_out(cfg.out)
    check_writable_file(out, "out")  # no folder is created for the user
    if out.exists() and not cfg.force:
        raise UserError(
            f"out={cfg.out!r} exists; choose another name, delete it, or pass force=true"
        )
    check_fps(cfg.fps)
    check_range(cfg.seed >= 0, "seed", ">= 0 (gymnasium's seeds)", cfg.seed)
    check_range(
        cfg.max_steps is None or cfg.max_steps >= 1,
        "max_steps",
        ">= 1, or null for the whole episode",
        cfg.max_steps,
    )
    scenario, sim = resolve_env(cfg.policy, cfg.env, cfg.agent, cfg.sim, cfg.force)
    check_variant(scenario, cfg.variant)
    check_safety(scenario, cfg.safety)
    policy = build_policy(
        cfg.policy,
        scenario,
        cfg.agent,
        seed=cfg.seed,
        uncertainty=cfg.uncertainty,
        threshold=cfg.threshold,
    )
    if cfg.safety != "off":
        policy = SafetyLayer(policy, mode=cfg.safety)
    announce_compile()
    frames, summary = record_episode(
        scenario, policy, seed=cfg.seed, max_steps=cfg.max_steps, sim=sim, variant=cfg.variant
    )
    return write_video(frames, cfg.out, cfg.fps), summary


def _main(cfg: RenderConfig) -> None:
    path, s = render(cfg)
    print(
        f"wrote {path.resolve()} ({s.steps + 1} frames at {cfg.fps} fps): {s.steps} "
        f"steps, distance {s.distance:.1f} m, mean speed {s.mean_speed:.2f} m/s, "
        f"collision {s.collision}" + (", off road" if s.off_road else "")
    )
    if cfg.safety != "off":
        counts = ", ".join(f"{k} {n}" for k, n in s.interventions.items())
        print(f"safety={cfg.safety} interventions: {counts}")
        names = ACTION_NAMES[s.agent]
        for step, info in enumerate(s.infos, start=1):
            layer = info["safety"]
            if layer["intervention"]:
                print(
                    f"  decision {step}: {layer['intervention']}, {names[layer['wanted']]} -> "
                    f"{names[layer['action']]}"
                )


main = quiet_cli("render", RenderConfig, _main, __doc__)
"""Entry point (``truck-lanes-render``): see the module docstring."""


if __name__ == "__main__":
    main()
