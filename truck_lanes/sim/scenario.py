"""Initial states of the highway and overtaking cases, with the rejection rule.

See docs/simulator.md, "Scenarios".

Every random number of an episode comes from the one generator passed in, so an episode is
fully defined by the seed of that generator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from truck_lanes.sim.params import SimParams, TrafficParams
from truck_lanes.sim.trajectory import draw_trajectory
from truck_lanes.sim.validation import ParamError


@dataclass(frozen=True)
class Scenario:
    """An initial state. Positions are vehicle centres; lanes are 0 = rightmost."""

    ego_x: float
    """Ego centre [m]."""
    ego_lane: int
    ego_speed: float
    """[m/s]"""
    car_x: np.ndarray
    """Car centres [m]."""
    car_lane: np.ndarray
    car_dir: np.ndarray
    """+1 with the ego, -1 oncoming."""
    car_speed: np.ndarray
    """Initial speeds, the trajectory's value at the start [m/s]."""
    traj_starts: np.ndarray
    """``(n_cars, K)``: travel position where each trajectory segment starts [m]."""
    traj_speeds: np.ndarray
    """``(n_cars, K)``: desired speed of each segment [m/s]."""
    rejections: int = 0
    """Initial states redrawn by the rejection rule before this one."""


def _bumper_gap(x1: float, x2: float, len1: float, len2: float) -> float:
    return abs(x1 - x2) - 0.5 * (len1 + len2)


def unavoidable(sc: Scenario, params: SimParams) -> bool:
    """Rejection rule: a faster same-lane follower cannot match its leader.

    See docs/simulator.md, "Scenarios".

    ``gap < (v_f − v_l)² / (2·9) + d0`` for any same-lane, same-direction pair, ego included.
    """
    car_len, truck_len = params.car.length, params.truck.length
    x = np.concatenate(([sc.ego_x], sc.car_x))
    lane = np.concatenate(([sc.ego_lane], sc.car_lane))
    d = np.concatenate(([1.0], sc.car_dir))
    v = np.concatenate(([sc.ego_speed], sc.car_speed))
    length = np.full(len(x), car_len)
    length[0] = truck_len
    decel, d0 = params.scenario.reject_decel, params.idm.d0
    for i in range(len(x)):
        for k in range(len(x)):
            if i == k or lane[i] != lane[k] or d[i] != d[k]:
                continue
            # i follows k if k is ahead of i in their direction of travel.
            if (x[k] - x[i]) * d[i] <= 0 or v[i] <= v[k]:
                continue
            gap = _bumper_gap(x[i], x[k], length[i], length[k])
            if gap < (v[i] - v[k]) ** 2 / (2 * decel) + d0:
                return True
    return False


def _standing(traffic: TrafficParams, start: float, k: int) -> tuple[np.ndarray, np.ndarray]:
    """A trajectory of desired speed 0 everywhere: the car stands, whatever comes."""
    starts = start + traffic.segment_range[1] * np.arange(k, dtype=float)
    return starts, np.zeros(k)


def _highway(rng: np.random.Generator, params: SimParams, k: int) -> Scenario:
    sc, tr = params.scenario, params.traffic
    car_len, truck_len = params.car.length, params.truck.length
    half = 0.5 * sc.window
    fixed_x: list[float] = []
    if sc.stopped_gap is not None:
        # Beyond the window (its cars start within ±window/2), so it never crowds them.
        gap = float(rng.uniform(*sc.stopped_gap))
        fixed_x.append(0.5 * truck_len + gap + 0.5 * car_len)
    xs: list[float] = list(fixed_x)
    lanes: list[int] = [sc.ego_lane] * len(fixed_x)
    # Rejection sampling of positions; a full restart if the window runs out of room.
    while len(xs) < sc.n_cars:
        for _ in range(1000):
            lane = int(rng.integers(0, sc.n_lanes))
            x = float(rng.uniform(-half, half))
            ok = lane != sc.ego_lane or _bumper_gap(x, 0.0, car_len, truck_len) >= sc.min_gap
            ok = ok and all(
                _bumper_gap(x, xo, car_len, car_len) >= sc.min_gap
                for xo, lo in zip(xs, lanes, strict=True)
                if lo == lane
            )
            if ok:
                xs.append(x)
                lanes.append(lane)
                break
        else:
            xs[len(fixed_x) :] = []
            lanes[len(fixed_x) :] = []
    car_x = np.array(xs)
    starts = np.empty((sc.n_cars, k))
    speeds = np.empty((sc.n_cars, k))
    for j in range(sc.n_cars):
        if j < len(fixed_x):
            starts[j], speeds[j] = _standing(tr, car_x[j], k)
            continue
        rng_range = tr.slow_range if car_x[j] > 0.0 else tr.fast_range
        starts[j], speeds[j] = draw_trajectory(rng, tr, rng_range, car_x[j], k)
    return Scenario(
        ego_x=0.0,
        ego_lane=sc.ego_lane,
        ego_speed=sc.ego_speed,
        car_x=car_x,
        car_lane=np.array(lanes, dtype=np.int64),
        car_dir=np.ones(sc.n_cars),
        car_speed=speeds[:, 0].copy(),
        traj_starts=starts,
        traj_speeds=speeds,
    )


def _overtake(rng: np.random.Generator, params: SimParams, k: int) -> Scenario:
    sc, tr = params.scenario, params.traffic
    car_len, truck_len = params.car.length, params.truck.length
    ego_front = 0.5 * truck_len
    lead_x = ego_front + sc.lead_gap + 0.5 * car_len
    # Oncoming distances: ego front bumper to the oncoming car's front bumper.
    lo, hi = sc.oncoming_range
    n_on = sc.n_cars - 1
    if sc.platoon_gap is None:
        while True:
            d1, d2 = rng.uniform(lo, hi, size=2)
            if abs(d1 - d2) - car_len >= sc.min_gap:
                break
        dist = np.array([d1, d2])
    else:
        # The head in the paper's range; each follower one car length plus a gap behind it.
        gaps = rng.uniform(sc.platoon_gap[0], sc.platoon_gap[1], size=n_on - 1)
        dist = rng.uniform(lo, hi) + np.concatenate(([0.0], np.cumsum(gaps + car_len)))
    on_x = ego_front + dist + 0.5 * car_len
    car_x = np.concatenate(([lead_x], on_x))
    car_dir = np.concatenate(([1.0], -np.ones(n_on)))
    oncoming_lane = sc.n_lanes - 1
    lanes = np.array([sc.ego_lane] + [oncoming_lane] * n_on, dtype=np.int64)
    starts = np.empty((sc.n_cars, k))
    speeds = np.empty((sc.n_cars, k))
    for j in range(sc.n_cars):
        speed_range = tr.slow_range if car_dir[j] > 0 else tr.oncoming_range
        starts[j], speeds[j] = draw_trajectory(rng, tr, speed_range, car_dir[j] * car_x[j], k)
    return Scenario(
        ego_x=0.0,
        ego_lane=sc.ego_lane,
        ego_speed=sc.ego_speed,
        car_x=car_x,
        car_lane=lanes,
        car_dir=car_dir,
        car_speed=speeds[:, 0].copy(),
        traj_starts=starts,
        traj_speeds=speeds,
    )


def generate(rng: np.random.Generator, params: SimParams, n_segments: int) -> Scenario:
    """Draw an initial state, redrawing those that start with an unavoidable collision.

    Raises:
        ParamError: more than ``scenario.max_rejections`` redraws in a row.
    """
    draw = _highway if params.scenario.kind == "highway" else _overtake
    for rejections in range(params.scenario.max_rejections + 1):
        sc = draw(rng, params, n_segments)
        if not unavoidable(sc, params):
            return Scenario(**{**sc.__dict__, "rejections": rejections})
    raise ParamError(
        f"scenario.max_rejections={params.scenario.max_rejections} exceeded: every initial "
        "state drawn starts with an unavoidable collision; check the scenario parameters"
    )
