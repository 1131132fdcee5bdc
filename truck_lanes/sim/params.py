"""Parameters of the traffic simulation, as frozen dataclasses with units.

Every value the paper leaves open (a "D" choice of docs/simulator.md) is a field here, never a
literal buried in code. A truck differs from a car only by its :class:`BodyParams` instance.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from truck_lanes.sim.validation import ParamError, ParamTypeError, check_range

T = TypeVar("T")


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float | np.integer | np.floating) and not isinstance(v, bool)


def _check_value(name: str, value: Any, hint: Any) -> None:
    """Raise ParamTypeError unless ``value`` is of the annotated type (finite numbers)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is float:
        if not _is_number(value):
            raise ParamTypeError(f"{name}={value!r} must be a number, not {type(value).__name__}")
        check_range(math.isfinite(value), name, "a finite number", value)
    elif hint is int:
        if not isinstance(value, int | np.integer) or isinstance(value, bool):
            raise ParamTypeError(f"{name}={value!r} must be an integer, not {type(value).__name__}")
    elif hint is str:
        if not isinstance(value, str):
            raise ParamTypeError(f"{name}={value!r} must be a string, not {type(value).__name__}")
    elif origin is tuple:
        if not isinstance(value, tuple | list) or len(value) != len(args):
            raise ParamTypeError(f"{name}={value!r} must be a pair [low, high]")
        for i, (v, h) in enumerate(zip(value, args, strict=True)):
            _check_value(f"{name}[{i}]", v, h)
    elif args and type(None) in args:  # X | None
        if value is not None:
            (inner,) = [a for a in args if a is not type(None)]
            _check_value(name, value, inner)
    elif isinstance(hint, type) and dataclasses.is_dataclass(hint):
        if not isinstance(value, hint):
            raise ParamTypeError(
                f"{name}={value!r} must be a mapping of {hint.__name__} fields, e.g. "
                f"{{{dataclasses.fields(hint)[0].name}: ...}}"
            )


def check_types(obj: Any, where: str) -> None:
    """Check every field of the dataclass ``obj`` against its annotation.

    Raises:
        ParamTypeError: a field of the wrong type, named ``<where>.<field>``.
        ParamError: a float that is not finite.
    """
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        _check_value(f"{where}.{f.name}", getattr(obj, f.name), hints[f.name])


@dataclass(frozen=True)
class IDMParams:
    """Intelligent Driver Model (Treiber et al. 2000), paper Table III."""

    d0: float = 2.0
    """Minimum gap (jam distance) [m]."""
    T: float = 1.6
    """Safe time headway [s]."""
    a: float = 0.7
    """Maximal acceleration [m/s²]."""
    b: float = 1.7
    """Desired (comfortable) deceleration [m/s²]."""
    delta: float = 4.0
    """Acceleration exponent [-]."""
    a_min: float = -9.0
    """Physical braking limit; every acceleration is clipped to it, also for gap ≤ 0 [m/s²]."""

    def __post_init__(self) -> None:
        check_types(self, "idm")
        check_range(self.d0 >= 0, "idm.d0", ">= 0", self.d0)
        check_range(self.T >= 0, "idm.T", ">= 0", self.T)
        check_range(self.a > 0, "idm.a", "> 0", self.a)
        check_range(self.b > 0, "idm.b", "> 0", self.b)
        check_range(self.delta > 0, "idm.delta", "> 0", self.delta)
        check_range(self.a_min < 0, "idm.a_min", "< 0", self.a_min)


@dataclass(frozen=True)
class MOBILParams:
    """MOBIL lane-change model (Kesting et al. 2007), paper Table III."""

    politeness: float = 0.0
    """Politeness factor p [-]."""
    a_th: float = 0.1
    """Changing threshold [m/s²]."""
    b_safe: float = 4.0
    """Maximum safe deceleration imposed on the new follower [m/s²]."""

    def __post_init__(self) -> None:
        check_types(self, "mobil")
        check_range(self.politeness >= 0, "mobil.politeness", ">= 0", self.politeness)
        check_range(self.b_safe > 0, "mobil.b_safe", "> 0", self.b_safe)


@dataclass(frozen=True)
class BodyParams:
    """Geometry of a vehicle: one rigid body, or a tractor plus a semitrailer.

    Longitudinal offsets are measured along the body axis from the reference point of the
    body: the rear axle for a car or tractor, the kingpin for a trailer.
    """

    wheelbase: float
    """Front axle to rear axle [m]."""
    front_overhang: float
    """Front bumper ahead of the front axle [m]."""
    rear_overhang: float
    """Rear bumper behind the rear axle [m]."""
    width: float
    """Body width [m]."""
    trailer_wheelbase: float = 0.0
    """Kingpin to trailer axle; 0 means no trailer [m]."""
    trailer_front: float = 0.0
    """Trailer front ahead of the kingpin [m]."""
    trailer_rear: float = 0.0
    """Trailer rear behind the kingpin [m]."""

    def __post_init__(self) -> None:
        check_types(self, "body")
        for name in ("wheelbase", "width"):
            check_range(getattr(self, name) > 0, f"body.{name}", "> 0", getattr(self, name))
        for name in ("front_overhang", "rear_overhang", "trailer_wheelbase"):
            check_range(getattr(self, name) >= 0, f"body.{name}", ">= 0", getattr(self, name))
        for name in ("trailer_front", "trailer_rear"):
            check_range(getattr(self, name) >= 0, f"body.{name}", ">= 0", getattr(self, name))

    @property
    def has_trailer(self) -> bool:
        """Whether the vehicle tows a semitrailer."""
        return self.trailer_wheelbase > 0.0

    @property
    def length(self) -> float:
        """Bumper-to-bumper length when driving straight [m]."""
        front = self.wheelbase + self.front_overhang
        rear = self.trailer_rear if self.has_trailer else self.rear_overhang
        return front + rear

    @property
    def front_from_rear_axle(self) -> float:
        """Front bumper ahead of the (tractor) rear axle, straight [m]."""
        return self.wheelbase + self.front_overhang

    @property
    def rear_from_rear_axle(self) -> float:
        """Rear bumper behind the (tractor) rear axle, straight [m]; hitch on the rear axle."""
        return self.trailer_rear if self.has_trailer else self.rear_overhang


def truck_body() -> BodyParams:
    """The truck-semitrailer: 16.5 m, hitch on the tractor's rear axle.

    See docs/simulator.md, "Vehicles and geometry".
    """
    return BodyParams(
        wheelbase=3.8,
        front_overhang=1.4,
        rear_overhang=0.8,
        width=2.55,
        trailer_wheelbase=7.7,
        trailer_front=1.6,
        trailer_rear=11.3,
    )


def car_body() -> BodyParams:
    """The passenger car: 4.8 m long, 1.8 m wide (docs/simulator.md, "Vehicles and geometry")."""
    return BodyParams(wheelbase=2.8, front_overhang=1.0, rear_overhang=1.0, width=1.8)


@dataclass(frozen=True)
class LateralParams:
    """Two-point visual steering controller (Salvucci & Gray 2004) of the ego."""

    k_far: float = 0.4
    """Gain on the far-point angle rate [-]."""
    k_near: float = 0.2
    """Gain on the near-point angle rate [-]."""
    k_int_ref: float = 0.5
    """Gain on the near-point angle at ``v_ref`` [1/s]."""
    k_int_exponent: float = -1.0
    """Speed schedule k_I = k_int_ref·(v/v_ref)^exponent [-]."""
    v_ref: float = 20.0
    """Reference speed of the gain schedule [m/s]."""
    v_sched_min: float = 5.0
    """Speed below which the schedule is frozen, so k_I stays finite [m/s]."""
    near_distance: float = 8.0
    """Near point ahead of the front axle [m]."""
    far_time: float = 1.5
    """Far point ahead of the front axle, as a time at the current speed [s]."""
    far_min: float = 15.0
    """Minimum far-point distance [m]."""
    max_steer: float = 0.5
    """Steering-angle limit [rad]."""
    max_steer_rate: float = 0.4
    """Steering-rate limit [rad/s]."""
    done_lateral_error: float = 0.1
    """A lane change is complete once the front-axle lateral error stays below this [m]."""
    done_heading_error: float = 0.01
    """... and the tractor heading stays within this [rad]."""

    def __post_init__(self) -> None:
        check_types(self, "lateral")
        for name in ("k_far", "k_near", "k_int_ref", "far_min"):
            check_range(getattr(self, name) >= 0, f"lateral.{name}", ">= 0", getattr(self, name))
        for name in ("v_ref", "v_sched_min", "done_lateral_error", "done_heading_error"):
            check_range(getattr(self, name) > 0, f"lateral.{name}", "> 0", getattr(self, name))
        check_range(
            -4.0 <= self.k_int_exponent <= 4.0,
            "lateral.k_int_exponent",
            "[-4, 4]",
            self.k_int_exponent,
        )
        check_range(self.near_distance > 0, "lateral.near_distance", "> 0", self.near_distance)
        check_range(self.far_time > 0, "lateral.far_time", "> 0", self.far_time)
        check_range(
            0 < self.max_steer < math.pi / 2, "lateral.max_steer", "(0, π/2)", self.max_steer
        )
        check_range(self.max_steer_rate > 0, "lateral.max_steer_rate", "> 0", self.max_steer_rate)


@dataclass(frozen=True)
class TrafficParams:
    """Speed trajectories of the surrounding cars.

    See docs/simulator.md, "Desired-speed trajectories".
    """

    slow_range: tuple[float, float] = (16.7, 23.6)
    """Desired-speed range of cars that start ahead of the ego [m/s]."""
    fast_range: tuple[float, float] = (26.4, 33.3)
    """Desired-speed range of cars that start behind the ego [m/s]."""
    segment_range: tuple[float, float] = (50.0, 250.0)
    """Length of a constant-speed segment of a trajectory [m]."""
    ramp_length: float = 20.0
    """A step between segments is a linear ramp over this distance [m]."""
    oncoming_speed_range: tuple[float, float] | None = None
    """Desired-speed range of the oncoming cars of the overtaking case [m/s]; None: the
    ``slow_range`` (the paper)."""

    def __post_init__(self) -> None:
        check_types(self, "traffic")
        for name in ("slow_range", "fast_range", "segment_range", "oncoming_speed_range"):
            if getattr(self, name) is None:
                continue
            lo, hi = getattr(self, name)
            check_range(0 <= lo <= hi, f"traffic.{name}", "0 <= low <= high", (lo, hi))
        check_range(
            self.segment_range[0] > 0, "traffic.segment_range", "low > 0", self.segment_range
        )
        check_range(self.ramp_length >= 0, "traffic.ramp_length", ">= 0", self.ramp_length)

    @property
    def oncoming_range(self) -> tuple[float, float]:
        """Desired-speed range of the oncoming cars in use [m/s]."""
        return self.slow_range if self.oncoming_speed_range is None else self.oncoming_speed_range

    @property
    def max_speed(self) -> float:
        """The highest desired speed any car can draw [m/s]."""
        return max(self.slow_range[1], self.fast_range[1], self.oncoming_range[1])


SCENARIO_KINDS = ("highway", "overtake", "crossing")
"""The scenarios the simulator can draw; ``truck_lanes.envs.SCENARIOS`` names them."""


@dataclass(frozen=True)
class ScenarioParams:
    """Initial state and episode end of one scenario (docs/simulator.md, "Scenarios").

    ``kind`` is ``"highway"`` (3 lanes, one direction, 8 cars in a 200 m window) or
    ``"overtake"`` (a right lane plus an oncoming left lane, one slow car ahead, two oncoming).
    ``stopped_gap`` and ``platoon_gap`` are off in the paper's cases; the named situations
    outside the training distribution (:data:`VARIANTS`) turn them on.
    """

    kind: str = "highway"
    """``"highway"``, ``"overtake"`` or ``"crossing"`` (its own parameters:
    :class:`CrossingParams`)."""
    n_lanes: int = 3
    """Number of lanes; lane 0 is the rightmost [-]."""
    lane_width: float = 3.5
    """Lane width [m]."""
    ego_lane: int = 1
    """Start lane of the ego [-]."""
    ego_speed: float = 25.0
    """Initial ego speed [m/s]."""
    ego_max_speed: float = 25.0
    """Maximum ego speed; also the IDM desired speed of the ego [m/s]."""
    n_cars: int = 8
    """Surrounding cars [-]."""
    window: float = 200.0
    """Longitudinal spread of the initial vehicle centres, centred on the ego [m]."""
    min_gap: float = 25.0
    """Minimum initial bumper-to-bumper gap within a lane, ego included [m]."""
    d_max: float = 800.0
    """Episode length: the episode is truncated once the ego has driven this far [m]."""
    max_duration: float = 200.0
    """Time limit: a policy that stops cannot stall an episode forever [s]."""
    lead_gap: float = 50.0
    """Overtaking: ego front bumper to the slow car's rear bumper [m]."""
    oncoming_range: tuple[float, float] = (300.0, 1100.0)
    """Overtaking: distance of the two oncoming cars ahead of the ego [m]."""
    stopped_gap: tuple[float, float] | None = None
    """Highway: the first car stands still in the ego's lane for the whole episode, its rear
    bumper this far ahead of the ego's front bumper [m]; None: no stopped car (the paper)."""
    platoon_gap: tuple[float, float] | None = None
    """Overtaking: the oncoming cars after the first follow it as a platoon, each at a bumper
    gap drawn from this range [m]; None: each oncoming car is drawn in ``oncoming_range``,
    at least ``min_gap`` apart (the paper)."""
    reject_decel: float = 9.0
    """Rejection rule: braking available to a follower to match its leader's speed [m/s²]."""
    max_rejections: int = 1000
    """Give up (ValueError) after this many consecutive redraws [-]."""

    def __post_init__(self) -> None:
        check_types(self, "scenario")
        check_range(
            self.kind in SCENARIO_KINDS,
            "scenario.kind",
            " | ".join(repr(k) for k in SCENARIO_KINDS),
            self.kind,
        )
        check_range(1 <= self.n_lanes <= 8, "scenario.n_lanes", "1..8", self.n_lanes)
        for name in ("lane_width", "window", "reject_decel", "ego_max_speed"):
            check_range(getattr(self, name) > 0, f"scenario.{name}", "> 0", getattr(self, name))
        for name in ("min_gap", "lead_gap"):
            check_range(getattr(self, name) >= 0, f"scenario.{name}", ">= 0", getattr(self, name))
        lo, hi = self.oncoming_range
        check_range(0 <= lo <= hi, "scenario.oncoming_range", "0 <= low <= high", (lo, hi))
        check_range(
            self.max_rejections >= 1, "scenario.max_rejections", ">= 1", self.max_rejections
        )
        check_range(
            0 <= self.ego_lane < self.n_lanes,
            "scenario.ego_lane",
            f"0..{self.n_lanes - 1}",
            self.ego_lane,
        )
        check_range(
            1 <= self.n_cars <= 8,
            "scenario.n_cars",
            "1..8 (the observation has 8 slots)",
            self.n_cars,
        )
        check_range(self.d_max > 0, "scenario.d_max", "> 0", self.d_max)
        check_range(self.max_duration > 0, "scenario.max_duration", "> 0", self.max_duration)
        check_range(
            0 < self.ego_speed <= self.ego_max_speed,
            "scenario.ego_speed",
            f"(0, ego_max_speed={self.ego_max_speed}]",
            self.ego_speed,
        )
        for name in ("stopped_gap", "platoon_gap"):
            if getattr(self, name) is not None:
                lo, hi = getattr(self, name)
                check_range(0 <= lo <= hi, f"scenario.{name}", "0 <= low <= high", (lo, hi))
        if self.kind == "overtake":
            check_range(self.n_lanes == 2, "scenario.n_lanes", "2 for 'overtake'", self.n_lanes)
            # One slow car ahead, the rest oncoming: the paper's 3, or a platoon of more.
            allowed = "3 for 'overtake'" if self.platoon_gap is None else "3..8 with a platoon"
            check_range(
                self.n_cars == 3 or (self.platoon_gap is not None and 3 <= self.n_cars <= 8),
                "scenario.n_cars",
                allowed,
                self.n_cars,
            )
        else:
            check_range(
                self.platoon_gap is None,
                "scenario.platoon_gap",
                f"None for {self.kind!r} (platoons are oncoming traffic)",
                self.platoon_gap,
            )
        if self.kind != "highway":
            check_range(
                self.stopped_gap is None,
                "scenario.stopped_gap",
                f"None for {self.kind!r} (a stopped car is a highway situation)",
                self.stopped_gap,
            )
        if self.kind == "crossing":
            check_range(self.n_lanes == 1, "scenario.n_lanes", "1 for 'crossing'", self.n_lanes)


def highway_scenario(**overrides: Any) -> ScenarioParams:
    """The paper's highway case (TruckHighway-v0)."""
    return _replace(ScenarioParams(), overrides, "scenario")


def overtake_scenario(**overrides: Any) -> ScenarioParams:
    """The paper's overtaking case (TruckOvertake-v0); d_max = 1,200 m.

    See docs/simulator.md, "Scenarios".
    """
    base = ScenarioParams(
        kind="overtake", n_lanes=2, ego_lane=0, n_cars=3, d_max=1200.0, max_duration=300.0
    )
    return _replace(base, overrides, "scenario")


def crossing_scenario(**overrides: Any) -> ScenarioParams:
    """The unsignalled crossing (TruckCrossing-v0): one lane, 8 priority-road cars.

    The truck's road is 15 m/s at most; its start and the priority road are
    :class:`CrossingParams` (docs/environments.md, "TruckCrossing-v0"). ``d_max``, ``window``,
    ``min_gap`` and the overtaking fields are not read: the episode ends at the route's end,
    which depends on the drawn start (``CrossingSim.route``).
    """
    base = ScenarioParams(
        kind="crossing",
        n_lanes=1,
        ego_lane=0,
        n_cars=8,
        ego_speed=15.0,
        ego_max_speed=15.0,
        d_max=300.0,
        max_duration=200.0,
    )
    return _replace(base, overrides, "scenario")


@dataclass(frozen=True)
class CrossingParams:
    """The unsignalled crossing: geometry, the truck's start and the priority road's traffic.

    The truck drives along x on its own one-lane road (centre y = 0); the priority road runs
    along y with one lane per direction, centred on x = 0. docs/environments.md,
    "TruckCrossing-v0", gives the reason for each value.
    """

    stop_setback: float = 2.0
    """Stop line before the priority road's edge [m]."""
    start_range: tuple[float, float] = (100.0, 200.0)
    """Truck front bumper to the stop line at the start [m]."""
    start_speed_range: tuple[float, float] = (5.0, 15.0)
    """Initial truck speed [m/s]."""
    clear_distance: float = 50.0
    """The episode is truncated once the trailer's rear is this far past the priority
    road's far edge [m]."""
    car_speed_range: tuple[float, float] = (11.1, 16.7)
    """Desired speeds of the priority-road cars' trajectories (40-60 km/h) [m/s]."""
    flow_range: tuple[float, float] = (200.0, 900.0)
    """Flow per direction, drawn once per episode and direction [veh/h]."""
    min_headway: float = 2.0
    """Least time headway between successive arrivals in one direction [s]."""
    first_arrival: tuple[float, float] = (0.0, 20.0)
    """Arrival at the conflict point of each direction's first car, from the start [s]."""

    def __post_init__(self) -> None:
        check_types(self, "crossing")
        for name in ("start_range", "start_speed_range", "car_speed_range", "flow_range"):
            lo, hi = getattr(self, name)
            check_range(0 < lo <= hi, f"crossing.{name}", "0 < low <= high", (lo, hi))
        lo, hi = self.first_arrival
        check_range(0 <= lo <= hi, "crossing.first_arrival", "0 <= low <= high", (lo, hi))
        for name in ("stop_setback", "clear_distance", "min_headway"):
            check_range(getattr(self, name) >= 0, f"crossing.{name}", ">= 0", getattr(self, name))


OBS_DISTANCE = {"highway": 200.0, "overtake": 1000.0, "crossing": 250.0}
"""Default Δs_max per scenario kind [m] (envs 0.2). A pass of a slow car takes about 13 s
while the oncoming cars close at 42-49 m/s, so overtaking needs about 600 m of sight. At the
crossing 250 m covers the truck's farthest start and 15 s of a priority car's approach."""

OBS_LANE_FLAGS = ("setpoint", "front_axle")
"""Allowed ``SimParams.obs_lane_flags``: envs 0.2 default first, then the 0.1 behaviour."""


@dataclass(frozen=True)
class SimParams:
    """Everything the simulator needs, one frozen tree."""

    scenario: ScenarioParams = field(default_factory=ScenarioParams)
    idm: IDMParams = field(default_factory=IDMParams)
    mobil: MOBILParams = field(default_factory=MOBILParams)
    lateral: LateralParams = field(default_factory=LateralParams)
    traffic: TrafficParams = field(default_factory=TrafficParams)
    truck: BodyParams = field(default_factory=truck_body)
    car: BodyParams = field(default_factory=car_body)
    crossing: CrossingParams = field(default_factory=CrossingParams)
    """The crossing's own parameters; read only when ``scenario.kind == "crossing"``."""
    dt: float = 0.1
    """Integration step [s]: 0.1 s or finer (docs/simulator.md, "Kinematics")."""
    decision_interval: float = 1.0
    """Agent decision interval Δt [s] (paper)."""
    near_distance: float = 4.8
    """Near-collision threshold: bumper-to-bumper gap to a laterally overlapping vehicle [m]."""
    obs_distance: float | None = None
    """Δs_max of the observation [m]; None = the scenario's default, :data:`OBS_DISTANCE`
    (200 m on the highway, 1,000 m when overtaking, since envs 0.2; 0.1 used 200 m for both).
    See docs/environments.md, "Observation"."""
    obs_speed: float = 33.3
    """v_max normalising Δv in the observation [m/s]."""
    obs_lane_flags: str = "setpoint"
    """The lane whose neighbours s2/s3 report: ``"setpoint"`` (the lane the controller steers
    to, which the next press acts on; envs 0.2) or ``"front_axle"`` (the lane that holds the
    front-axle centre; envs 0.1). See docs/environments.md, "Observation"."""

    def __post_init__(self) -> None:
        check_types(self, "sim")
        check_range(0 < self.dt <= 0.1, "sim.dt", "(0, 0.1]", self.dt)
        check_range(
            0 < self.decision_interval <= 10.0,
            "sim.decision_interval",
            "(0, 10] s",
            self.decision_interval,
        )
        check_range(self.near_distance >= 0, "sim.near_distance", ">= 0", self.near_distance)
        # Δv / obs_speed must stay in the observation Box's [-2, 2]: the largest speed
        # difference is a car against a stopped ego, or an oncoming car against the ego.
        sc, tr = self.scenario, self.traffic
        car_max = tr.max_speed
        spread = (
            car_max + sc.ego_max_speed if sc.kind == "overtake" else max(car_max, sc.ego_max_speed)
        )
        check_range(
            self.obs_speed >= spread / 2,
            "sim.obs_speed",
            f">= {spread / 2:g} m/s (half the largest speed difference, so that Δv/obs_speed "
            "stays in [-2, 2])",
            self.obs_speed,
        )
        check_range(
            self.obs_distance is None or self.obs_distance > 0,
            "sim.obs_distance",
            "> 0 or None (the scenario's default)",
            self.obs_distance,
        )
        check_range(
            self.obs_lane_flags in OBS_LANE_FLAGS,
            "sim.obs_lane_flags",
            " | ".join(repr(f) for f in OBS_LANE_FLAGS),
            self.obs_lane_flags,
        )
        if sc.kind == "crossing":
            check_range(
                self.crossing.start_speed_range[1] <= sc.ego_max_speed,
                "crossing.start_speed_range",
                f"high <= scenario.ego_max_speed={sc.ego_max_speed}",
                self.crossing.start_speed_range,
            )
        n = self.decision_interval / self.dt
        check_range(
            abs(n - round(n)) < 1e-9,
            "sim.decision_interval",
            "a multiple of dt",
            self.decision_interval,
        )

    @property
    def obs_range(self) -> float:
        """Δs_max in use: ``obs_distance``, or the scenario's default when that is None [m]."""
        if self.obs_distance is not None:
            return self.obs_distance
        return OBS_DISTANCE[self.scenario.kind]

    @property
    def substeps(self) -> int:
        """Integration steps per decision [-]."""
        return round(self.decision_interval / self.dt)

    def replace(self, **overrides: Any) -> SimParams:
        """Return a copy with nested overrides, e.g. ``replace(idm={"T": 1.2})``.

        Raises:
            ValueError: an unknown field, naming it and the allowed fields.
        """
        kwargs: dict[str, Any] = {}
        for key, value in overrides.items():
            _known(self, key, "sim")
            current = getattr(self, key)
            if dataclasses.is_dataclass(current) and isinstance(value, Mapping):
                kwargs[key] = _replace(current, dict(value), key)
            elif dataclasses.is_dataclass(current) and not isinstance(value, type(current)):
                raise ParamTypeError(
                    f"sim.{key}={value!r} must be a mapping of {type(current).__name__} "
                    f"fields, e.g. {{{dataclasses.fields(current)[0].name}: ...}}"
                )
            else:
                kwargs[key] = value
        return dataclasses.replace(self, **kwargs)


def _known(obj: Any, key: str, where: str) -> None:
    names = [f.name for f in dataclasses.fields(obj)]
    if key not in names:
        raise ParamError(f"unknown field {where}.{key!r}; allowed fields: {', '.join(names)}")


def _replace(obj: T, overrides: Any, where: str) -> T:
    if not isinstance(overrides, Mapping):
        raise ParamTypeError(
            f"{where}={overrides!r} must be a mapping of {type(obj).__name__} fields"
        )
    for key in overrides:
        _known(obj, key, where)
    fixed = {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}
    return dataclasses.replace(obj, **fixed)  # type: ignore[type-var]


TRAIN_VARIANT = "train"
"""The name of the training distribution itself: the paper's cases, no override."""


@dataclass(frozen=True)
class Variant:
    """A named situation outside the training distribution of one case.

    It is data: overrides of :class:`SimParams` (as for :meth:`SimParams.replace`) that turn
    on parameters of the scenario generator which the paper's cases leave off, or widen its
    ranges past those of training. See docs/environments.md, "Situations outside training".
    """

    name: str
    kind: str
    """The case it belongs to, a :data:`SCENARIO_KINDS` entry."""
    summary: str
    """One line: what the situation is."""
    overrides: Mapping[str, Mapping[str, Any]]
    """Nested SimParams overrides, applied on top of the env's own parameters."""


VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant(
            "standstill",
            "highway",
            "a stopped car in the truck's lane, 150-400 m ahead (bumper to bumper) at the start",
            {"scenario": {"stopped_gap": (150.0, 400.0)}},
        ),
        Variant(
            "fast_cars",
            "highway",
            "cars from behind at 33.3-49.95 m/s: above the training maximum, up to 1.5x it",
            # The rejection rule assumes that the leader keeps its speed: with 9 m/s², a car
            # closing at up to 25 m/s hit the truck braking for its own leader within 3 s in
            # 19 of the 1,000 evaluation starts, which no policy can avoid; 4.5 m/s² leaves
            # time to act (0 such starts).
            {"traffic": {"fast_range": (33.3, 1.5 * 33.3)}, "scenario": {"reject_decel": 4.5}},
        ),
        Variant(
            "fast_oncoming",
            "overtake",
            "oncoming cars at 27.8-36.1 m/s (100-130 km/h), above any car of training (23.6)",
            {"traffic": {"oncoming_speed_range": (27.8, 36.1)}},
        ),
        Variant(
            "oncoming_platoon",
            "overtake",
            "five oncoming cars in a platoon, 15-40 m apart, instead of two far apart",
            {"scenario": {"n_cars": 6, "platoon_gap": (15.0, 40.0)}},
        ),
    )
}
"""The situations outside training, by name (docs/environments.md)."""


def variant_names(kind: str) -> tuple[str, ...]:
    """The variants of a case, :data:`TRAIN_VARIANT` first."""
    return (TRAIN_VARIANT, *(v.name for v in VARIANTS.values() if v.kind == kind))


def apply_variant(params: SimParams, variant: str) -> SimParams:
    """``params`` with the overrides of the named variant (``"train"``: unchanged).

    Raises:
        ParamError: a name that is no variant of ``params.scenario.kind``, naming the allowed.
    """
    kind = params.scenario.kind
    allowed = variant_names(kind)
    if variant not in allowed:
        raise ParamError(
            f"variant={variant!r} is not allowed for the {kind} case: choose one of "
            f"{', '.join(allowed)}"
        )
    if variant == TRAIN_VARIANT:
        return params
    return params.replace(**VARIANTS[variant].overrides)
