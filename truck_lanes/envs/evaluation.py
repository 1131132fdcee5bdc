"""The paper's evaluation harness: fixed seeds, collision-free fraction, performance index.

All episodes of an evaluation run in one :class:`~truck_lanes.sim.core.BatchedSim` batch, one
policy call per decision for all of them, through the same action table and episode-end rule
as the gymnasium env. An episode is fully defined by its seed, so the reference driver's mean
speed v̄_ref is computed once per seed and cached.
"""

from __future__ import annotations

import functools
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from gymnasium.utils import seeding

from truck_lanes.envs.actions import ACTION_NAMES, action_table, decide
from truck_lanes.envs.policies import Policy, reference_for
from truck_lanes.envs.safety import SafetyLayer
from truck_lanes.envs.truck_env import make_sim_params
from truck_lanes.sim.core import BatchedSim
from truck_lanes.sim.params import SimParams
from truck_lanes.sim.validation import check_range

EVAL_SEED_BASE = 1_000_000_000
"""Evaluation episode i has seed ``EVAL_SEED_BASE + i``; training runs use small seeds."""

PI_HIST_EDGES = np.linspace(0.0, 1.5, 61)
"""Bins of the p̃ histogram (values outside are clipped into the end bins)."""


@dataclass(frozen=True)
class EpisodeStats:
    """Per-episode outcome of a batch of episodes."""

    seeds: np.ndarray
    distance: np.ndarray
    """Distance driven, not clipped [m]."""
    mean_speed: np.ndarray
    """Distance over time [m/s]."""
    collided: np.ndarray
    off_road: np.ndarray
    near_collisions: np.ndarray
    """Decisions with a near collision."""
    action_counts: np.ndarray
    """``(n_actions,)`` over all decisions of all episodes."""
    steps: int
    """Decisions taken in total."""
    rejections: np.ndarray
    """Initial states redrawn per episode."""
    route: np.ndarray | None = None
    """Per episode, the distance that completes it [m], where the scenario has one (the
    crossing); else None and p̃ uses ``scenario.d_max``."""
    forced_braking: np.ndarray | None = None
    """Decisions in which a car braked harder than b_safe for the truck (the crossing)."""


@dataclass(frozen=True)
class EvalResult:
    """The paper's evaluation figures for one policy on one seed set (Sect. III-D)."""

    policy: str
    scenario: str
    agent: str
    n_episodes: int
    collision_free: float
    """p̂: fraction of episodes without collision or off-road."""
    performance_index: float
    """Mean p̃ = (d/d_max)·(v̄/v̄_ref)."""
    pi: np.ndarray = field(repr=False)
    """p̃ per episode."""
    action_shares: dict[str, float]
    reference_collision_free: float
    near_collisions: float
    """Near collisions per episode."""
    mean_speed: float
    """[m/s]"""
    wall_time: float
    """[s]"""
    episodes: EpisodeStats = field(repr=False)
    interventions: dict[str, float] = field(default_factory=dict)
    """Safety-layer interventions per episode, by kind; empty without the layer
    (:class:`~truck_lanes.envs.safety.SafetyLayer`)."""
    forced_braking: float | None = None
    """Forced-braking events per episode (decisions in which a car braked harder than
    b_safe for the truck), where the scenario has them (the crossing); else None."""

    def pi_histogram(self) -> np.ndarray:
        """Counts of p̃ over :data:`PI_HIST_EDGES`."""
        clipped = np.clip(self.pi, PI_HIST_EDGES[0], PI_HIST_EDGES[-1] - 1e-9)
        return np.histogram(clipped, bins=PI_HIST_EDGES)[0]

    def as_row(self) -> dict[str, float]:
        """The evaluations.csv columns (without ``timesteps``)."""
        row: dict[str, float] = {
            "collision_free": self.collision_free,
            "performance_index": self.performance_index,
            "performance_index_std": float(np.std(self.pi)),
            "near_collisions": self.near_collisions,
            "mean_speed": self.mean_speed,
        }
        for name, share in self.action_shares.items():
            row[f"action_share/{name}"] = share
        for i, count in enumerate(self.pi_histogram()):
            row[f"pi_hist/{i}"] = float(count)
        for kind, per_episode in self.interventions.items():
            row[f"interventions/{kind}"] = per_episode
        if self.forced_braking is not None:
            row["forced_braking"] = self.forced_braking
        row["wall_time"] = self.wall_time
        return row

    def table(self) -> str:
        """A plain-text summary table."""
        lines = [
            f"policy {self.policy} on {self.scenario} ({self.agent}), "
            f"{self.n_episodes} episodes, {self.wall_time:.2f} s",
            f"  collision-free p̂          {100 * self.collision_free:7.2f} %",
            f"  performance index p̃       {self.performance_index:7.4f}"
            f"  (std {np.std(self.pi):.4f}, median {np.median(self.pi):.4f})",
            f"  p̃ == 1 exactly            {100 * np.mean(self.pi == 1.0):7.2f} %",
            f"  mean speed                 {self.mean_speed:7.2f} m/s",
            f"  near collisions / episode  {self.near_collisions:7.3f}",
            f"  reference collision-free   {100 * self.reference_collision_free:7.2f} %",
            "  action shares              "
            + ", ".join(f"{k} {100 * v:.2f}%" for k, v in self.action_shares.items()),
        ]
        if self.forced_braking is not None:
            lines.append(f"  forced braking / episode   {self.forced_braking:7.3f}")
        if self.interventions:
            lines.append(
                "  safety interventions / ep. "
                + ", ".join(f"{k} {v:.3f}" for k, v in self.interventions.items())
            )
        return "\n".join(lines)


def run_episodes(
    policy: Policy,
    params: SimParams,
    seeds: np.ndarray,
    progress: bool = False,
    on_decision: Callable[[BatchedSim, np.ndarray, np.ndarray], None] | None = None,
) -> EpisodeStats:
    """Run one episode per seed with ``policy``, all in one batch, until each ends.

    ``on_decision(sim, rows, actions)``, if given, sees every decision before it is applied
    (for analyses such as ``experiments/collision_analysis.py``).
    """
    n = len(seeds)
    sim = BatchedSim(params, n)
    for i, s in enumerate(seeds):
        rng, _ = seeding.np_random(int(s))
        sim.reset(i, rng)
    table = action_table(policy.agent)
    n_actions = len(ACTION_NAMES[policy.agent])
    counts = np.zeros(n_actions, dtype=np.int64)
    active = np.arange(n, dtype=np.int64)
    steps = 0
    t0 = time.perf_counter()
    while active.size:
        obs = sim.observe(active)
        actions = np.asarray(policy.act(obs, sim, active), dtype=np.int64)
        if actions.shape != active.shape or actions.min() < 0 or actions.max() >= n_actions:
            raise ValueError(
                f"policy {policy.name!r} returned invalid actions for "
                f"{policy.agent}: expected {active.size} values in 0..{n_actions - 1}"
            )
        if on_decision is not None:
            on_decision(sim, active, actions)
        counts += np.bincount(actions, minlength=n_actions)
        steps += active.size
        terminated, truncated = decide(
            sim, active, table.lateral[actions], table.accel[actions], table.use_idm[actions]
        )
        active = active[~(terminated | truncated)]
        if progress and sys.stderr.isatty():
            print(
                f"\r  {n - active.size}/{n} episodes done, {time.perf_counter() - t0:.1f} s",
                end="",
                file=sys.stderr,
            )
    if progress and sys.stderr.isatty():
        print(file=sys.stderr)
    end = sim.outcomes()
    return EpisodeStats(
        seeds=np.asarray(seeds),
        distance=end["distance"],
        mean_speed=end["distance"] / np.maximum(end["time"], 1e-9),
        collided=end["collided"],
        off_road=end["off_road"],
        near_collisions=end["near_collisions"],
        action_counts=counts,
        steps=steps,
        rejections=sim.rejections.copy(),
        route=end.get("route"),
        forced_braking=end.get("forced_braking"),
    )


@functools.lru_cache(maxsize=16)
def reference_episodes(params: SimParams, seed_base: int, n_episodes: int) -> EpisodeStats:
    """The reference driver on the evaluation seeds; cached per parameters and seed set."""
    seeds = seed_base + np.arange(n_episodes)
    return run_episodes(reference_for(params.scenario.kind), params, seeds)


def evaluate(
    policy: Policy,
    scenario: str = "highway",
    n_episodes: int = 1000,
    *,
    sim: SimParams | dict[str, Any] | None = None,
    seed_base: int = EVAL_SEED_BASE,
    progress: bool = False,
) -> EvalResult:
    """Evaluate ``policy`` greedily on the fixed seeds ``seed_base + range(n_episodes)``.

    Raises:
        ParamError: ``n_episodes < 1``, ``seed_base < 0``, or an unknown scenario or sim
            field.
    """
    check_range(n_episodes >= 1, "n_episodes", ">= 1", n_episodes)
    check_range(seed_base >= 0, "seed_base", ">= 0 (gymnasium's seeds)", seed_base)
    params = make_sim_params(scenario, sim)
    t0 = time.perf_counter()
    ref = reference_episodes(params, seed_base, n_episodes)
    ep = run_episodes(policy, params, seed_base + np.arange(n_episodes), progress)
    d_max = ep.route if ep.route is not None else params.scenario.d_max
    pi = (np.minimum(ep.distance, d_max) / d_max) * (ep.mean_speed / ref.mean_speed)
    crashed = ep.collided | ep.off_road
    total = max(int(ep.action_counts.sum()), 1)
    return EvalResult(
        policy=policy.name,
        scenario=scenario,
        agent=policy.agent,
        n_episodes=n_episodes,
        collision_free=float(np.mean(~crashed)),
        performance_index=float(np.mean(pi)),
        pi=pi,
        action_shares={
            name: float(c / total)
            for name, c in zip(ACTION_NAMES[policy.agent], ep.action_counts, strict=True)
        },
        reference_collision_free=float(np.mean(~(ref.collided | ref.off_road))),
        near_collisions=float(np.mean(ep.near_collisions)),
        mean_speed=float(np.mean(ep.mean_speed)),
        wall_time=time.perf_counter() - t0,
        episodes=ep,
        interventions=(
            policy.interventions.per_episode() if isinstance(policy, SafetyLayer) else {}
        ),
        forced_braking=(
            float(np.mean(ep.forced_braking)) if ep.forced_braking is not None else None
        ),
    )
