"""Gymnasium environment TruckCrossing-v0: the truck at an unsignalled crossing."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces

from truck_lanes.envs.actions import ACTION_NAMES, action_index, decide
from truck_lanes.envs.truck_env import TruckEnv, reward_from_overrides
from truck_lanes.sim import SimParams
from truck_lanes.sim.crossing import CrossingSim, crossing_obs_bounds
from truck_lanes.sim.params import check_types
from truck_lanes.sim.validation import ParamError, check_range

CROSSING_ACTIONS = ACTION_NAMES["agent2"][:4]
"""Agent2's longitudinal actions, the crossing's action space: keep, −2, −9, +2 m/s²."""


@dataclass(frozen=True)
class CrossingRewardParams:
    """Reward terms of the crossing (docs/environments.md, "TruckCrossing-v0"); they add up."""

    progress_scale: float = 15.0
    """Δd_max = Δt·v_max of the crossing's road: the progress reward is Δd / Δd_max [m]."""
    collision: float = -10.0
    """Reward on a collision, which terminates [-]."""
    near_collision: float = -10.0
    """Reward for a near collision (gap under 4.8 m), at most once per decision [-]."""
    forced_braking: float = -10.0
    """Reward when a priority car brakes harder than MOBIL's b_safe (4 m/s²) because of the
    truck, at most once per decision [-]."""

    def __post_init__(self) -> None:
        check_types(self, "reward")
        check_range(self.progress_scale > 0, "reward.progress_scale", "> 0", self.progress_scale)

    @classmethod
    def from_overrides(
        cls, reward: CrossingRewardParams | Mapping[str, Any] | None
    ) -> CrossingRewardParams:
        """``reward`` itself, the defaults (None), or the defaults with a mapping's fields.

        Raises:
            ParamError: an unknown field, a value out of range, or no mapping.
        """
        return reward_from_overrides(cls, reward, "{forced_braking: -10}")


class TruckCrossingEnv(TruckEnv):
    """A truck-semitrailer crossing a two-lane priority road at an unsignalled crossing.

    ## Description
    The paper's method on a third case (docs/environments.md, "TruckCrossing-v0"). The
    16.5 m truck-semitrailer approaches, on a one-lane road, a crossing with a priority
    road of two lanes, one per direction, and must cross straight over. The priority road
    carries 8 IDM cars on position-indexed desired-speed trajectories (40-60 km/h) that do
    not yield; their IDM sees the truck as an obstacle while its body is in their lane.

    ## Action Space
    ``Discrete(4)``, Agent2's longitudinal actions: 0 keep speed, 1 −2 m/s², 2 −9 m/s²,
    3 +2 m/s², held for the 1 s interval, speed clipped to [0, 15] m/s. No lane changes.

    ## Observation Space
    ``Box(27,)`` of float32, the other cases' layout (3 ego inputs, 8 vehicles of 3):

    | index | meaning | range |
    |---|---|---|
    | 0 | ego speed / 15 m/s | [0, 1] |
    | 1 | front bumper to the priority road's near edge / Δs_max, clipped | [−1, 1] |
    | 2 | trailer rear to the priority road's far edge / Δs_max, clipped | [−1, 1] |
    | 3+3i | distance to the conflict point along its road / Δs_max (clipped; ahead > 0) | [−1, 1] |
    | 4+3i | car's speed / 33.3 m/s | [0, 1] |
    | 5+3i | car's direction along the priority road: −1 (near lane) or +1 (far lane) | {−1, 1} |

    for cars i = 0..7 sorted by |distance|, nearest first; absent slots are (−1, 0, 0).
    Δs_max = 250 m (``sim.obs_distance``).

    ## Rewards
    Per decision, the sum of ``info["rewards"]``: ``progress`` Δd/15 m (the distance
    clipped at the route's end); ``collision`` −10; ``near_collision`` −10 when the gap to a
    car whose body overlaps the truck's x-extent falls under 4.8 m during the interval;
    ``forced_braking`` −10 when a priority car brakes harder than 4 m/s² because of the
    truck during the interval.

    ## Starting State
    The truck's front 100–200 m before the stop line at U(5, 15) m/s. Per direction, four
    cars whose arrivals at the conflict point start U(0, 20) s from now and follow at
    2 s plus exponential headways (flow U(200, 900) veh/h per direction).

    ## Episode End
    ``terminated``: a collision (oriented-box overlap of the tractor or the trailer with a
    car). ``truncated``: the trailer's rear 50 m past the priority road (checked once per
    decision), or the time limit ``scenario.max_duration`` (200 s).

    ## Arguments
    - ``agent``: ``"agent2"`` (its longitudinal actions); the only one here.
    - ``render_mode``: ``None``, ``"rgb_array"`` or ``"human"``.
    - ``sim``: a :class:`~truck_lanes.sim.params.SimParams` of kind ``"crossing"``, or a
      dict of nested overrides, e.g. ``{"crossing": {"flow_range": [400, 900]}}``.
    - ``reward``: a :class:`CrossingRewardParams` or a dict of its fields.

    ## Version History
    New: the id has no earlier versions.
    """

    def __init__(
        self,
        agent: str = "agent2",
        render_mode: str | None = None,
        sim: SimParams | dict[str, Any] | None = None,
        reward: CrossingRewardParams | dict[str, Any] | None = None,
    ) -> None:
        if agent != "agent2":
            raise ParamError(
                f"agent={agent!r} is not allowed: choose agent2 (the crossing has Agent2's "
                "longitudinal actions only)"
            )
        super().__init__("crossing", agent, render_mode, sim, None)
        self.crossing_reward = CrossingRewardParams.from_overrides(reward)
        self.action_names = CROSSING_ACTIONS
        self.action_space = spaces.Discrete(len(CROSSING_ACTIONS))
        low, high = crossing_obs_bounds()
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        assert isinstance(self.sim, CrossingSim)
        self.crossing_sim: CrossingSim = self.sim

    def step(self, action: np.int64 | int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply one decision and simulate one decision interval (1 s)."""
        if self._needs_reset:
            raise RuntimeError(
                "step() called before reset() or after the episode ended; call reset() first"
            )
        a = action_index(action)
        if not 0 <= a < len(self.action_names):
            raise ParamError(
                f"action={action!r} is not in the action space "
                f"Discrete({len(self.action_names)}) of the crossing: allowed "
                + ", ".join(f"{i} ({n})" for i, n in enumerate(self.action_names))
            )
        sim, rows = self.crossing_sim, self._rows
        route = sim.route(0)
        d_before = min(self._status.distance, route)
        lateral, accel, use_idm = self._commands[a]
        terminated_a, truncated_a = decide(sim, rows, lateral, accel, use_idm)
        terminated, truncated = bool(terminated_a[0]), bool(truncated_a[0])
        rp = self.crossing_reward
        ego = self._status = sim.status(0)
        rewards = {
            "progress": (min(ego.distance, route) - d_before) / rp.progress_scale,
            "collision": rp.collision if ego.collided else 0.0,
            "near_collision": rp.near_collision if ego.near_collision else 0.0,
            "forced_braking": rp.forced_braking if sim.forced_braking(0) else 0.0,
        }
        self._needs_reset = terminated or truncated
        if self.render_mode == "human":
            self.render()
        return (
            self._observe(),
            float(sum(rewards.values())),
            terminated,
            truncated,
            self._info(rewards),
        )

    def render(self) -> np.ndarray | None:
        """Top-down view of the crossing (``CrossingRenderer``).

        Both roads, the conflict zone, the truck's two bodies, the cars and their velocity
        arrows.
        """
        if self.render_mode is None:
            return super().render()
        from truck_lanes.envs.crossing_rendering import CrossingRenderer  # lazy: pillow

        if self._renderer is None:
            self._renderer = CrossingRenderer(
                human=self.render_mode == "human", fps=self.metadata["render_fps"]
            )
        frame = self._renderer.draw(self.crossing_sim.scene(0))
        if self.render_mode == "human":
            self._renderer.show(frame)
            return None
        return frame

    def _info(self, rewards: dict[str, float] | None) -> dict[str, Any]:
        info = super()._info(rewards)
        for key in ("lane", "setpoint_lane"):
            del info[key]
        info["forced_braking"] = self.crossing_sim.forced_braking(0)
        info["route"] = self.crossing_sim.route(0)
        return info
