"""Lane-change timing of the truck's two-point controller at 15, 20 and 25 m/s.

Run::

    python -m experiments.lane_change_timing [--dt 0.01] [--out results/lane_change_timing.md]

A one-lane change to the left on an empty road at constant speed. *Complete* is the one of
docs/simulator.md, "Lateral control":
the front axle's lateral error stays under 0.1 m and the tractor heading within 0.01 rad from
then on. Also reported: the front axle's overshoot past the target centreline, the trailer
axle's settling time to 0.1 m, and the peak lateral acceleration of the front axle.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from truck_lanes.sim import BatchedSim, Scenario, SimParams

ROWS = np.zeros(1, dtype=np.int64)


def settle_time(t: np.ndarray, ok: np.ndarray) -> float:
    """First time from which ``ok`` holds to the end (nan if never)."""
    bad = np.nonzero(~ok)[0]
    if len(bad) == 0:
        return 0.0
    return float(t[bad[-1] + 1]) if bad[-1] + 1 < len(t) else math.nan


def lane_change(v: float, dt: float, seconds: float = 10.0) -> dict[str, float]:
    # One decision per integration step, so every step's pose is recorded.
    params = SimParams(dt=dt, decision_interval=dt).replace(scenario={"n_cars": 1})
    sim = BatchedSim(params, 1)
    sim.load(
        0,
        Scenario(
            ego_x=0.0,
            ego_lane=1,
            ego_speed=v,
            car_x=np.array([-1e5]),
            car_lane=np.array([0]),
            car_dir=np.array([1.0]),
            car_speed=np.array([0.0]),
            traj_starts=np.zeros((1, 1)),
            traj_speeds=np.zeros((1, 1)),
        ),
    )
    sim.command(ROWS, np.array([1]), np.array([0.0]), np.array([False]))
    n = round(seconds / dt)
    y_front, psi, y_trailer = np.empty(n), np.empty(n), np.empty(n)
    l2 = params.truck.trailer_wheelbase
    for k in range(n):
        sim.advance(ROWS)
        pose = sim.pose(0)
        y_front[k] = pose.front_axle_y
        psi[k] = pose.heading
        y_trailer[k] = pose.y - l2 * math.sin(pose.trailer_heading)
    t = np.arange(1, n + 1) * dt
    target = 2 * params.scenario.lane_width
    ay = np.gradient(np.gradient(y_front, dt), dt)
    return {
        "speed_m/s": v,
        "complete_s": settle_time(t, (np.abs(y_front - target) < 0.1) & (np.abs(psi) < 0.01)),
        "trailer_settled_s": settle_time(t, np.abs(y_trailer - target) < 0.1),
        "overshoot_m": float(y_front.max() - target),
        "peak_lateral_accel_m/s2": float(np.abs(ay[2:-2]).max()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dt", type=float, default=0.01)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    rows = [lane_change(v, args.dt) for v in (15.0, 20.0, 25.0)]
    head = "| " + " | ".join(rows[0]) + " |"
    lines = [head, "|" + "---|" * len(rows[0])]
    lines += ["| " + " | ".join(f"{x:.2f}" for x in r.values()) + " |" for r in rows]
    cmd = f"python -m experiments.lane_change_timing --dt {args.dt}"
    text = f"# Lane-change timing\n\nMade by `{cmd}`.\n\n" + "\n".join(lines) + "\n"
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)


if __name__ == "__main__":
    main()
