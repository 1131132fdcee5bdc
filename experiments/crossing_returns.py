"""What TruckCrossing-v0's reward pays each driver: discounted returns on the evaluation episodes.

Run (from the repository root)::

    python -m experiments.crossing_returns [MODEL.zip ...] [--episodes 1000]
        [--out results/crossing/returns]

For the reference, ``stay``, the scripted driver, the oracle planner (``CrossingPlanner``) and
each model (default: the shipped final Agent2-CNN models,
``results/runs/crossing/agent2-cnn/seed*/final_model.zip``) it replays the fixed evaluation
episodes and sums the env's reward terms (``CrossingRewardParams``), each
decision k weighted by γ^k with the training's γ = 0.99:

- ``return``: the episode's discounted return, as the env pays it (nothing after its end);
- per term: ``progress``, ``collision``, ``near_collision``, ``forced_braking``;
- ``return_as_trained``: the return that the replay rule of the training makes the network
  estimate. The last transition of a successful episode is not stored (the paper's rule,
  ``train.drop_last_transition``), so the value of the state before it is never tied to the
  episode's end; it is whatever the network extrapolates. This column assumes the
  extrapolation of a road that goes on: the last decision's reward is replaced by
  (v/15 m/s)/(1 - γ), the progress of driving on at the speed v of that decision forever.

For a model it adds the network's own estimates, max_a Q: at the episode's first state
(``q_start``, to compare with the returns) and at the last state of its successful episodes
(``q_last``, to compare with the assumed tail). Writes ``<out>.csv`` and ``<out>.md``.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from truck_lanes.agents import SB3Policy, load_policy
from truck_lanes.envs import (
    EVAL_SEED_BASE,
    CrossingPlanner,
    CrossingRewardParams,
    Policy,
    make_policy,
    make_sim_params,
    run_episodes,
)
from truck_lanes.sim import BatchedSim

GAMMA = 0.99
"""The training's discount (the paper's Table II, ``train.gamma``)."""
TERMS = ("progress", "collision", "near_collision", "forced_braking")
"""The crossing's reward terms (``info["rewards"]``)."""
MODELS = sorted(Path("results/runs/crossing/agent2-cnn").glob("seed*/final_model.zip"))


@dataclass(frozen=True)
class Returns:
    """Per-episode discounted returns of one policy on a seed set."""

    seeds: np.ndarray
    terms: dict[str, np.ndarray]
    """Discounted sum of each reward term."""
    steps: np.ndarray
    """Decisions per episode."""
    as_trained: np.ndarray
    """The return with the road-goes-on tail for the dropped last transition (module doc)."""
    collided: np.ndarray
    time_s: np.ndarray
    """Episode length [s]."""
    q_start: np.ndarray | None = None
    """max_a Q at the first state (models only)."""
    q_last: np.ndarray | None = None
    """max_a Q at the state of the last decision of a successful episode, else NaN (models
    only)."""
    with_q_tail: np.ndarray | None = None
    """The return with the network's own max Q at the last decision's state in place of that
    decision's reward, for successful episodes (models only)."""

    @property
    def total(self) -> np.ndarray:
        """The discounted return as the env pays it."""
        return np.sum(list(self.terms.values()), axis=0)


def discounted_returns(
    policy: Policy,
    scenario: str,
    seeds: np.ndarray,
    gamma: float = GAMMA,
    critic: SB3Policy | None = None,
) -> Returns:
    """Replay ``seeds`` with ``policy`` and discount the env's reward terms (module doc).

    The rewards are the env's (``TruckCrossingEnv.step``), read from the simulator's state
    after each decision: the progress of the distance clipped at the route, and each penalty
    once per decision whose interval had the event. ``critic`` (default: ``policy`` itself
    when it is a model) is the network whose max Q is read at every decision.
    """
    rp = CrossingRewardParams()
    params = make_sim_params(scenario)
    n = len(seeds)
    terms = {t: np.zeros(n) for t in TERMS}
    steps = np.zeros(n, dtype=np.int64)
    last_reward, last_speed = np.zeros(n), np.zeros(n)
    before: dict[str, np.ndarray] = {}
    q_model = critic if critic is not None else policy if isinstance(policy, SB3Policy) else None
    q_start, q_last = np.full(n, np.nan), np.full(n, np.nan)
    held: dict[str, BatchedSim] = {}

    def credit(sim: BatchedSim, rows: np.ndarray) -> None:
        """Discount the rewards of the decision ``rows`` just took (their ``steps - 1``)."""
        now = sim.outcomes()
        d = np.minimum(now["distance"], now["route"])
        if not before:
            before.update(d=np.zeros(n), near=np.zeros(n), forced=np.zeros(n))
        r = {
            "progress": (d[rows] - before["d"][rows]) / rp.progress_scale,
            "collision": rp.collision * now["collided"][rows],
            "near_collision": rp.near_collision
            * (now["near_collisions"][rows] - before["near"][rows]),
            "forced_braking": rp.forced_braking
            * (now["forced_braking"][rows] - before["forced"][rows]),
        }
        weight = gamma ** (steps[rows] - 1)
        for t, v in r.items():
            terms[t][rows] += weight * v
        last_reward[rows] = np.sum(list(r.values()), axis=0)
        before["d"][rows] = d[rows]
        before["near"][rows] = now["near_collisions"][rows]
        before["forced"][rows] = now["forced_braking"][rows]

    def record(sim: BatchedSim, rows: np.ndarray, actions: np.ndarray) -> None:
        held["sim"] = sim
        started = rows[steps[rows] > 0]
        if started.size:
            credit(sim, started)
        last_speed[rows] = sim.ego_speeds(rows)
        if q_model is not None:
            q = q_model.q_values(sim.observe(rows)).max(axis=1)
            q_last[rows] = q
            first = steps[rows] == 0
            q_start[rows[first]] = q[first]
        steps[rows] += 1

    run_episodes(policy, params, seeds, on_decision=record)
    sim = held["sim"]
    credit(sim, np.arange(n))
    end = sim.outcomes()
    total = np.sum(list(terms.values()), axis=0)
    tail = (last_speed / params.scenario.ego_max_speed) / (1.0 - gamma)
    weight = gamma ** (steps - 1)
    ok = ~end["collided"]
    as_trained = np.where(ok, total + weight * (tail - last_reward), total)
    q_tail = None
    if q_model is not None:
        q_tail = np.where(ok, total + weight * (q_last - last_reward), total)
    return Returns(
        seeds=np.asarray(seeds),
        terms=terms,
        steps=steps,
        as_trained=as_trained,
        collided=end["collided"],
        time_s=end["time"],
        q_start=q_start if q_model is not None else None,
        q_last=np.where(ok, q_last, np.nan) if q_model is not None else None,
        with_q_tail=q_tail,
    )


def summary_row(name: str, r: Returns) -> dict[str, float | str]:
    """Means over the episodes of :class:`Returns` (without the network's estimates)."""
    return {
        "policy": name,
        "collision_free_%": 100.0 * float(np.mean(~r.collided)),
        "mean_time_s": float(np.mean(r.time_s)),
        "return": float(np.mean(r.total)),
        **{t: float(np.mean(v)) for t, v in r.terms.items()},
        "return_as_trained": float(np.mean(r.as_trained)),
    }


DRIVERS = ("reference", "stay", "scripted", "planner")
"""The drivers replayed beside the models; ``planner`` is :class:`CrossingPlanner`."""


def driver(name: str) -> Policy:
    """A fresh instance of the driver ``name`` of :data:`DRIVERS`."""
    return CrossingPlanner() if name == "planner" else make_policy(name, "crossing")


def network_row(name: str, own: Returns, drivers: dict[str, Returns]) -> dict[str, float | str]:
    """One model as critic: its estimates on its own episodes, and its tail on every driver's."""
    assert own.q_start is not None and own.q_last is not None and own.with_q_tail is not None
    row: dict[str, float | str] = {
        "model": name,
        "q_start": float(np.mean(own.q_start)),
        "q_last_successful": float(np.nanmean(own.q_last)),
        "return_with_q_tail": float(np.mean(own.with_q_tail)),
    }
    for driver, r in drivers.items():
        assert r.with_q_tail is not None
        row[f"{driver}_with_q_tail"] = float(np.mean(r.with_q_tail))
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("models", nargs="*", type=Path, default=MODELS)
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--out", type=Path, default=Path("results/crossing/returns"))
    args = ap.parse_args()
    t0 = time.perf_counter()
    seeds = EVAL_SEED_BASE + np.arange(args.episodes)
    rows, net_rows = [], []
    for name in DRIVERS:
        r = discounted_returns(driver(name), "crossing", seeds)
        rows.append(summary_row(name, r))
        print(rows[-1], flush=True)
    for m in args.models:
        model = load_policy(m)
        assert isinstance(model, SB3Policy)
        name = f"agent2-cnn {m.parent.name}"
        own = discounted_returns(model, "crossing", seeds)
        rows.append(summary_row(name, own))
        drivers = {
            d: discounted_returns(driver(d), "crossing", seeds, critic=model) for d in DRIVERS
        }
        net_rows.append(network_row(name, own, drivers))
        print(rows[-1], net_rows[-1], flush=True)
    df, nets = pd.DataFrame(rows), pd.DataFrame(net_rows)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    df.to_csv(args.out.with_suffix(".csv"), index=False)
    nets.to_csv(args.out.with_name(args.out.name + "_q.csv"), index=False)
    models = " ".join(map(str, args.models))
    md = [
        "# TruckCrossing-v0: discounted returns (γ = 0.99) on the evaluation episodes",
        "",
        f"Made by `python -m experiments.crossing_returns {models} --episodes {args.episodes} "
        f"--out {args.out}` ({time.perf_counter() - t0:.0f} s). Means over {args.episodes} "
        "evaluation episodes, the same seeds for every row (experiments/crossing_returns.py).",
        "",
        "## The env's reward",
        "",
        "`return`: the discounted sum of the env's reward, decision k weighted by γ^k, nothing "
        "after the episode's end; the four term columns add up to it. `return_as_trained`: "
        "the same with the last decision of a successful episode (the transition the "
        "training's replay rule does not store) replaced by a road that goes on at that "
        "decision's speed v, (v/15 m/s)/(1 − γ).",
        "",
        df.to_markdown(index=False, floatfmt=".3f"),
        "",
        "## The networks' own values",
        "",
        "Per model, its max Q at the first state of its episodes (`q_start`) and at the last "
        "decision of its successful episodes (`q_last_successful`); then the return with that "
        "network's max Q at the last decision's state in place of the last reward, on its own "
        "episodes and on each driver's (the network as critic; collisions keep their "
        "return).",
        "",
        nets.to_markdown(index=False, floatfmt=".1f"),
        "",
    ]
    args.out.with_suffix(".md").write_text("\n".join(md))
    print(f"wrote {args.out}.csv, {args.out}_q.csv and {args.out}.md")


if __name__ == "__main__":
    main()
