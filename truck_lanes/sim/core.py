"""The batched simulation core: one compiled kernel advances many episodes at once.

A single gymnasium env is a batch of one; the evaluation harness runs a thousand episodes in
one batch. Both go through the same kernels, so an episode is the same wherever it runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit

from truck_lanes.sim._jit_cache import ensure_fresh_cache
from truck_lanes.sim.geometry import boxes_overlap
from truck_lanes.sim.kinematics import bicycle_step, semitrailer_step
from truck_lanes.sim.lateral import integral_gain, two_point_steer_rate
from truck_lanes.sim.layout import (
    E_ACMD,
    E_COLL,
    E_COLL_WITH,
    E_COLS,
    E_DIST,
    E_DONE,
    E_IDM,
    E_LANE,
    E_LC,
    E_NEAR,
    E_NEAR_COUNT,
    E_OFF,
    E_PSI2,
    E_SET,
    E_STEER,
    E_TIME,
    E_X0,
    O_DS,
    O_DV,
    O_LEFT,
    O_OFFSET,
    O_RIGHT,
    O_SPEED,
    OBS_SIZE,
    OBS_VEHICLES,
    P_AMIN,
    P_CAR_HL,
    P_CAR_HW,
    P_DMAX,
    P_DONE_HEAD,
    P_DONE_LAT,
    P_DT,
    P_FAR_MIN,
    P_FAR_T,
    P_KF,
    P_KI,
    P_KI_EXP,
    P_KI_VMIN,
    P_KI_VREF,
    P_KN,
    P_L1,
    P_L2,
    P_LANE_W,
    P_MAX_RATE,
    P_MAX_STEER,
    P_NEAR_COLL,
    P_NEAR_PT,
    P_NLANES,
    P_NSUB,
    P_OBS_DS,
    P_OBS_DV,
    P_OBS_SETPOINT,
    P_RAMP,
    P_TIME_LIMIT,
    P_VMAX,
    V_ACC,
    V_ACTIVE,
    V_COLS,
    V_DIR,
    V_LANE,
    V_PSI,
    V_PTR,
    V_V,
    V_V0,
    V_X,
    V_Y,
    ego_extent,
    front_axle,
    lane_of,
    obs_slot,
    pack_params,
    tractor_box,
    trailer_box,
)
from truck_lanes.sim.leaders import car_idm, car_leader, ego_idm
from truck_lanes.sim.mobil import mobil_decide
from truck_lanes.sim.params import SimParams
from truck_lanes.sim.scenario import Scenario, generate
from truck_lanes.sim.trajectory import n_segments, trajectory_speed
from truck_lanes.sim.validation import check_range


@njit(cache=True, inline="always")
def _accelerations(
    veh: np.ndarray,
    ego: np.ndarray,
    starts: np.ndarray,
    speeds: np.ndarray,
    b: int,
    p: np.ndarray,
    acc: np.ndarray,
) -> None:
    """Phase 1: the acceleration of every vehicle of row ``b`` into ``acc``, one snapshot."""
    rear, front, lo, hi = ego_extent(veh, ego, b, p)
    for j in range(1, veh.shape[1]):
        if veh[b, j, V_ACTIVE] == 0.0:
            continue
        d = veh[b, j, V_DIR]
        v0, ptr = trajectory_speed(
            starts[b, j], speeds[b, j], d * veh[b, j, V_X], int(veh[b, j, V_PTR]), p[P_RAMP]
        )
        veh[b, j, V_PTR] = ptr
        veh[b, j, V_V0] = v0
        found, gap, v_l = car_leader(veh, b, j, rear, front, lo, hi, p)
        v = veh[b, j, V_V]
        acc[j] = car_idm(v, v0, gap, v - v_l, found, p)
    if ego[b, E_IDM] != 0.0:
        acc[0] = ego_idm(veh, ego, b, rear, front, lo, hi, p)
    else:
        acc[0] = max(ego[b, E_ACMD], p[P_AMIN])


@njit(cache=True, inline="always")
def _steer(veh: np.ndarray, ego: np.ndarray, b: int, p: np.ndarray) -> float:
    """Phase 2: the ego's lateral control on the pre-step state; returns the new steer angle."""
    v_e = veh[b, 0, V_V]
    psi1 = veh[b, 0, V_PSI]
    steer = ego[b, E_STEER]
    _, yf = front_axle(veh, b, p)
    y_set = ego[b, E_SET] * p[P_LANE_W]
    k_int = integral_gain(v_e, p[P_KI], p[P_KI_EXP], p[P_KI_VREF], p[P_KI_VMIN])
    far = max(p[P_FAR_MIN], p[P_FAR_T] * v_e)
    rate = two_point_steer_rate(
        yf, psi1, v_e, steer, y_set, p[P_L1], p[P_KF], p[P_KN], k_int, p[P_NEAR_PT], far
    )
    rate = min(max(rate, -p[P_MAX_RATE]), p[P_MAX_RATE])
    steer = min(max(steer + rate * p[P_DT], -p[P_MAX_STEER]), p[P_MAX_STEER])
    ego[b, E_STEER] = steer
    return steer


@njit(cache=True, inline="always")
def _integrate(
    veh: np.ndarray, ego: np.ndarray, b: int, acc: np.ndarray, steer: float, p: np.ndarray
) -> None:
    """Phase 3: speeds first (clipped), then positions with the mean speed."""
    dt = p[P_DT]
    for j in range(veh.shape[1]):
        if veh[b, j, V_ACTIVE] == 0.0:
            continue
        v = veh[b, j, V_V]
        v_new = max(v + acc[j] * dt, 0.0)
        if j == 0:
            v_new = min(v_new, p[P_VMAX])
        veh[b, j, V_ACC] = (v_new - v) / dt
        veh[b, j, V_V] = v_new
        v_mid = 0.5 * (v + v_new)
        if j == 0:
            x, y, p1, p2 = semitrailer_step(
                veh[b, 0, V_X],
                veh[b, 0, V_Y],
                veh[b, 0, V_PSI],
                ego[b, E_PSI2],
                v_mid,
                steer,
                p[P_L1],
                p[P_L2],
                dt,
            )
            veh[b, 0, V_X], veh[b, 0, V_Y], veh[b, 0, V_PSI] = x, y, p1
            ego[b, E_PSI2] = p2
        else:
            # Cars keep their lanes: a bicycle with zero steering.
            x, y, _ = bicycle_step(
                veh[b, j, V_X], veh[b, j, V_Y], veh[b, j, V_PSI], v_mid, 0.0, 1.0, dt
            )
            veh[b, j, V_X], veh[b, j, V_Y] = x, y
    ego[b, E_TIME] += dt
    ego[b, E_DIST] = veh[b, 0, V_X] - ego[b, E_X0]


@njit(cache=True, inline="always")
def _lane_change_progress(veh: np.ndarray, ego: np.ndarray, b: int, p: np.ndarray) -> None:
    """Phase 4: the front-axle lane, and whether a lane change is complete.

    Complete once the front axle is within ``done_lateral_error`` of the setpoint lane's
    centre and the tractor heading within ``done_heading_error`` (docs/simulator.md,
    "Lateral control").
    """
    _, yf = front_axle(veh, b, p)
    ego[b, E_LANE] = lane_of(yf, p)
    if ego[b, E_LC] != 0.0:
        y_set = ego[b, E_SET] * p[P_LANE_W]
        if abs(yf - y_set) < p[P_DONE_LAT] and abs(veh[b, 0, V_PSI]) < p[P_DONE_HEAD]:
            ego[b, E_LC] = 0.0


@njit(cache=True, inline="always")
def _contacts(veh: np.ndarray, ego: np.ndarray, b: int, p: np.ndarray) -> None:
    """Phase 5: collisions (oriented boxes, which end the episode) and near collisions.

    A near collision is a bumper gap under ``near_distance`` to a vehicle that overlaps the
    ego laterally.
    """
    rear, front, lo, hi = ego_extent(veh, ego, b, p)
    tx, ty, tpsi, thl, thw = tractor_box(veh, b, p)
    lx, ly, lpsi, lhl, lhw = trailer_box(veh, ego, b, p)
    centre = 0.5 * (rear + front)
    hl, hw = p[P_CAR_HL], p[P_CAR_HW]
    reach = 0.5 * (front - rear) + hl + 1.0
    for j in range(1, veh.shape[1]):
        if veh[b, j, V_ACTIVE] == 0.0:
            continue
        xj, yj = veh[b, j, V_X], veh[b, j, V_Y]
        if abs(xj - centre) > reach + p[P_NEAR_COLL]:
            continue
        if hi > yj - hw and lo < yj + hw:
            gap = (xj - hl - front) if xj > centre else (rear - xj - hl)
            if gap < p[P_NEAR_COLL]:
                ego[b, E_NEAR] = 1.0
        if abs(xj - centre) > reach:
            continue
        if boxes_overlap(tx, ty, tpsi, thl, thw, xj, yj, 0.0, hl, hw) or boxes_overlap(
            lx, ly, lpsi, lhl, lhw, xj, yj, 0.0, hl, hw
        ):
            ego[b, E_COLL] = 1.0
            ego[b, E_COLL_WITH] = j
            ego[b, E_DONE] = 1.0
            return


@njit(cache=True)
def advance(
    veh: np.ndarray,
    ego: np.ndarray,
    starts: np.ndarray,
    speeds: np.ndarray,
    rows: np.ndarray,
    p: np.ndarray,
) -> None:
    """Advance the given rows by one decision interval (``P_NSUB`` integration steps).

    The ego's commands (setpoint lane, IDM or fixed acceleration) must already be written
    into ``ego``. Writes collision, near-collision and lane-change flags back into ``ego``.
    Each integration step runs the five phases in order; a collision ends the row's interval.
    The phases are inlined into this kernel (numba's ``inline="always"``): as separate calls,
    passing the state arrays costs a reference count per array and call, which made an
    overtaking evaluation about a third slower.
    """
    nsub = int(p[P_NSUB])
    acc = np.empty(veh.shape[1])
    for r in range(rows.shape[0]):
        b = rows[r]
        ego[b, E_NEAR] = 0.0
        for _ in range(nsub):
            if ego[b, E_DONE] != 0.0:
                break
            _accelerations(veh, ego, starts, speeds, b, p, acc)
            steer = _steer(veh, ego, b, p)
            _integrate(veh, ego, b, acc, steer, p)
            _lane_change_progress(veh, ego, b, p)
            _contacts(veh, ego, b, p)
        ego[b, E_NEAR_COUNT] += ego[b, E_NEAR]


@njit(cache=True)
def command(
    ego: np.ndarray,
    rows: np.ndarray,
    lateral: np.ndarray,
    accel: np.ndarray,
    use_idm: np.ndarray,
    p: np.ndarray,
) -> None:
    """Apply one decision per row: setpoint change (±1, 0), and IDM or a fixed acceleration.

    A setpoint outside the road ends the episode at once as off-road (docs/simulator.md,
    "Episode semantics").
    """
    n_lanes = int(p[P_NLANES])
    for r in range(rows.shape[0]):
        b = rows[r]
        if lateral[r] != 0:
            target = int(ego[b, E_SET]) + int(lateral[r])
            if target < 0 or target >= n_lanes:
                ego[b, E_OFF] = 1.0
                ego[b, E_DONE] = 1.0
                continue
            ego[b, E_SET] = target
            ego[b, E_LC] = 1.0
        ego[b, E_IDM] = 1.0 if use_idm[r] else 0.0
        ego[b, E_ACMD] = accel[r]


@njit(cache=True)
def episode_end(
    ego: np.ndarray, rows: np.ndarray, p: np.ndarray, terminated: np.ndarray, truncated: np.ndarray
) -> None:
    """Write each row's ``terminated`` and ``truncated`` flags (see ``BatchedSim.episode_end``).

    A kernel, not numpy on ``ego[rows]``: for the env's single row, the array operations of
    the numpy form cost 31–44 µs, against 95–155 µs for a whole env step (docs/simulator.md).
    """
    d_max, time_limit = p[P_DMAX], p[P_TIME_LIMIT]
    for r in range(rows.shape[0]):
        b = rows[r]
        term = ego[b, E_COLL] != 0.0 or ego[b, E_OFF] != 0.0
        terminated[r] = term
        truncated[r] = not term and (ego[b, E_DIST] >= d_max or ego[b, E_TIME] >= time_limit)


@njit(cache=True)
def observe(
    veh: np.ndarray, ego: np.ndarray, rows: np.ndarray, p: np.ndarray, out: np.ndarray
) -> None:
    """Write each row's observation into ``out`` (layout ``OBS_*``; docs/environments.md)."""
    n = veh.shape[1]
    n_lanes = int(p[P_NLANES])
    ds_max, dv_max = p[P_OBS_DS], p[P_OBS_DV]
    dist = np.empty(n)
    order = np.empty(n, dtype=np.int64)
    for r in range(rows.shape[0]):
        b = rows[r]
        rear, front, _, _ = ego_extent(veh, ego, b, p)
        centre = 0.5 * (rear + front)
        _, yf = front_axle(veh, b, p)
        lane = lane_of(yf, p)
        # s2/s3 from the setpoint lane, which the next press acts on; the vehicles' lane
        # offsets stay relative to the front-axle lane (docs/environments.md, "Observation").
        flag_lane = int(ego[b, E_SET]) if p[P_OBS_SETPOINT] != 0.0 else lane
        v_e = veh[b, 0, V_V]
        out[r, O_SPEED] = v_e / p[P_VMAX]
        out[r, O_LEFT] = 1.0 if flag_lane + 1 < n_lanes else 0.0
        out[r, O_RIGHT] = 1.0 if flag_lane > 0 else 0.0
        m = 0
        for j in range(1, n):
            if veh[b, j, V_ACTIVE] != 0.0:
                dist[m] = abs(veh[b, j, V_X] - centre)
                order[m] = j
                m += 1
        # Insertion sort by |Δs|, nearest first: stable, so ties keep slot order.
        for i in range(1, m):
            key_d, key_j = dist[i], order[i]
            k = i - 1
            while k >= 0 and dist[k] > key_d:
                dist[k + 1], order[k + 1] = dist[k], order[k]
                k -= 1
            dist[k + 1], order[k + 1] = key_d, key_j
        for i in range(OBS_VEHICLES):
            o = obs_slot(i)
            if i < m:
                j = order[i]
                ds = (veh[b, j, V_X] - centre) / ds_max
                out[r, o + O_DS] = min(max(ds, -1.0), 1.0)
                out[r, o + O_DV] = (veh[b, j, V_DIR] * veh[b, j, V_V] - v_e) / dv_max
                off = 0.5 * (veh[b, j, V_LANE] - lane)
                out[r, o + O_OFFSET] = min(max(off, -1.0), 1.0)
            else:
                out[r, o + O_DS], out[r, o + O_DV], out[r, o + O_OFFSET] = -1.0, 0.0, 0.0


class EgoStatus(NamedTuple):
    """The ego's status in one episode, after the last decision: a typed view of the state."""

    done: bool
    """The episode ended in the simulator: a collision or an off-road press."""
    collided: bool
    off_road: bool
    """A lane change off the road was pressed."""
    near_collision: bool
    """A near collision during the last decision interval."""
    near_collisions: int
    """Decision intervals with a near collision so far [-]."""
    collided_with: int
    """Vehicle slot of the collision partner (see :meth:`BatchedSim.vehicle`), or -1."""
    lane: int
    """Lane of the tractor's front axle."""
    setpoint_lane: int
    """Lane the lateral controller steers to."""
    changing_lane: bool
    """A lane change is not complete yet."""
    time: float
    """[s]"""
    distance: float
    """Distance driven [m]."""
    speed: float
    """[m/s]"""


class EgoPose(NamedTuple):
    """Where the ego's two bodies are, as :meth:`BatchedSim.pose` reads it."""

    x: float
    """Longitudinal position of the tractor's rear axle (the kingpin) [m]."""
    y: float
    """Lateral position of the tractor's rear axle [m]."""
    heading: float
    """Tractor heading ψ1 [rad]."""
    trailer_heading: float
    """Semitrailer heading ψ2 [rad]."""
    steer: float
    """Steering angle δ [rad]."""
    front_axle_y: float
    """Lateral position of the tractor's front axle [m]."""


class VehicleStatus(NamedTuple):
    """One surrounding car, as :meth:`BatchedSim.vehicle` reads it."""

    x: float
    """Longitudinal position of its centre [m]."""
    y: float
    """Lateral position [m]."""
    speed: float
    """[m/s], positive in its direction of travel."""
    lane: int
    oncoming: bool
    active: bool


@dataclass(frozen=True)
class Scene:
    """What a renderer needs from one episode: oriented boxes, speeds and the road."""

    boxes: np.ndarray
    """``(K, 5)``: centre x, centre y, heading, half length, half width per body [m, rad]."""
    kinds: tuple[str, ...]
    """Per box: ``"tractor"``, ``"trailer"``, ``"car"`` or ``"oncoming"``."""
    velocities: np.ndarray
    """``(K, 2)``: velocity vector of each box [m/s]."""
    n_lanes: int
    lane_width: float
    """[m]"""
    setpoint_y: float
    """Lateral position of the ego's setpoint-lane centreline [m]."""
    ego_x: float
    """Longitudinal centre of the ego, for the camera [m]."""
    oncoming_lanes: tuple[int, ...]
    """Lanes that carry oncoming traffic."""
    time: float
    """[s]"""
    distance: float
    """Distance driven by the ego [m]."""


class BatchedSim:
    """State of ``batch_size`` episodes, advanced together by the compiled kernels.

    Args:
        params: The simulation parameters.
        batch_size: Number of episodes held at once.
    """

    def __new__(cls, params: SimParams | None = None, batch_size: int = 1) -> BatchedSim:
        """A :class:`~truck_lanes.sim.crossing.CrossingSim` for the crossing, else this class.

        The crossing runs its own kernels behind this API, so every caller that builds a
        BatchedSim runs it unchanged.
        """
        if cls is BatchedSim and params is not None and params.scenario.kind == "crossing":
            from truck_lanes.sim.crossing import CrossingSim

            return super().__new__(CrossingSim)
        return super().__new__(cls)

    def __init__(self, params: SimParams, batch_size: int = 1) -> None:
        check_range(batch_size >= 1, "batch_size", ">= 1", batch_size)
        ensure_fresh_cache()
        self.params = params
        self.batch_size = batch_size
        sc = params.scenario
        self.n_slots = 1 + sc.n_cars
        coverage = sc.max_duration * params.traffic.max_speed + sc.window
        self.n_segments = n_segments(params.traffic, coverage)
        self.p = pack_params(params)
        self.veh = np.zeros((batch_size, self.n_slots, V_COLS))
        self.ego = np.zeros((batch_size, E_COLS))
        self.starts = np.zeros((batch_size, self.n_slots, self.n_segments))
        self.speeds = np.zeros((batch_size, self.n_slots, self.n_segments))
        self.rejections = np.zeros(batch_size, dtype=np.int64)

    def reset(self, row: int, rng: np.random.Generator) -> Scenario:
        """Draw a new initial state for ``row`` from ``rng`` (the episode's only generator)."""
        sc = generate(rng, self.params, self.n_segments)
        self.load(row, sc)
        return sc

    def load(self, row: int, sc: Scenario) -> None:
        """Write an initial state (drawn or hand-built) into ``row``."""
        params = self.params
        veh, ego = self.veh[row], self.ego[row]
        veh[:] = 0.0
        ego[:] = 0.0
        truck = params.truck
        w = params.scenario.lane_width
        # The ego's reference point is the tractor rear axle; Scenario gives its centre.
        rear_axle = sc.ego_x + 0.5 * (truck.rear_from_rear_axle - truck.front_from_rear_axle)
        veh[0, [V_X, V_Y, V_V, V_DIR, V_LANE, V_ACTIVE]] = (
            rear_axle,
            sc.ego_lane * w,
            sc.ego_speed,
            1.0,
            sc.ego_lane,
            1.0,
        )
        n = len(sc.car_x)
        if n > self.n_slots - 1:
            raise ValueError(f"scenario has {n} cars; this sim holds {self.n_slots - 1}")
        for j in range(n):
            veh[1 + j, V_X] = sc.car_x[j]
            veh[1 + j, V_Y] = sc.car_lane[j] * w
            veh[1 + j, V_V] = sc.car_speed[j]
            veh[1 + j, V_DIR] = sc.car_dir[j]
            veh[1 + j, V_LANE] = sc.car_lane[j]
            veh[1 + j, V_ACTIVE] = 1.0
            veh[1 + j, V_PSI] = 0.0 if sc.car_dir[j] > 0 else math.pi
            veh[1 + j, V_V0] = sc.car_speed[j]
        k = sc.traj_starts.shape[1] if n else 0
        self.starts[row, 1 : 1 + n, :k] = sc.traj_starts
        self.speeds[row, 1 : 1 + n, :k] = sc.traj_speeds
        if k < self.n_segments and n:
            self.starts[row, 1 : 1 + n, k:] = np.inf
        ego[E_SET] = sc.ego_lane
        ego[E_LANE] = sc.ego_lane
        ego[E_X0] = rear_axle
        ego[E_IDM] = 1.0
        self.rejections[row] = sc.rejections

    def command(
        self, rows: np.ndarray, lateral: np.ndarray, accel: np.ndarray, use_idm: np.ndarray
    ) -> None:
        """Apply one decision to each row (see :func:`command`)."""
        command(self.ego, rows, lateral, accel, use_idm, self.p)

    def advance(self, rows: np.ndarray) -> None:
        """Advance ``rows`` by one decision interval."""
        advance(self.veh, self.ego, self.starts, self.speeds, rows, self.p)

    def observe(self, rows: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Observations of ``rows``, shape ``(len(rows), 27)``, float32."""
        if out is None:
            out = np.empty((len(rows), OBS_SIZE), dtype=np.float32)
        observe(self.veh, self.ego, rows, self.p, out)
        return out

    def episode_end(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(terminated, truncated)`` per row, after a decision.

        A collision or an off-road press terminates. Reaching d_max, checked once per
        decision, or the scenario's time limit truncates (docs/environments.md, "Episode end").
        """
        terminated = np.empty(len(rows), dtype=np.bool_)
        truncated = np.empty(len(rows), dtype=np.bool_)
        episode_end(self.ego, rows, self.p, terminated, truncated)
        return terminated, truncated

    def status(self, row: int) -> EgoStatus:
        """The ego's status in ``row``."""
        # One conversion to Python floats: the env reads this every step.
        e = self.ego[row].tolist()
        collided = e[E_COLL] != 0.0
        return EgoStatus(
            done=e[E_DONE] != 0.0,
            collided=collided,
            off_road=e[E_OFF] != 0.0,
            near_collision=e[E_NEAR] != 0.0,
            near_collisions=int(e[E_NEAR_COUNT]),
            collided_with=int(e[E_COLL_WITH]) if collided else -1,
            lane=int(e[E_LANE]),
            setpoint_lane=int(e[E_SET]),
            changing_lane=e[E_LC] != 0.0,
            time=e[E_TIME],
            distance=e[E_DIST],
            speed=float(self.veh[row, 0, V_V]),
        )

    def pose(self, row: int) -> EgoPose:
        """The ego's pose in ``row``."""
        v, e = self.veh[row, 0], self.ego[row]
        _, yf = front_axle(self.veh, row, self.p)
        return EgoPose(
            x=float(v[V_X]),
            y=float(v[V_Y]),
            heading=float(v[V_PSI]),
            trailer_heading=float(e[E_PSI2]),
            steer=float(e[E_STEER]),
            front_axle_y=float(yf),
        )

    def ego_centre(self, row: int) -> float:
        """Longitudinal centre of the ego's two bodies in ``row`` [m]."""
        rear, front, _, _ = ego_extent(self.veh, self.ego, row, self.p)
        return float(0.5 * (rear + front))

    def outcomes(self) -> dict[str, np.ndarray]:
        """Every row's end state, as arrays (copies) over the whole batch.

        Returns:
            ``distance`` [m], ``time`` [s], ``collided``, ``off_road`` and
            ``near_collisions`` [-].
        """
        e = self.ego
        return {
            "distance": e[:, E_DIST].copy(),
            "time": e[:, E_TIME].copy(),
            "collided": e[:, E_COLL] != 0.0,
            "off_road": e[:, E_OFF] != 0.0,
            "near_collisions": e[:, E_NEAR_COUNT].copy(),
        }

    def ego_speeds(self, rows: np.ndarray) -> np.ndarray:
        """The ego's speed in each of ``rows`` [m/s] (a copy)."""
        return self.veh[rows, 0, V_V].copy()

    def vehicle(self, row: int, slot: int) -> VehicleStatus:
        """Surrounding car ``slot`` (1 .. n_slots - 1) of ``row``."""
        check_range(1 <= slot < self.n_slots, "slot", f"1..{self.n_slots - 1}", slot)
        v = self.veh[row, slot]
        return VehicleStatus(
            x=float(v[V_X]),
            y=float(v[V_Y]),
            speed=float(v[V_V]),
            lane=int(v[V_LANE]),
            oncoming=bool(v[V_DIR] < 0.0),
            active=bool(v[V_ACTIVE] != 0.0),
        )

    def mobil(self, rows: np.ndarray) -> np.ndarray:
        """MOBIL's lateral command per row: +1 left, -1 right, 0 stay."""
        out = np.zeros(len(rows), dtype=np.int64)
        mobil_decide(self.veh, self.ego, rows, self.p, out)
        return out

    def scene(self, row: int) -> Scene:
        """Geometry of ``row`` for rendering."""
        veh, p = self.veh, self.p
        boxes, kinds, vels = [], [], []
        t = tractor_box(veh, row, p)
        tl = trailer_box(veh, self.ego, row, p)
        v = veh[row, 0, V_V]
        for box, kind in ((t, "tractor"), (tl, "trailer")):
            boxes.append(box)
            kinds.append(kind)
            vels.append((v * math.cos(box[2]), v * math.sin(box[2])))
        for j in range(1, self.n_slots):
            if veh[row, j, V_ACTIVE] == 0.0:
                continue
            d = veh[row, j, V_DIR]
            boxes.append((veh[row, j, V_X], veh[row, j, V_Y], 0.0, p[P_CAR_HL], p[P_CAR_HW]))
            kinds.append("car" if d > 0 else "oncoming")
            vels.append((d * veh[row, j, V_V], 0.0))
        rear, front, _, _ = ego_extent(veh, self.ego, row, p)
        sc = self.params.scenario
        return Scene(
            boxes=np.array(boxes, dtype=float),
            kinds=tuple(kinds),
            velocities=np.array(vels, dtype=float),
            n_lanes=self.params.scenario.n_lanes,
            lane_width=self.params.scenario.lane_width,
            setpoint_y=float(self.ego[row, E_SET] * p[P_LANE_W]),
            ego_x=float(0.5 * (rear + front)),
            # The overtaking case's left lane carries oncoming traffic, with cars or without.
            oncoming_lanes=(sc.n_lanes - 1,) if sc.kind == "overtake" else (),
            time=float(self.ego[row, E_TIME]),
            distance=float(self.ego[row, E_DIST]),
        )
