"""The batched simulation core: one compiled kernel advances many episodes at once.

A single gymnasium env is a batch of one; the evaluation harness runs a thousand episodes in
one batch. Both go through the same kernels, so an episode is the same wherever it runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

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
    P_AMIN,
    P_CAR_HL,
    P_CAR_HW,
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
    car_idm,
    ego_extent,
    ego_idm_towards,
    front_axle,
    lane_of,
    neighbour_in_lane,
    overlaps_lane,
    pack_params,
    tractor_box,
    trailer_box,
)
from truck_lanes.sim.mobil import mobil_decide
from truck_lanes.sim.params import SimParams
from truck_lanes.sim.scenario import Scenario, generate
from truck_lanes.sim.trajectory import n_segments, trajectory_speed

OBS_SIZE = 27
N_OBS_VEHICLES = 8


@njit(cache=True)
def _car_leader(
    veh: np.ndarray,
    b: int,
    j: int,
    ego_rear: float,
    ego_front: float,
    ego_lo: float,
    ego_hi: float,
    p: np.ndarray,
) -> tuple[bool, float, float]:
    """IDM leader of car ``j``: ``(found, gap, leader speed)``.

    The leader is the nearest vehicle ahead, in the car's direction of travel, whose body
    overlaps the car's lane (SPEC §2 D): so a car brakes for a truck that cuts in. Oncoming
    cars only follow oncoming cars.
    """
    d = veh[b, j, V_DIR]
    xj = veh[b, j, V_X]
    lane = int(veh[b, j, V_LANE])
    hl = p[P_CAR_HL]
    best_d, gap, v_l, found = 1e18, 0.0, 0.0, False
    for k in range(1, veh.shape[1]):
        if k == j or veh[b, k, V_ACTIVE] == 0.0 or veh[b, k, V_DIR] != d:
            continue
        if int(veh[b, k, V_LANE]) != lane:
            continue
        ahead = (veh[b, k, V_X] - xj) * d
        if 0.0 < ahead < best_d:
            best_d, gap, v_l, found = ahead, ahead - 2.0 * hl, veh[b, k, V_V], True
    if d > 0.0 and overlaps_lane(ego_lo, ego_hi, lane, p):
        ahead = 0.5 * (ego_rear + ego_front) - xj
        if 0.0 < ahead < best_d:
            gap, v_l, found = ego_rear - (xj + hl), veh[b, 0, V_V], True
    return found, gap, v_l


@njit(cache=True)
def _ego_idm(
    veh: np.ndarray,
    ego: np.ndarray,
    b: int,
    rear: float,
    front: float,
    lo: float,
    hi: float,
    p: np.ndarray,
) -> float:
    # Minimum over the leaders in every lane the body overlaps, plus the setpoint lane.
    centre = 0.5 * (rear + front)
    v0 = p[P_VMAX]
    setpoint = int(ego[b, E_SET])
    acc = ego_idm_towards(
        veh, b, neighbour_in_lane(veh, b, setpoint, centre, True, -1), front, v0, p
    )
    for lane in range(int(p[P_NLANES])):
        if lane != setpoint and overlaps_lane(lo, hi, lane, p):
            leader = neighbour_in_lane(veh, b, lane, centre, True, -1)
            acc = min(acc, ego_idm_towards(veh, b, leader, front, v0, p))
    return acc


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
    """
    n = veh.shape[1]
    dt = p[P_DT]
    nsub = int(p[P_NSUB])
    acc = np.empty(n)
    for r in range(rows.shape[0]):
        b = rows[r]
        ego[b, E_NEAR] = 0.0
        for _ in range(nsub):
            if ego[b, E_DONE] != 0.0:
                break
            rear, front, lo, hi = ego_extent(veh, ego, b, p)
            # Accelerations of everyone from the same snapshot.
            for j in range(1, n):
                if veh[b, j, V_ACTIVE] == 0.0:
                    continue
                d = veh[b, j, V_DIR]
                v0, ptr = trajectory_speed(
                    starts[b, j], speeds[b, j], d * veh[b, j, V_X], int(veh[b, j, V_PTR]), p[P_RAMP]
                )
                veh[b, j, V_PTR] = ptr
                veh[b, j, V_V0] = v0
                found, gap, v_l = _car_leader(veh, b, j, rear, front, lo, hi, p)
                v = veh[b, j, V_V]
                acc[j] = car_idm(v, v0, gap, v - v_l, found, p)
            if ego[b, E_IDM] != 0.0:
                acc[0] = _ego_idm(veh, ego, b, rear, front, lo, hi, p)
            else:
                acc[0] = max(ego[b, E_ACMD], p[P_AMIN])

            # Lateral control of the ego, on the pre-step state.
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
            steer = min(max(steer + rate * dt, -p[P_MAX_STEER]), p[P_MAX_STEER])
            ego[b, E_STEER] = steer

            # Integrate: speeds first (clipped), then positions with the mean speed.
            for j in range(n):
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
                        psi1,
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

            # Lane-change completion (SPEC §1): front-axle error and tractor heading.
            _, yf = front_axle(veh, b, p)
            ego[b, E_LANE] = lane_of(yf, p)
            if ego[b, E_LC] != 0.0:
                if abs(yf - y_set) < p[P_DONE_LAT] and abs(veh[b, 0, V_PSI]) < p[P_DONE_HEAD]:
                    ego[b, E_LC] = 0.0

            # Collisions (oriented boxes) and near collisions (bumper gaps).
            rear, front, lo, hi = ego_extent(veh, ego, b, p)
            tx, ty, tpsi, thl, thw = tractor_box(veh, b, p)
            lx, ly, lpsi, lhl, lhw = trailer_box(veh, ego, b, p)
            centre = 0.5 * (rear + front)
            hl, hw = p[P_CAR_HL], p[P_CAR_HW]
            reach = 0.5 * (front - rear) + hl + 1.0
            for j in range(1, n):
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
                    break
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

    A setpoint outside the road ends the episode at once as off-road (SPEC §4 D).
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
def observe(
    veh: np.ndarray, ego: np.ndarray, rows: np.ndarray, p: np.ndarray, out: np.ndarray
) -> None:
    """Write the 27-float observation of SPEC §4 for each row into ``out``."""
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
        out[r, 0] = v_e / p[P_VMAX]
        out[r, 1] = 1.0 if flag_lane + 1 < n_lanes else 0.0
        out[r, 2] = 1.0 if flag_lane > 0 else 0.0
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
        for i in range(N_OBS_VEHICLES):
            o = 3 + 3 * i
            if i < m:
                j = order[i]
                ds = (veh[b, j, V_X] - centre) / ds_max
                out[r, o] = min(max(ds, -1.0), 1.0)
                out[r, o + 1] = (veh[b, j, V_DIR] * veh[b, j, V_V] - v_e) / dv_max
                off = 0.5 * (veh[b, j, V_LANE] - lane)
                out[r, o + 2] = min(max(off, -1.0), 1.0)
            else:
                out[r, o], out[r, o + 1], out[r, o + 2] = -1.0, 0.0, 0.0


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

    def __init__(self, params: SimParams, batch_size: int = 1) -> None:
        if batch_size < 1:
            raise ValueError(f"batch_size={batch_size!r} is out of range: allowed >= 1")
        self.params = params
        self.batch_size = batch_size
        sc = params.scenario
        self.n_slots = 1 + sc.n_cars
        coverage = (
            sc.max_duration * max(params.traffic.fast_range[1], params.traffic.slow_range[1])
            + sc.window
        )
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
