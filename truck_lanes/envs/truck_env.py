"""Gymnasium environments TruckHighway-v0 and TruckOvertake-v0."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from truck_lanes.envs.actions import ACTION_NAMES, AGENTS, action_index, action_table, decide
from truck_lanes.sim import OBS_SIZE, SCENARIO_KINDS, BatchedSim, EgoStatus, obs_bounds
from truck_lanes.sim.params import (
    TRAIN_VARIANT,
    SimParams,
    apply_variant,
    check_types,
    crossing_scenario,
    highway_scenario,
    overtake_scenario,
    variant_names,
)
from truck_lanes.sim.validation import ParamError, ParamTypeError, check_choice, check_range

_R = TypeVar("_R")

SCENARIOS = SCENARIO_KINDS
"""The scenarios of the envs, the simulator's scenario kinds: ``"highway"``, ``"overtake"``,
``"crossing"``."""

VARIANTS = {scenario: variant_names(scenario) for scenario in SCENARIOS}
"""The ``variant=`` names of each scenario, ``"train"`` (the paper's case) first."""


@dataclass(frozen=True)
class RewardParams:
    """Reward terms of the paper (Sect. II-C); the terms add up (docs/environments.md)."""

    progress_scale: float | None = None
    """Δd_max: the progress reward is Δd / Δd_max [m]; None = Δt·v_max of the sim params
    (``decision_interval`` × ``scenario.ego_max_speed``: 25 m by default)."""
    collision: float = -10.0
    """Reward on a collision, which terminates [-]."""
    off_road: float = -10.0
    """Reward for changing lanes off the road, which terminates [-]."""
    near_collision: float = -10.0
    """Reward for a near collision (gap under 4.8 m), at most once per decision [-]."""
    lane_change: float = -1.0
    """Reward when a lane-change action is chosen [-]."""

    def __post_init__(self) -> None:
        check_types(self, "reward")
        check_range(
            self.progress_scale is None or self.progress_scale > 0,
            "reward.progress_scale",
            "> 0, or None for Δt·v_max",
            self.progress_scale,
        )
        # The terms are penalties: a positive one would reward crashing or weaving.
        for name in ("collision", "off_road", "near_collision", "lane_change"):
            value = getattr(self, name)
            check_range(value <= 0, f"reward.{name}", "<= 0 (a penalty)", value)

    @classmethod
    def from_overrides(cls, reward: RewardParams | Mapping[str, Any] | None) -> RewardParams:
        """``reward`` itself, the defaults (None), or the defaults with a mapping's fields.

        Raises:
            ParamError: an unknown field, a value out of range, or no mapping.
        """
        return reward_from_overrides(cls, reward, "{collision: -10}")


def reward_from_overrides(cls: type[_R], reward: Any, example: str) -> _R:
    """``reward`` itself, ``cls()`` (None), or ``cls`` with a mapping's fields.

    The one parser of ``reward=`` for every env's reward dataclass.

    Raises:
        ParamError: an unknown field, a value out of range, or no mapping.
    """
    if reward is None:
        return cls()
    if isinstance(reward, cls):
        return reward
    if not isinstance(reward, Mapping):
        raise ParamTypeError(
            f"reward={reward!r} must be a {cls.__name__} or a mapping of its fields, e.g. {example}"
        )
    names = [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]
    unknown = sorted(set(reward) - set(names))
    if unknown:
        raise ParamError(f"unknown field reward.{unknown[0]!r}; allowed fields: {', '.join(names)}")
    return cls(**reward)


def make_sim_params(
    scenario: str,
    sim: SimParams | dict[str, Any] | None = None,
    variant: str = TRAIN_VARIANT,
) -> SimParams:
    """The simulation parameters of ``scenario``, with optional nested overrides.

    ``variant`` names a situation outside the training distribution
    (:data:`~truck_lanes.sim.params.VARIANTS`, docs/environments.md); its overrides apply
    on top of ``sim``. ``"train"`` is the paper's case.

    Raises:
        ParamError: an unknown scenario, variant or override field, naming the allowed values.
    """
    check_choice("scenario", scenario, SCENARIOS)
    if sim is not None and not isinstance(sim, SimParams | Mapping):
        raise ParamTypeError(
            f"sim={sim!r} must be a SimParams or a mapping of its fields, e.g. {{idm: {{T: 1.2}}}}"
        )
    if not isinstance(variant, str):
        raise ParamTypeError(f"variant={variant!r} must be a string, e.g. {TRAIN_VARIANT!r}")
    if isinstance(sim, SimParams):
        if sim.scenario.kind != scenario:
            raise ParamError(
                f"sim.scenario.kind={sim.scenario.kind!r} does not match scenario={scenario!r}"
            )
        return apply_variant(sim, variant)
    overrides = dict(sim or {})
    base_scenario = {
        "highway": highway_scenario,
        "overtake": overtake_scenario,
        "crossing": crossing_scenario,
    }[scenario]
    sc_overrides = overrides.pop("scenario", {})
    if not isinstance(sc_overrides, Mapping):
        raise ParamTypeError(
            f"sim.scenario={sc_overrides!r} must be a mapping of ScenarioParams fields"
        )
    sc = base_scenario(**sc_overrides)
    return apply_variant(SimParams(scenario=sc).replace(**overrides), variant)


def observation_space() -> spaces.Box:
    """The observation Box, with the bounds each entry can reach (the simulator's layout)."""
    low, high = obs_bounds()
    return spaces.Box(low, high, dtype=np.float32)


class TruckEnv(gym.Env[np.ndarray, np.int64]):
    """A truck-semitrailer deciding lane changes (and speed) among passenger cars.

    ## Description
    Re-implements the traffic cases of Hoel, Wolff & Laine, "Automated Speed and Lane Change
    Decision Making using Deep Reinforcement Learning" (ITSC 2018). The ego is a 16.5 m
    truck-semitrailer (kinematic tractor–semitrailer model, two-point lateral controller);
    the cars follow IDM along position-indexed desired-speed trajectories and keep their
    lanes. ``TruckHighway-v0``: a one-way 3-lane highway with 8 cars. ``TruckOvertake-v0``:
    a two-lane road whose left lane carries oncoming traffic, with one slow car ahead.

    ## Action Space
    ``Discrete(3)`` for ``agent="agent1"``: 0 stay, 1 change left, 2 change right; the speed
    follows IDM (v0 = 25 m/s). ``Discrete(6)`` for ``agent="agent2"``: 0 keep speed,
    1 −2 m/s², 2 −9 m/s², 3 +2 m/s² (held for the 1 s interval, speed clipped to [0, 25] m/s),
    4 change left, 5 change right (both at constant speed). A lane change moves the
    controller's setpoint one lane from the current setpoint, also during a change.

    ## Observation Space
    ``Box(27,)`` of float32 (the layout is the simulator's, ``truck_lanes.sim.OBS_*``):

    | index | meaning | range |
    |---|---|---|
    | 0 | ego speed / 25 m/s | [0, 1] |
    | 1 | a lane exists left of the ego's setpoint lane | {0, 1} |
    | 2 | a lane exists right of the ego's setpoint lane | {0, 1} |
    | 3+3i | Δs_i / Δs_max, centre to centre, ahead positive | [−1, 1] |
    | 4+3i | Δv_i / 33.3 m/s, with the sign of travel (oncoming negative) | [−2, 2] |
    | 5+3i | lane offset from the front-axle lane: −1, −0.5, 0, 0.5, 1 (left positive) | [−1, 1] |

    for vehicles i = 0..7 sorted by |Δs|, nearest first; absent slots are (−1, 0, 0).
    The setpoint lane is the lane the lateral controller steers to, the one that the next
    press acts on. Δs_max is 200 m on the highway and 1,000 m when overtaking
    (``sim.obs_distance``); in the overtaking case the oncoming lane counts as a lane to
    the left. docs/environments.md, "Observation", gives the reasons.

    ## Rewards
    Per decision, the sum of ``info["rewards"]``: ``progress`` Δd/25 m (the distance clipped
    at d_max); ``collision`` −10; ``off_road`` −10; ``near_collision`` −10 when the bumper gap
    to a laterally overlapping vehicle falls under 4.8 m during the interval;
    ``lane_change`` −1 when a lane-change action is chosen.

    ## Starting State
    Highway: ego in the middle lane at 25 m/s; 8 cars at random lanes and positions within
    200 m centred on the ego, at least 25 m apart bumper to bumper within a lane; cars ahead
    get slow trajectories in [16.7, 23.6] m/s, cars behind fast ones in [26.4, 33.3] m/s.
    Overtaking: ego in the right lane at 25 m/s, a slow car 50 m ahead, two slow oncoming
    cars 300–1100 m ahead. States with an unavoidable collision are redrawn.

    ## Episode End
    ``terminated``: a collision (oriented-box overlap with any car) or a lane change off the
    road. ``truncated``: the ego has driven d_max (800 m highway, 1,200 m overtaking; checked
    once per decision), or the time limit ``scenario.max_duration`` passed.

    ## Arguments
    - ``agent``: ``"agent1"`` or ``"agent2"`` (default ``"agent2"``).
    - ``render_mode``: ``None``, ``"rgb_array"`` or ``"human"``.
    - ``sim``: a :class:`~truck_lanes.sim.params.SimParams`, or a dict of nested overrides,
      e.g. ``{"idm": {"T": 1.2}, "scenario": {"n_cars": 6}}``.
    - ``reward``: a :class:`RewardParams` or a dict of its fields.
    - ``variant``: ``"train"`` (default, the paper's case) or a situation outside the
      training distribution: ``"standstill"`` or ``"fast_cars"`` on the highway,
      ``"fast_oncoming"`` or ``"oncoming_platoon"`` when overtaking
      (docs/environments.md, "Situations outside training").

    ## Version History
    The ids stay ``-v0``; the package version tells the env versions apart, and
    ``sim={"obs_lane_flags": "front_axle", "obs_distance": 200}`` gives the 0.1
    observation bit for bit.

    - 0.2 (truck_lanes 0.2.0): s2/s3 from the setpoint lane, not the front-axle lane: in a
      double change or a reversal, 0.1 still showed a lane that the setpoint had already
      taken, and one more press left the road. Δs_max = 1,000 m when overtaking, not 200 m:
      oncoming cars closing at 42-49 m/s came into view 4-5 s before they met the truck,
      while a pass takes about 13 s. An off-road press is simulated through the same
      decision step as the evaluation harness, so it no longer repeats the previous
      decision's near-collision penalty.
    - 0.1 (truck_lanes 0.1.0): initial release.
    """

    # One frame per 1 s decision: 2 fps plays the human window at twice real time.
    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 2}  # noqa: RUF012

    def __init__(
        self,
        scenario: str = "highway",
        agent: str = "agent2",
        render_mode: str | None = None,
        sim: SimParams | dict[str, Any] | None = None,
        reward: RewardParams | dict[str, Any] | None = None,
        variant: str = TRAIN_VARIANT,
    ) -> None:
        check_choice("agent", agent, AGENTS)
        check_choice("render_mode", render_mode, (None, *self.metadata["render_modes"]))
        self.scenario = scenario
        self.agent = agent
        self.render_mode = render_mode
        self.variant = variant
        self.params = make_sim_params(scenario, sim, variant)
        self.reward_params = RewardParams.from_overrides(reward)
        scale = self.reward_params.progress_scale
        self._progress_scale = (
            scale
            if scale is not None
            else self.params.decision_interval * self.params.scenario.ego_max_speed
        )
        self.action_names = ACTION_NAMES[agent]
        self.observation_space = observation_space()
        self.action_space = spaces.Discrete(len(self.action_names))
        self.sim = BatchedSim(self.params, 1)
        self._rows = np.zeros(1, dtype=np.int64)
        self._obs = np.empty((1, OBS_SIZE), dtype=np.float32)
        table = action_table(agent)
        # One preallocated command triple per action keeps step() free of allocations.
        self._commands = [
            (
                table.lateral[a : a + 1].copy(),
                table.accel[a : a + 1].copy(),
                table.use_idm[a : a + 1].copy(),
            )
            for a in range(len(self.action_names))
        ]
        self._needs_reset = True
        self._status: EgoStatus = self.sim.status(0)
        self._renderer: Any = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Draw a new initial state from the env's generator (seeded by ``seed``)."""
        super().reset(seed=seed)
        self.sim.reset(0, self.np_random)
        self._status = self.sim.status(0)
        self._needs_reset = False
        if self.render_mode == "human":
            self.render()
        return self._observe(), self._info(None)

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
                f"Discrete({len(self.action_names)})"
                f" of {self.agent}: allowed "
                + ", ".join(f"{i} ({n})" for i, n in enumerate(self.action_names))
            )
        sim, rows = self.sim, self._rows
        d_max = self.params.scenario.d_max
        # The status after the last step or reset: the sim has not moved since.
        d_before = min(self._status.distance, d_max)
        lateral, accel, use_idm = self._commands[a]
        terminated_a, truncated_a = decide(sim, rows, lateral, accel, use_idm)
        terminated, truncated = bool(terminated_a[0]), bool(truncated_a[0])
        rp = self.reward_params
        ego = self._status = sim.status(0)
        rewards = {
            # Python floats: SB3's DummyVecEnv deep-copies infos every step, and numpy
            # scalars copy far slower.
            "progress": (min(ego.distance, d_max) - d_before) / self._progress_scale,
            "collision": rp.collision if ego.collided else 0.0,
            "off_road": rp.off_road if ego.off_road else 0.0,
            "near_collision": rp.near_collision if ego.near_collision else 0.0,
            "lane_change": rp.lane_change if lateral[0] != 0 else 0.0,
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

    def _observe(self) -> np.ndarray:
        return self.sim.observe(self._rows, self._obs)[0].copy()

    def _info(self, rewards: dict[str, float] | None) -> dict[str, Any]:
        ego = self._status
        t = ego.time
        return {
            "rewards": rewards if rewards is not None else {},
            "distance": ego.distance,
            "mean_speed": ego.distance / t if t > 0 else ego.speed,
            "speed": ego.speed,
            "time": t,
            "collision": ego.collided,
            "off_road": ego.off_road,
            "near_collision": ego.near_collision,
            "lane": ego.lane,
            "setpoint_lane": ego.setpoint_lane,
            "rejections": int(self.sim.rejections[0]),
        }

    def render(self) -> np.ndarray | None:
        """Top-down view: lanes, the truck as two bodies, cars, speed arrows, setpoint lane."""
        if self.render_mode is None:
            gym.logger.warn(
                "render() called without a render_mode; pass render_mode="
                "'rgb_array' or 'human' to gymnasium.make"
            )
            return None
        from truck_lanes.envs.rendering import Renderer  # lazy: pillow, display libraries

        if self._renderer is None:
            self._renderer = Renderer(
                human=self.render_mode == "human", fps=self.metadata["render_fps"]
            )
        frame = self._renderer.draw(self.sim.scene(0))
        if self.render_mode == "human":
            self._renderer.show(frame)
            return None
        return frame

    def close(self) -> None:
        """Close the render window, if any."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class TruckHighwayEnv(TruckEnv):
    """``TruckHighway-v0``: the 3-lane highway case (see :class:`TruckEnv`)."""

    def __init__(
        self,
        agent: str = "agent2",
        render_mode: str | None = None,
        sim: SimParams | dict[str, Any] | None = None,
        reward: RewardParams | dict[str, Any] | None = None,
        variant: str = TRAIN_VARIANT,
    ) -> None:
        super().__init__("highway", agent, render_mode, sim, reward, variant)


class TruckOvertakeEnv(TruckEnv):
    """``TruckOvertake-v0``: overtaking with oncoming traffic (see :class:`TruckEnv`)."""

    def __init__(
        self,
        agent: str = "agent2",
        render_mode: str | None = None,
        sim: SimParams | dict[str, Any] | None = None,
        reward: RewardParams | dict[str, Any] | None = None,
        variant: str = TRAIN_VARIANT,
    ) -> None:
        super().__init__("overtake", agent, render_mode, sim, reward, variant)
