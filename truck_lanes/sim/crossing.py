"""The unsignalled crossing: the truck crosses a two-lane priority road (TruckCrossing-v0).

The geometry (docs/environments.md, "TruckCrossing-v0"): the truck drives along x on its own
one-lane road, centred on y = 0, and crosses straight over. The priority road runs along y,
one lane per direction, and fills ``x ∈ [-w, w]`` (``w`` the lane width): lane 0 at
``x = -w/2`` carries the cars that drive towards -y, lane 1 at ``x = +w/2`` those towards +y
(right-hand traffic: the truck first crosses the lane whose cars come from its left). The
stop line is ``stop_setback`` before the road's edge.

The state lives in the same arrays as the other cases (:mod:`truck_lanes.sim.layout`):
slot 0 is the truck (its rear axle at ``(x, 0)``, heading 0), slots 1.. are the cars, with
``V_X`` their lane's centre, ``V_Y`` their position along the priority road and ``V_DIR``
their direction along y. The cars keep their lanes and follow IDM along position-indexed
desired-speed trajectories, as on the highway; their IDM sees the truck as a standing
obstacle while the truck's body is in their lane. Collisions use the same oriented boxes
(tractor and trailer against each car). :class:`CrossingSim` keeps the API of
:class:`~truck_lanes.sim.core.BatchedSim`, so the evaluation harness runs it unchanged;
``BatchedSim(params)`` with ``params.scenario.kind == "crossing"`` builds one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from truck_lanes.sim.core import BatchedSim, Scene
from truck_lanes.sim.geometry import boxes_overlap
from truck_lanes.sim.layout import (
    E_ACMD,
    E_COLL,
    E_COLL_WITH,
    E_DIST,
    E_DONE,
    E_IDM,
    E_NEAR,
    E_NEAR_COUNT,
    E_OFF,
    E_TIME,
    E_X0,
    O_DS,
    O_DV,
    O_OFFSET,
    OBS_SIZE,
    OBS_VEHICLES,
    P_AMIN,
    P_BSAFE,
    P_CAR_HL,
    P_CAR_HW,
    P_D0,
    P_DT,
    P_NEAR_COLL,
    P_NSUB,
    P_OBS_DS,
    P_OBS_DV,
    P_RAMP,
    P_TIME_LIMIT,
    P_TL_REAR,
    P_TR_FRONT,
    P_TRUCK_HW,
    P_VMAX,
    V_ACC,
    V_ACTIVE,
    V_DIR,
    V_PSI,
    V_PTR,
    V_V,
    V_V0,
    V_X,
    V_Y,
    obs_slot,
    tractor_box,
    trailer_box,
)
from truck_lanes.sim.leaders import car_idm
from truck_lanes.sim.params import SimParams
from truck_lanes.sim.scenario import Scenario
from truck_lanes.sim.trajectory import draw_trajectory, n_segments, trajectory_speed
from truck_lanes.sim.validation import ParamError

# Crossing-only per-row state, beside ``ego``.
X_HOLD, X_FORCED, X_FORCED_COUNT, X_ROUTE = range(4)
X_COLS = 4

# The crossing's packed geometry.
C_EDGE, C_STOP, C_FINISH, C_LANE_W = range(4)
C_COLS = 4


def pack_crossing(params: SimParams) -> np.ndarray:
    """The crossing's geometry as a vector (indices ``C_*``) [m].

    ``C_EDGE``: the priority road's half width (it fills ``x ∈ [-edge, edge]``);
    ``C_STOP``: the stop line's x; ``C_FINISH``: the x the trailer's rear must pass.
    """
    w = params.scenario.lane_width
    cp = params.crossing
    return np.array([w, -w - cp.stop_setback, w + cp.clear_distance, w])


def stop_line(params: SimParams) -> float:
    """The stop line's x [m]."""
    return float(pack_crossing(params)[C_STOP])


@njit(cache=True, inline="always")
def _truck_extent(veh: np.ndarray, b: int, p: np.ndarray) -> tuple[float, float]:
    """Rear (trailer) and front (tractor) bumper x of the straight-driving truck [m]."""
    x = veh[b, 0, V_X]
    return x - p[P_TL_REAR], x + p[P_TR_FRONT]


@njit(cache=True, inline="always")
def _car_accelerations(
    veh: np.ndarray,
    cx: np.ndarray,
    starts: np.ndarray,
    speeds: np.ndarray,
    b: int,
    p: np.ndarray,
    q: np.ndarray,
    acc: np.ndarray,
) -> None:
    """IDM of every car of row ``b`` into ``acc``; flags braking forced by the truck.

    A car's leaders are the cars ahead of it in its lane and, while the truck's body
    reaches into its lane and the car has not reached the truck's path, the truck, a
    standing obstacle across the lane. Braking harder than MOBIL's ``b_safe`` because of
    the truck sets ``X_FORCED``.
    """
    rear, front = _truck_extent(veh, b, p)
    hl, hw_t, half_lane = p[P_CAR_HL], p[P_TRUCK_HW], 0.5 * q[C_LANE_W]
    for j in range(1, veh.shape[1]):
        if veh[b, j, V_ACTIVE] == 0.0:
            continue
        d = veh[b, j, V_DIR]
        s = d * veh[b, j, V_Y]
        v0, ptr = trajectory_speed(starts[b, j], speeds[b, j], s, int(veh[b, j, V_PTR]), p[P_RAMP])
        veh[b, j, V_PTR] = ptr
        veh[b, j, V_V0] = v0
        v = veh[b, j, V_V]
        best, gap, v_l, found = 1e18, 0.0, 0.0, False
        for k in range(1, veh.shape[1]):
            if k == j or veh[b, k, V_ACTIVE] == 0.0 or veh[b, k, V_DIR] != d:
                continue
            ahead = d * veh[b, k, V_Y] - s
            if 0.0 < ahead < best:
                best, gap, v_l, found = ahead, ahead - 2.0 * hl, veh[b, k, V_V], True
        a = car_idm(v, v0, gap, v - v_l, found, p)
        xl = veh[b, j, V_X]
        # The truck's axis is s = 0 on every lane; a car whose centre is past it has gone.
        if front > xl - half_lane and rear < xl + half_lane and s < 0.0:
            a_truck = car_idm(v, v0, -hw_t - (s + hl), v, True, p)
            if a_truck < a:
                a = a_truck
                if a_truck < -p[P_BSAFE]:
                    cx[b, X_FORCED] = 1.0
        acc[j] = a


@njit(cache=True, inline="always")
def _truck_acceleration(
    veh: np.ndarray, ego: np.ndarray, cx: np.ndarray, b: int, p: np.ndarray, q: np.ndarray
) -> float:
    """The truck's acceleration [m/s²].

    The held acceleration, or IDM: on the free road, and towards the stop line while held.
    """
    if ego[b, E_IDM] == 0.0:
        return max(ego[b, E_ACMD], p[P_AMIN])
    v = veh[b, 0, V_V]
    a = car_idm(v, p[P_VMAX], 0.0, 0.0, False, p)
    if cx[b, X_HOLD] != 0.0:
        # A virtual standing obstacle d0 beyond the line: IDM stops with the front on it.
        _, front = _truck_extent(veh, b, p)
        gap = q[C_STOP] + p[P_D0] - front
        if gap > 0.0:
            a = min(a, car_idm(v, p[P_VMAX], gap, v, True, p))
    return a


@njit(cache=True, inline="always")
def _integrate(veh: np.ndarray, ego: np.ndarray, b: int, acc: np.ndarray, p: np.ndarray) -> None:
    """Speeds (clipped), then positions with the mean speed; the truck drives straight."""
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
        step = 0.5 * (v + v_new) * dt
        if j == 0:
            veh[b, 0, V_X] += step
        else:
            veh[b, j, V_Y] += veh[b, j, V_DIR] * step
    ego[b, E_TIME] += dt
    ego[b, E_DIST] = veh[b, 0, V_X] - ego[b, E_X0]


@njit(cache=True, inline="always")
def _contacts(veh: np.ndarray, ego: np.ndarray, b: int, p: np.ndarray) -> None:
    """Collisions (oriented boxes; they end the episode) and near collisions.

    A near collision is a bumper gap under ``near_distance``, along the car's road, to a
    car whose body overlaps the truck's x-extent: the crossing's form of the other cases'
    rule (a laterally overlapping vehicle closer than 4.8 m).
    """
    rear, front = _truck_extent(veh, b, p)
    tx, ty, tpsi, thl, thw = tractor_box(veh, b, p)
    lx, ly, lpsi, lhl, lhw = trailer_box(veh, ego, b, p)
    hl, hw = p[P_CAR_HL], p[P_CAR_HW]
    for j in range(1, veh.shape[1]):
        if veh[b, j, V_ACTIVE] == 0.0:
            continue
        xj, yj = veh[b, j, V_X], veh[b, j, V_Y]
        if not (front > xj - hw and rear < xj + hw):
            continue
        gap = abs(yj) - hl - p[P_TRUCK_HW]
        if gap < p[P_NEAR_COLL]:
            ego[b, E_NEAR] = 1.0
        if gap > 0.5:
            continue
        psi = veh[b, j, V_PSI]
        if boxes_overlap(tx, ty, tpsi, thl, thw, xj, yj, psi, hl, hw) or boxes_overlap(
            lx, ly, lpsi, lhl, lhw, xj, yj, psi, hl, hw
        ):
            ego[b, E_COLL] = 1.0
            ego[b, E_COLL_WITH] = j
            ego[b, E_DONE] = 1.0
            return


@njit(cache=True)
def crossing_advance(
    veh: np.ndarray,
    ego: np.ndarray,
    cx: np.ndarray,
    starts: np.ndarray,
    speeds: np.ndarray,
    rows: np.ndarray,
    p: np.ndarray,
    q: np.ndarray,
) -> None:
    """Advance the given rows by one decision interval (``P_NSUB`` integration steps).

    Each step: the cars' IDM (one snapshot), the truck's command, integration, contacts;
    a collision ends the row's interval. Clears and sets the near-collision and
    forced-braking flags of the interval and counts them.
    """
    nsub = int(p[P_NSUB])
    acc = np.empty(veh.shape[1])
    for r in range(rows.shape[0]):
        b = rows[r]
        ego[b, E_NEAR] = 0.0
        cx[b, X_FORCED] = 0.0
        for _ in range(nsub):
            if ego[b, E_DONE] != 0.0:
                break
            _car_accelerations(veh, cx, starts, speeds, b, p, q, acc)
            acc[0] = _truck_acceleration(veh, ego, cx, b, p, q)
            _integrate(veh, ego, b, acc, p)
            _contacts(veh, ego, b, p)
        ego[b, E_NEAR_COUNT] += ego[b, E_NEAR]
        cx[b, X_FORCED_COUNT] += cx[b, X_FORCED]


@njit(cache=True)
def crossing_episode_end(
    veh: np.ndarray,
    ego: np.ndarray,
    rows: np.ndarray,
    p: np.ndarray,
    q: np.ndarray,
    terminated: np.ndarray,
    truncated: np.ndarray,
) -> None:
    """Write each row's ``terminated`` and ``truncated`` flags.

    Terminated on a collision or an off-road press; truncated once the trailer's rear has
    passed ``C_FINISH``, or at the time limit.
    """
    for r in range(rows.shape[0]):
        b = rows[r]
        term = ego[b, E_COLL] != 0.0 or ego[b, E_OFF] != 0.0
        terminated[r] = term
        rear, _ = _truck_extent(veh, b, p)
        truncated[r] = not term and (rear >= q[C_FINISH] or ego[b, E_TIME] >= p[P_TIME_LIMIT])


@njit(cache=True)
def crossing_observe(
    veh: np.ndarray, rows: np.ndarray, p: np.ndarray, q: np.ndarray, out: np.ndarray
) -> None:
    """Observations (docs/environments.md, "TruckCrossing-v0", "Observation Space").

    Ego: speed / v_max; front bumper to the priority road's near edge and trailer rear to
    its far edge, both / Δs_max and clipped to ±1. Per car, nearest first by |distance|:
    its centre's distance to the conflict point along its road (approaching positive) /
    Δs_max, clipped; its speed / v_obs; its direction along the priority road (±1).
    """
    n = veh.shape[1]
    ds_max, v_obs = p[P_OBS_DS], p[P_OBS_DV]
    dist = np.empty(n)
    order = np.empty(n, dtype=np.int64)
    for r in range(rows.shape[0]):
        b = rows[r]
        rear, front = _truck_extent(veh, b, p)
        out[r, 0] = veh[b, 0, V_V] / p[P_VMAX]
        out[r, 1] = min(max((-q[C_EDGE] - front) / ds_max, -1.0), 1.0)
        out[r, 2] = min(max((q[C_EDGE] - rear) / ds_max, -1.0), 1.0)
        m = 0
        for j in range(1, n):
            if veh[b, j, V_ACTIVE] != 0.0:
                dist[m] = -veh[b, j, V_DIR] * veh[b, j, V_Y]
                order[m] = j
                m += 1
        # Insertion sort by |distance|, nearest first: stable, so ties keep slot order.
        for i in range(1, m):
            key_d, key_j = dist[i], order[i]
            k = i - 1
            while k >= 0 and abs(dist[k]) > abs(key_d):
                dist[k + 1], order[k + 1] = dist[k], order[k]
                k -= 1
            dist[k + 1], order[k + 1] = key_d, key_j
        for i in range(OBS_VEHICLES):
            o = obs_slot(i)
            if i < m:
                j = order[i]
                out[r, o + O_DS] = min(max(dist[i] / ds_max, -1.0), 1.0)
                out[r, o + O_DV] = veh[b, j, V_V] / v_obs
                out[r, o + O_OFFSET] = veh[b, j, V_DIR]
            else:
                out[r, o + O_DS], out[r, o + O_DV], out[r, o + O_OFFSET] = -1.0, 0.0, 0.0


OBS_CROSSING_EGO_BOUNDS = ((0.0, 1.0), (-1.0, 1.0), (-1.0, 1.0))
"""(low, high) of the crossing's ego inputs: speed, distance to the priority road, and
the trailer rear's distance to its far edge (the vehicle inputs keep the others' bounds)."""


def crossing_obs_bounds() -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)`` of every entry of the crossing's observation, float32."""
    from truck_lanes.sim.layout import OBS_VEHICLE_BOUNDS

    bounds = np.array(OBS_CROSSING_EGO_BOUNDS + OBS_VEHICLE_BOUNDS * OBS_VEHICLES, dtype=np.float32)
    return bounds[:, 0].copy(), bounds[:, 1].copy()


def _lane_of(direction: float) -> int:
    """Lane 0 carries the -y direction (x = -w/2), lane 1 the +y direction (x = +w/2)."""
    return 1 if direction > 0 else 0


def generate_crossing(rng: np.random.Generator, params: SimParams, k: int) -> Scenario:
    """Draw the crossing's initial state from ``rng``.

    The truck's front starts ``U(start_range)`` before the stop line at
    ``U(start_speed_range)``. Per direction, a flow ``U(flow_range)`` sets the mean headway
    3600/flow; the arrivals at the conflict point start ``U(first_arrival)`` s from now and
    follow at ``min_headway`` plus an exponential headway (a shifted exponential, so that
    gaps of every size occur). Each car starts where its initial speed brings it to the
    conflict point at its arrival time. ``car_x`` holds positions along the priority road
    (y); a state where a same-lane follower cannot match its leader's speed at 9 m/s² is
    redrawn, as in the other cases.
    """
    sc, cp, tr = params.scenario, params.crossing, params.traffic
    d0, decel, car_len = params.idm.d0, sc.reject_decel, params.car.length
    truck = params.truck
    stop = stop_line(params)
    for rejections in range(sc.max_rejections + 1):
        front = stop - rng.uniform(*cp.start_range)
        ego_x = front - 0.5 * truck.length
        ego_v = rng.uniform(*cp.start_speed_range)
        n_dir = (sc.n_cars // 2 + sc.n_cars % 2, sc.n_cars // 2)
        ys, dirs, starts_l, speeds_l = [], [], [], []
        ok = True
        for direction, count in zip((-1.0, 1.0), n_dir, strict=True):
            flow = rng.uniform(*cp.flow_range)
            mean = 3600.0 / flow
            t = rng.uniform(*cp.first_arrival)
            prev_s, prev_v = math.inf, 0.0
            for i in range(count):
                if i > 0:
                    t += cp.min_headway + rng.exponential(max(mean - cp.min_headway, 1e-9))
                starts, speeds = draw_trajectory(rng, tr, cp.car_speed_range, 0.0, k)
                s0 = -speeds[0] * t
                starts = starts + s0
                gap = prev_s - s0 - car_len
                if speeds[0] > prev_v and gap < (speeds[0] - prev_v) ** 2 / (2 * decel) + d0:
                    ok = False
                prev_s, prev_v = s0, speeds[0]
                ys.append(direction * s0)
                dirs.append(direction)
                starts_l.append(starts)
                speeds_l.append(speeds)
        if not ok:
            continue
        speeds_a = np.array(speeds_l)
        return Scenario(
            ego_x=ego_x,
            ego_lane=0,
            ego_speed=ego_v,
            car_x=np.array(ys),
            car_lane=np.array([_lane_of(d) for d in dirs], dtype=np.int64),
            car_dir=np.array(dirs),
            car_speed=speeds_a[:, 0].copy(),
            traj_starts=np.array(starts_l),
            traj_speeds=speeds_a,
            rejections=rejections,
        )
    raise ParamError(
        f"scenario.max_rejections={sc.max_rejections} exceeded: every crossing state drawn "
        "starts with an unavoidable collision; check the crossing parameters"
    )


@dataclass(frozen=True)
class CrossingScene(Scene):
    """A :class:`~truck_lanes.sim.core.Scene` of the crossing, with its geometry."""

    road_edge: float = 0.0
    """The priority road fills ``x ∈ [-road_edge, road_edge]`` [m]."""
    stop_x: float = 0.0
    """The stop line's x [m]."""


class CrossingSim(BatchedSim):
    """The crossing's state of ``batch_size`` episodes, with :class:`BatchedSim`'s API.

    ``BatchedSim(params, n)`` returns one when ``params.scenario.kind == "crossing"``.
    Besides the common API it has :meth:`hold` (whether the truck's IDM stops at the stop
    line) and reports forced-braking events in :meth:`outcomes` and :meth:`forced_braking`.
    """

    def __init__(self, params: SimParams, batch_size: int = 1) -> None:
        if params.scenario.kind != "crossing":
            raise ValueError(
                f"scenario.kind={params.scenario.kind!r} is not allowed here: CrossingSim "
                "runs 'crossing'"
            )
        super().__init__(params, batch_size)
        coverage = params.scenario.max_duration * params.crossing.car_speed_range[1] + 500.0
        self.n_segments = n_segments(params.traffic, coverage)
        self.starts = np.zeros((batch_size, self.n_slots, self.n_segments))
        self.speeds = np.zeros((batch_size, self.n_slots, self.n_segments))
        self.q = pack_crossing(params)
        self.cx = np.zeros((batch_size, X_COLS))

    def reset(self, row: int, rng: np.random.Generator) -> Scenario:
        """Draw a new initial state for ``row`` from ``rng`` (the episode's only generator)."""
        sc = generate_crossing(rng, self.params, self.n_segments)
        self.load(row, sc)
        return sc

    def load(self, row: int, sc: Scenario) -> None:
        """Write an initial state into ``row``.

        ``sc.car_x`` are positions along the priority road (y), ``sc.car_lane`` 0 (towards
        -y, x = -w/2) or 1 (towards +y, x = +w/2).
        """
        super().load(row, sc)
        veh, w = self.veh[row], self.params.scenario.lane_width
        veh[0, V_Y] = 0.0
        for j in range(len(sc.car_x)):
            veh[1 + j, V_X] = (sc.car_lane[j] - 0.5) * w
            veh[1 + j, V_Y] = sc.car_x[j]
            veh[1 + j, V_PSI] = math.copysign(0.5 * math.pi, sc.car_dir[j])
        self.cx[row] = 0.0
        x0 = veh[0, V_X]
        self.cx[row, X_ROUTE] = self.q[C_FINISH] + self.params.truck.trailer_rear - x0
        # Held until a driver releases it: an IDM-driven truck stops at the stop line.
        self.cx[row, X_HOLD] = 1.0

    def advance(self, rows: np.ndarray) -> None:
        """Advance ``rows`` by one decision interval."""
        crossing_advance(
            self.veh, self.ego, self.cx, self.starts, self.speeds, rows, self.p, self.q
        )

    def observe(self, rows: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Observations of ``rows``, shape ``(len(rows), 27)``, float32."""
        if out is None:
            out = np.empty((len(rows), OBS_SIZE), dtype=np.float32)
        crossing_observe(self.veh, rows, self.p, self.q, out)
        return out

    def episode_end(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(terminated, truncated)`` per row (see :func:`crossing_episode_end`)."""
        terminated = np.empty(len(rows), dtype=np.bool_)
        truncated = np.empty(len(rows), dtype=np.bool_)
        crossing_episode_end(self.veh, self.ego, rows, self.p, self.q, terminated, truncated)
        return terminated, truncated

    def hold(self, rows: np.ndarray, stop: np.ndarray) -> None:
        """Per row, whether the truck's IDM (``use_idm``) stops at the stop line.

        Every episode starts held; a held-acceleration command ignores it.
        """
        self.cx[rows, X_HOLD] = np.asarray(stop, dtype=float)

    def forced_braking(self, row: int) -> bool:
        """Whether a car braked harder than ``b_safe`` for the truck in the last interval."""
        return bool(self.cx[row, X_FORCED] != 0.0)

    def route(self, row: int) -> float:
        """Distance from the start to the end of the episode (trailer past the finish) [m]."""
        return float(self.cx[row, X_ROUTE])

    def outcomes(self) -> dict[str, np.ndarray]:
        """Every row's end state, as :meth:`BatchedSim.outcomes`, plus two.

        ``route`` [m]: the distance that completes each row's episode; ``forced_braking``
        [-]: decision intervals in which a car braked harder than b_safe for the truck.
        """
        out = super().outcomes()
        out["route"] = self.cx[:, X_ROUTE].copy()
        out["forced_braking"] = self.cx[:, X_FORCED_COUNT].copy()
        return out

    def mobil(self, rows: np.ndarray) -> np.ndarray:
        """No lane changes at the crossing: 0 for every row."""
        return np.zeros(len(rows), dtype=np.int64)

    def scene(self, row: int) -> CrossingScene:
        """Geometry of ``row`` for rendering: the truck's two bodies and the cars."""
        veh, p = self.veh, self.p
        boxes, kinds, vels = [], [], []
        v = veh[row, 0, V_V]
        bodies = (
            (tractor_box(veh, row, p), "tractor"),
            (trailer_box(veh, self.ego, row, p), "trailer"),
        )
        for box, kind in bodies:
            boxes.append(box)
            kinds.append(kind)
            vels.append((v, 0.0))
        for j in range(1, self.n_slots):
            if veh[row, j, V_ACTIVE] == 0.0:
                continue
            d = veh[row, j, V_DIR]
            car = veh[row, j]
            boxes.append((car[V_X], car[V_Y], car[V_PSI], p[P_CAR_HL], p[P_CAR_HW]))
            kinds.append("car" if d > 0 else "oncoming")
            vels.append((0.0, d * veh[row, j, V_V]))
        return CrossingScene(
            boxes=np.array(boxes, dtype=float),
            kinds=tuple(kinds),
            velocities=np.array(vels, dtype=float),
            n_lanes=1,
            lane_width=self.params.scenario.lane_width,
            setpoint_y=0.0,
            ego_x=self.ego_centre(row),
            oncoming_lanes=(),
            time=float(self.ego[row, E_TIME]),
            distance=float(self.ego[row, E_DIST]),
            road_edge=float(self.q[C_EDGE]),
            stop_x=float(self.q[C_STOP]),
        )
