"""One lookahead-planner variant on the tuning seeds (docs/baselines.md, "The ceiling search").

Run (from the repository root)::

    python experiments/planner_tuning.py overtake --set search=shield tail=0 near_cost=1
        [--episodes 200] [--seed-base 2000000000]

Evaluates ``LookaheadPlanner("agent2", PlannerParams(horizon=H, **set))`` (H: 8 s on the
highway, 15 s when overtaking, as in ``experiments/baselines.py``; ``--set horizon=...``
overrides it) on ``--episodes`` episodes with seeds ``--seed-base + i``, by default the
tuning seeds, apart from the 1,000 evaluation episodes and the held-out set, and prints one
line: collision-free share, p̃, mean speed, near collisions per episode and the wall time per
decision. ``--set ceiling=1`` starts from :func:`~truck_lanes.envs.ceiling_params` instead of
the defaults. ``--model PATH`` evaluates that saved model under the lookahead shield
(``safety=on``) instead, for the comparison on the same episodes.
``results/planner_tuning.md`` lists the variants tried and their lines.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from typing import Any

from truck_lanes.envs import (
    LookaheadPlanner,
    PlannerParams,
    SafetyLayer,
    ceiling_params,
    evaluate,
)

TUNING_SEED_BASE = 2_000_000_000
HORIZON = {"highway": 8.0, "overtake": 15.0}
"""[s]: the horizons of ``experiments/baselines.py``."""


def parse(pairs: list[str]) -> dict[str, Any]:
    """``name=value`` pairs as the fields' own types (``search``/``stranded`` stay text)."""
    types = {f.name: f.type for f in dataclasses.fields(PlannerParams)}
    out: dict[str, Any] = {}
    for pair in pairs:
        name, _, value = pair.partition("=")
        if name == "ceiling":
            out[name] = value not in ("0", "false", "False")
        elif name not in types:
            raise SystemExit(f"--set {name}: not a PlannerParams field: choose from {list(types)}")
        elif name in ("search", "stranded"):
            out[name] = value
        elif name == "pull_out_at":
            out[name] = tuple(int(v) for v in value.split(",") if v)
        elif value in ("True", "False"):
            out[name] = value == "True"
        else:
            out[name] = float(value)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", choices=sorted(HORIZON))
    ap.add_argument("--set", nargs="*", default=[], help="PlannerParams fields, name=value")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--seed-base", type=int, default=TUNING_SEED_BASE)
    ap.add_argument("--model", default=None, help="a final_model.zip to evaluate instead")
    args = ap.parse_args()
    if args.model:
        from truck_lanes.agents import load_policy

        policy: Any = SafetyLayer(load_policy(args.model), mode="on")
        label = f"{args.model} under the shield"
    else:
        kw = parse(args.set)
        horizon = kw.pop("horizon", HORIZON[args.scenario])
        ceiling = kw.pop("ceiling", False)
        base = ceiling_params(horizon) if ceiling else PlannerParams(horizon=horizon)
        policy = LookaheadPlanner("agent2", dataclasses.replace(base, **kw))
        label = " ".join(args.set) or "(defaults)"
    t0 = time.perf_counter()
    r = evaluate(policy, args.scenario, args.episodes, seed_base=args.seed_base)
    wall = time.perf_counter() - t0
    print(
        f"{args.scenario} {label}: collision-free "
        f"{100 * r.collision_free:.1f} %, p̃ {r.performance_index:.4f}, mean speed "
        f"{r.mean_speed:.2f} m/s, near collisions {r.near_collisions:.3f}/episode, "
        f"{1000 * wall / max(r.episodes.steps, 1):.1f} ms per decision"
    )


if __name__ == "__main__":
    main()
