"""The uncertainty ensemble against DQN, in and out of the training distribution.

Run (from the repository root)::

    python -m experiments.ensemble_report [--episodes 1000] [--runs results/runs_ensemble]
        [--dqn results/runs] [--ood results/ood.csv] [--out results/ensemble]
        [--threshold 0.02] [--thresholds T ...] [--sweep-episodes N] [--cv-episodes N]
        [--seeds 0 1 2] [--group agent2-cnn] [--keep-existing] [--render]

writes ``<out>.csv`` (every evaluation, one row each), ``<out>.md`` and the figures
``<out>/threshold_<case>.png`` (the threshold's trade-off) and ``<out>/cv_standstill.png``
(c_v over one ``standstill`` episode). docs/ensemble.md, "Results", says what each holds.

The ensemble models are ``<runs>/<case>/<group>/seed<k>/final_model.zip`` (as
``experiments.collect_run`` lays them out; a run folder of the training command,
``<group>-ensemble``, is read too), the DQN models those of the committed grid,
``<dqn>/<case>/<group>/seed*/final_model.zip``; ``--group`` is the agent-net, ``agent2-cnn``
by default, whose report goes to ``results/ensemble``, another's to
``results/ensemble_<group>``. An expected ensemble seed (``--seeds``)
without a model is a ``pending`` row of the CSV and the tables, never an error.

Every evaluation goes through :mod:`experiments.ood` (the evaluate command's own code, on
the 1,000 fixed episodes of each variant): the DQN models under ``safety=off``, ``rules``
and ``on``, the ensemble's ``uncertainty=mean`` and ``uncertainty=cv threshold=<t>``. The
DQN rows of ``--ood`` (``results/ood.csv``) with the same model, variant, safety mode and
episode count are reused, not evaluated again. Then, per ensemble model and variant, the
mean-Q policy drives ``--cv-episodes`` episodes recording the c_v of every executed action
(:class:`experiments.ensemble_cv_trend.RecordingPolicy`); the sweep's thresholds are the
points of a 1-2-5 series that span those c_v, from the 5 % quantile in distribution to the
95 % quantile out of it (or ``--thresholds``), and the cv rule is evaluated at each.

``--keep-existing`` keeps the rows of ``<out>.csv`` and evaluates only the missing ones;
``--render`` evaluates nothing but the one episode of the c_v figure and writes the Markdown
and the figures again from ``<out>.csv``.
"""

from __future__ import annotations

import argparse
import math
import shlex
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from experiments import ood, run_dirs
from experiments.ensemble_cv_trend import RecordingPolicy
from experiments.figures import pyplot
from truck_lanes.agents import EnsembleDQN, UncertaintyPolicy, read_model_env_spec
from truck_lanes.envs import ENV_IDS, EVAL_SEED_BASE, VARIANTS, evaluate, make_sim_params
from truck_lanes.sim import TRAIN_VARIANT
from truck_lanes.sim import VARIANTS as VARIANT_DEFS

CASES = ood.OOD_CASES
"""The cases of the report: those with situations outside training."""
GROUP = "agent2-cnn"
"""The default agent-net of the ensemble runs, and of the DQN models they are set against."""
GROUPS = ("agent1-cnn", "agent1-fcnn", "agent2-cnn", "agent2-fcnn")
"""The agent-nets an ensemble report is made for (``--group``)."""
SEEDS = (0, 1, 2)
"""The ensemble runs' training seeds (three per case)."""
PAPER_STEPS = 2_000_000
"""The paper's training length of a CNN agent [steps] (docs/training.md)."""
THRESHOLD = 0.02
"""The cv rule's threshold of the main tables: the author's (Hoel et al. 2020)."""
DQN_SAFETY = ("off", "rules", "on")
"""The DQN models' safety modes: the policy alone, the rule layer, the lookahead shield."""
GRID = (*(round(m * 10.0**e, 6) for e in range(-3, 1) for m in (1, 2, 5)), 10.0)
"""The thresholds a sweep may take: a 1-2-5 series, so that sweeps from different sets of
runs share their points (and their cached rows)."""
QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)
"""The quantiles of c_v per decision kept in the CSV."""
SHARES = (0.01, 0.02, 0.05, 0.1, 0.2)
"""c_v levels whose share of decisions (c_v at most the level) is kept in the CSV."""
MATCH_CF = 0.01
"""Collision-free shares closer than this [-] (one percentage point) count as equal."""
MATCH_PI = 0.01
"""p̃ closer than this [-] counts as equal."""
MOST = 0.5
"""The cv rule "removes most collisions" where it removes more than this share of them."""
KEEP_PI = 0.01
"""A working threshold keeps the `mean` policy's in-distribution p̃ within this share of it."""
FALLBACK_THROUGHOUT = 0.5
"""A rule that falls back in at least this share of in-distribution episodes is flagged."""
PER_MODEL = "cv_model"
"""The label of claim 4's rows: each model's cv rule at its own working threshold."""
SEARCH_EPISODES = 100
"""Episodes searched for the c_v figure's ``standstill`` episode."""
POLICY_NAMES = {
    ("dqn", "off"): "DQN",
    ("dqn", "rules"): "DQN + rules",
    ("dqn", "on"): "DQN + shield",
    ("mean", "off"): "ensemble mean",
    ("cv", "off"): "ensemble cv",
    ("mean", "on"): "ensemble mean + shield",
}
"""Table names of the compared policies, by (label, safety)."""


# --------------------------------------------------------------------------- models and jobs


def ensemble_models(
    root: Path, env: str, seeds: Iterable[int], group: str = GROUP
) -> dict[int, Path | None]:
    """The final ensemble model of each expected seed of ``env``, or None (pending)."""
    out: dict[int, Path | None] = {}
    for seed in seeds:
        out[seed] = None
        for folder in (group, f"{group}-ensemble"):
            path = Path(root) / env / folder / f"seed{seed}" / "final_model.zip"
            if path.is_file():
                out[seed] = path
                break
    return out


def training_steps(model: Path) -> int | None:
    """The steps the run of ``model`` trained for (its ``run.json``), or None if unknown."""
    record = run_dirs.read_run_json(model.parent)
    done = None if record is None else record.get("done_timesteps")
    return None if done is None else int(done)


def training_text(ensembles: dict[str, dict[int, Path | None]]) -> str:
    """The report's statement of how long each ensemble run in it trained."""
    steps = {
        (env, seed): training_steps(model)
        for env, models in ensembles.items()
        for seed, model in models.items()
        if model is not None
    }
    if not steps:
        return ""
    parts = [
        f"{env} seed {seed} {'?' if n is None else f'{n:,}'}" for (env, seed), n in steps.items()
    ]
    note = (
        ""
        if set(steps.values()) == {PAPER_STEPS}
        else f" **Shorter than the paper's {PAPER_STEPS:,} steps where less.**"
    )
    return f"Training steps of the ensemble runs: {'; '.join(parts)}.{note}"


def equal_steps_lines(
    ensembles: dict[str, dict[int, Path | None]], dqn: dict[str, list[Path]]
) -> list[str]:
    """A table of the periodic evaluations at the ensemble runs' length, DQN's beside them.

    Both come from the runs' ``evaluations.csv``: the 1,000 fixed training-distribution
    episodes, the ensemble's mean-Q policy and DQN's greedy one, at the last evaluated step
    of each ensemble run and the same step of every DQN run. So the two are compared at
    equal training where the ensemble trained less than the grid.
    """
    rows = []
    for env, models in ensembles.items():
        for seed, model in models.items():
            csv = None if model is None else model.parent / "evaluations.csv"
            if csv is None or not csv.is_file():
                continue
            own = pd.read_csv(csv).iloc[-1]
            step = int(own["timesteps"])
            theirs = []
            for path in dqn.get(env, []):
                ev = path.parent / "evaluations.csv"
                if ev.is_file():
                    at = pd.read_csv(ev)
                    theirs.append(at[at["timesteps"] == step])
            grid = pd.concat(theirs) if theirs else pd.DataFrame()
            dqn_text = (
                f"{100 * grid['collision_free'].mean():.1f} ± "
                f"{100 * grid['collision_free'].std():.1f} % / "
                f"{grid['performance_index'].mean():.3f} ± "
                f"{grid['performance_index'].std():.3f} ({len(grid)} seeds)"
                if len(grid)
                else "–"
            )
            rows.append(
                f"| {env} | {seed} | {step:,} | {100 * own['collision_free']:.1f} % / "
                f"{own['performance_index']:.3f} | {dqn_text} |"
            )
    if not rows:
        return []
    return [
        "## At equal training steps",
        "",
        "The periodic evaluations of the runs (`evaluations.csv`: the 1,000 fixed episodes of "
        "the training distribution, every 50k steps) at the last step of each ensemble run: "
        "the ensemble's mean-Q policy, and the grid's DQN runs at the same step (mean ± "
        "standard deviation over their seeds). Collision-free / p̃.",
        "",
        "| case | ensemble seed | steps | ensemble `mean` | DQN at the same step |",
        "|---|---|---|---|---|",
        *rows,
        "",
    ]


def dqn_models(root: Path, env: str, group: str = GROUP) -> list[Path]:
    """The committed grid's final DQN models of ``env``, by seed."""
    return sorted(Path(root).glob(f"{env}/{group}/seed*/final_model.zip"))


def cv_label(threshold: float) -> str:
    """The label of the cv rule at ``threshold``: ``cv`` for the main one, else ``cv<t>``."""
    return "cv" if math.isclose(threshold, THRESHOLD) else f"cv{threshold:g}"


def policy_jobs(
    ensembles: dict[str, dict[int, Path | None]],
    dqn: dict[str, list[Path]],
    threshold: float,
    group: str = GROUP,
) -> list[ood.Job]:
    """The main tables' evaluations: DQN under each safety mode, the ensemble's two rules.

    And the ensemble's mean-Q policy under the lookahead shield (``safety=on``), which
    composes with any policy that has Q-values: where the c_v rule cannot see a danger, the
    shield may still refuse it.
    """
    out = []
    for env in CASES:
        for variant in VARIANTS[env]:
            for path in dqn.get(env, []):
                for mode in DQN_SAFETY:
                    out.append(
                        ood.Job(env, variant, "dqn", group, path.parent.name, mode, str(path), ())
                    )
            for seed, model in ensembles.get(env, {}).items():
                if model is None:
                    continue
                for label, mode, extra in (
                    ("mean", "off", ("uncertainty=mean",)),
                    (cv_label(threshold), "off", ("uncertainty=cv", f"threshold={threshold:g}")),
                    ("mean", "on", ("uncertainty=mean",)),
                ):
                    out.append(
                        ood.Job(env, variant, label, group, f"seed{seed}", mode, str(model), extra)
                    )
    return out


def cv_dist_jobs(ensembles: dict[str, dict[int, Path | None]], group: str = GROUP) -> list[ood.Job]:
    """Per ensemble model and variant, the c_v of the mean-Q policy's decisions."""
    return [
        ood.Job(env, variant, "cv_dist", group, f"seed{seed}", "off", str(path), ())
        for env in CASES
        for variant in VARIANTS[env]
        for seed, path in ensembles.get(env, {}).items()
        if path is not None
    ]


def sweep_jobs(
    ensembles: dict[str, dict[int, Path | None]],
    thresholds: Sequence[float],
    threshold: float,
    group: str = GROUP,
) -> list[ood.Job]:
    """The cv rule at every threshold of the sweep but the main one (a main-table row)."""
    return [
        ood.Job(
            env,
            variant,
            cv_label(t),
            group,
            f"seed{seed}",
            "off",
            str(path),
            ("uncertainty=cv", f"threshold={t:g}"),
        )
        for env in CASES
        for variant in VARIANTS[env]
        for seed, path in ensembles.get(env, {}).items()
        if path is not None
        for t in thresholds
        if not math.isclose(t, threshold)
    ]


def pending_rows(
    ensembles: dict[str, dict[int, Path | None]], threshold: float, group: str = GROUP
) -> list[dict[str, Any]]:
    """One ``pending`` row per missing ensemble model, variant and rule."""
    return [
        {
            "env": env,
            "variant": variant,
            "label": label,
            "group": group,
            "seed": f"seed{seed}",
            "safety": "off",
            "status": "pending",
        }
        for env in CASES
        for seed, path in ensembles.get(env, {}).items()
        if path is None
        for variant in VARIANTS[env]
        for label in ("mean", cv_label(threshold))
    ]


def reuse_ood_rows(ood_csv: Path, todo: list[ood.Job], episodes: int) -> list[dict[str, Any]]:
    """The rows of ``ood_csv`` that are DQN jobs of ``todo``: same model and episode count."""
    wanted = {j.key(): j for j in todo if j.label == "dqn"}
    out = []
    for row in ood.read_rows(Path(ood_csv)):
        key = tuple(str(row[k]) for k in ood.KEY)
        job = wanted.get(key)
        if job is None or int(row["n_episodes"]) != episodes or str(row["policy"]) != job.policy:
            continue
        out.append({**row, "source": str(ood_csv)})
    return out


def threshold_of(extra: str) -> float:
    """The ``threshold=`` of a row's evaluate fields, NaN if none."""
    for word in shlex.split(str(extra)):
        if word.startswith("threshold="):
            return float(word.partition("=")[2])
    return math.nan


def sweep_thresholds(frame: pd.DataFrame, grid: Sequence[float] = GRID) -> list[float]:
    """The points of ``grid`` from the c_v the runs take: in distribution to out of it.

    From the largest point at most the smallest 5 % quantile of c_v in distribution to the
    smallest point at least the largest 95 % quantile out of it (over runs and variants).
    """
    rows = frame[(frame["label"] == "cv_dist") & (frame.get("status", "done") != "pending")]
    if rows.empty:
        return []
    q_lo = pd.to_numeric(rows.loc[rows["variant"] == TRAIN_VARIANT, "cv_q05"]).min()
    q_hi = pd.to_numeric(rows.loc[rows["variant"] != TRAIN_VARIANT, "cv_q95"]).max()
    if not np.isfinite(q_lo):
        q_lo = pd.to_numeric(rows["cv_q05"]).min()
    if not np.isfinite(q_hi):
        q_hi = pd.to_numeric(rows["cv_q95"]).max()
    lo = max([g for g in grid if g <= q_lo], default=grid[0])
    hi = min([g for g in grid if g >= q_hi], default=grid[-1])
    return [g for g in grid if lo <= g <= hi]


# --------------------------------------------------------------------------- evaluations


def cv_dist_row(job: ood.Job, episodes: int) -> dict[str, Any]:
    """The mean-Q policy on ``episodes`` episodes; c_v of its decisions, as quantiles."""
    model = EnsembleDQN.load(job.policy, device="cpu")
    spec = read_model_env_spec(Path(job.policy))
    params = make_sim_params(job.env, spec.sim if spec else None, job.variant)
    policy = RecordingPolicy(model)
    result = evaluate(policy, job.env, episodes, sim=params)
    cv = np.concatenate(policy.cvs)
    row: dict[str, Any] = {
        **dict(zip(ood.KEY, job.key(), strict=True)),
        "policy": job.policy,
        "extra": "",
        "agent": result.agent,
        "n_episodes": result.n_episodes,
        "collision_free": result.collision_free,
        "performance_index": result.performance_index,
        "wall_time": result.wall_time,
        "decisions": len(cv),
    }
    for q in QUANTILES:
        row[f"cv_q{round(100 * q):02d}"] = float(np.quantile(cv, q))
    for level in SHARES:
        row[f"cv_le_{level:g}"] = float(np.mean(cv <= level))
    return row


def standstill_trace(path: Path, threshold: float, search: int = SEARCH_EPISODES) -> dict[str, Any]:
    """c_v per decision of the cv rule in one ``standstill`` episode, with the fallbacks.

    The episode is the first of the ``search`` evaluation episodes in which the mean-Q policy
    crashes and the cv rule falls back and does not; else the first in which the cv rule
    falls back; else the first.
    """
    import gymnasium as gym

    model = EnsembleDQN.load(path, device="cpu")
    spec = read_model_env_spec(path)
    sim = spec.sim if spec else {}
    params = make_sim_params("highway", sim, "standstill")
    mean_rule = UncertaintyPolicy(model, "mean")
    cv_rule = UncertaintyPolicy(model, "cv", threshold)
    r_mean = evaluate(mean_rule, "highway", search, sim=params)
    r_cv = evaluate(cv_rule, "highway", search, sim=params)
    crash_mean = r_mean.episodes.collided | r_mean.episodes.off_road
    crash_cv = r_cv.episodes.collided | r_cv.episodes.off_road
    fell_back = cv_rule.fallbacks[:search] > 0
    for rule, pick in (
        (
            "the first in which the mean-Q policy crashes and the cv rule falls back and does not",
            crash_mean & ~crash_cv & fell_back,
        ),
        ("the first in which the cv rule falls back", fell_back),
        ("the first (the cv rule falls back in none)", np.ones(search, dtype=bool)),
    ):
        if pick.any():
            index, why = int(np.argmax(pick)), rule
            break
    seed = EVAL_SEED_BASE + index
    kwargs: dict[str, Any] = {"sim": sim} if sim else {}
    env = gym.make(ENV_IDS["highway"], agent=cv_rule.agent, variant="standstill", **kwargs)
    time, cv, fallback, gap = [], [], [], []
    try:
        obs, info = env.reset(seed=seed)
        bsim, rows = env.unwrapped.sim, np.zeros(1, dtype=np.int64)  # type: ignore[attr-defined]
        # The generator puts the stopped car first among the surrounding cars.
        stopped = bsim.vehicle(0, 1)
        half = 0.5 * (params.truck.length + params.car.length)
        has_gap = abs(stopped.speed) < 1e-9
        done = False
        while not done:
            action = cv_rule.act(obs[None], bsim, rows)
            obs, _, terminated, truncated, info = env.step(int(action[0]))
            time.append(float(info["time"]))
            cv.append(float(cv_rule.last_cv[0]))
            fallback.append(bool(cv_rule.last_fallback[0]))
            gap.append(bsim.vehicle(0, 1).x - bsim.ego_centre(0) - half if has_gap else math.nan)
            done = terminated or truncated
    finally:
        env.close()
    return {
        "model": str(path),
        "seed": seed,
        "index": index,
        "why": why,
        "time": np.array(time),
        "cv": np.array(cv),
        "fallback": np.array(fallback),
        "gap": np.array(gap),
        "collision": bool(info["collision"]),
        "off_road": bool(info["off_road"]),
        "distance": float(info["distance"]),
        "mean_crashed": bool(crash_mean[index]),
        "search": search,
        "threshold": threshold,
    }


# --------------------------------------------------------------------------- summaries


def numeric(frame: pd.DataFrame) -> pd.DataFrame:
    """``frame`` with its figure columns as numbers (the CSV is read as text where empty).

    A frame of pending rows only gets the columns the report reads, empty.
    """
    out = frame.copy()
    for col in (*ood.KEY, "policy", "extra", "n_episodes", "collision_free", "performance_index"):
        if col not in out.columns:
            out[col] = math.nan
    for col in out.columns:
        if col not in (*ood.KEY, "policy", "extra", "agent", "status", "source"):
            out[col] = pd.to_numeric(out[col], errors="coerce")
    for col in ("n_episodes", "collisions", "off_road", "decisions"):
        if col in out.columns:  # counts, empty in the pending rows
            out[col] = out[col].round().astype("Int64")
    if "status" not in out.columns:
        out["status"] = "done"
    out["status"] = out["status"].replace("", "done").fillna("done")
    return out


def summary(
    frame: pd.DataFrame, env: str, variant: str, label: str, safety: str = "off"
) -> dict[str, Any] | None:
    """One policy on one variant over its seeds; None if no seed is evaluated.

    ``failures`` are the episodes that end in a collision or off the road (what
    collision-free counts), per seed on average and per 1,000 episodes.
    """
    rows = frame[
        (frame["env"] == env)
        & (frame["variant"] == variant)
        & (frame["label"] == label)
        & (frame["safety"] == safety)
        & (frame["status"] == "done")
    ]
    if rows.empty:
        return None
    cf = rows["collision_free"].to_numpy(dtype=float)
    out: dict[str, Any] = {
        "seeds": len(rows),
        "collision_free": float(cf.mean()),
        "collision_free_sd": float(cf.std(ddof=1)) if len(cf) > 1 else math.nan,
        "worst": float(cf.min()),
        "failures_per_1000": float(np.mean(1000.0 * (1.0 - cf))),
        "performance_index": float(rows["performance_index"].mean()),
        "performance_index_sd": (
            float(rows["performance_index"].std(ddof=1)) if len(rows) > 1 else math.nan
        ),
        "rows": rows,
    }
    for col in (
        "fallbacks_per_episode",
        "episodes_with_fallback",
        "max_cv",
        "median_episode_max_cv",
        "reached_d_max",
        "interventions",
    ):
        if col in rows.columns:
            out[col] = float(rows[col].max() if col == "max_cv" else rows[col].mean())
    return out


def pending_runs(frame: pd.DataFrame) -> list[tuple[str, str]]:
    """The (case, seed) of every pending ensemble run."""
    rows = frame[frame["status"] == "pending"]
    return sorted({(str(e), str(s)) for e, s in zip(rows["env"], rows["seed"], strict=True)})


def _pct(x: float, sd: float = math.nan) -> str:
    return f"{100 * x:.1f}" + (f" ± {100 * sd:.1f}" if np.isfinite(sd) else "")


def _num(x: float, sd: float = math.nan, digits: int = 3) -> str:
    return f"{x:.{digits}f}" + (f" ± {sd:.{digits}f}" if np.isfinite(sd) else "")


def compare(ens: dict[str, Any], ref: dict[str, Any]) -> str:
    """``beats``, ``matches`` or ``falls short of``: collision-free and p̃, within tolerances."""
    d_cf = ens["collision_free"] - ref["collision_free"]
    d_pi = ens["performance_index"] - ref["performance_index"]
    if d_cf < -MATCH_CF or d_pi < -MATCH_PI:
        return "falls short of"
    if d_cf > MATCH_CF or d_pi > MATCH_PI:
        return "beats"
    return "matches"


def claims(frame: pd.DataFrame, threshold: float) -> list[str]:
    """The author's two claims, checked on the numbers of ``frame``: Markdown lines."""
    cv = cv_label(threshold)
    lines = [
        "### 1. In distribution, the ensemble matches or beats DQN",
        "",
        f"Matching means within {100 * MATCH_CF:g} percentage point of collision-free and "
        f"{MATCH_PI:g} of p̃ (means over seeds); beating, above one of them and not below the "
        "other.",
        "",
    ]
    verdicts: list[bool] = []
    for env in CASES:
        dqn = summary(frame, env, TRAIN_VARIANT, "dqn")
        for label, name in (("mean", "`mean`"), (cv, f"`cv` (threshold {threshold:g})")):
            ens = summary(frame, env, TRAIN_VARIANT, label)
            if ens is None or dqn is None:
                lines.append(
                    f"- {env}, {name}: pending (no evaluated {'ensemble' if dqn else 'DQN'} model)."
                )
                continue
            verdict = compare(ens, dqn)
            if label == "mean":
                verdicts.append(verdict != "falls short of")
            lines.append(
                f"- {env}, {name} ({_seeds(ens['seeds'])}): collision-free "
                f"{_pct(ens['collision_free'])} %, p̃ {ens['performance_index']:.3f}, against "
                f"DQN's {_pct(dqn['collision_free'])} %, {dqn['performance_index']:.3f} "
                f"({_seeds(dqn['seeds'])}): it **{verdict}** DQN."
            )
    lines += ["", _verdict(verdicts, "the `mean` policy matches or beats DQN in each case"), ""]
    lines += [
        "### 2. Out of distribution, the cv rule removes most collisions",
        "",
        "Collisions here are the episodes that end in a collision or off the road (what "
        "collision-free counts), per 1,000 episodes, averaged over seeds. Most means more than "
        f"{100 * MOST:.0f} % of those of the ensemble's `mean` policy, the same networks "
        "without the rule; DQN's are given beside them.",
        "",
    ]
    verdicts = []
    nothing = 0
    for env in CASES:
        lines += _throughout(frame, env, threshold)
        nothing += _removals(frame, env, cv, lines, verdicts)
    what = "the cv rule removes most of the `mean` policy's collisions in each variant"
    lines += ["", _verdict(verdicts, what, nothing), ""]
    return lines


def _throughout(frame: pd.DataFrame, env: str, threshold: float) -> list[str]:
    """A flag where the cv rule at ``threshold`` falls back in most in-distribution episodes.

    There the rule is the fallback driver almost throughout, so what it does out of
    distribution measures the fallback, not a detection of the unfamiliar.
    """
    rule = summary(frame, env, TRAIN_VARIANT, cv_label(threshold))
    if rule is None:
        return []
    share = rule.get("episodes_with_fallback", math.nan)
    if not (np.isfinite(share) and share >= FALLBACK_THROUGHOUT):
        return []
    return [
        f"- {env}: at {threshold:g} the cv rule falls back in {100 * share:.0f} % of the "
        f"in-distribution episodes ({rule['fallbacks_per_episode']:.1f} decisions per "
        "episode): it drives as the fallback almost throughout, so its figures below are "
        "the fallback's, not a detection of the unfamiliar."
    ]


def _removals(
    frame: pd.DataFrame, env: str, cv: str, lines: list[str], verdicts: list[bool]
) -> int:
    """Claim 2's line per variant of ``env`` for the rule ``cv``; the variants without any."""
    nothing = 0
    for variant in VARIANTS[env][1:]:
        mean = summary(frame, env, variant, "mean")
        rule = summary(frame, env, variant, cv)
        dqn = summary(frame, env, variant, "dqn")
        if mean is None or rule is None:
            lines.append(f"- {env} `{variant}`: pending (no evaluated ensemble model).")
            continue
        base, left = mean["failures_per_1000"], rule["failures_per_1000"]
        vs_dqn = ""
        if dqn is not None:
            vs_dqn = f"; DQN: {dqn['failures_per_1000']:.1f}"
            if dqn["failures_per_1000"] > 0:
                vs_dqn += (
                    f" (the cv rule has {100 * left / dqn['failures_per_1000']:.0f} % of them)"
                )
        if base == 0:
            text = "the `mean` policy has none to remove"
            if left > 0:
                text += f", and the cv rule adds {left:.1f}: **not most**"
                verdicts.append(False)
            else:
                nothing += 1
        else:
            removed = 1.0 - left / base
            holds = removed > MOST
            verdicts.append(holds)
            text = (
                f"the cv rule {'removes' if removed >= 0 else 'adds'} "
                f"{100 * abs(removed):.0f} % of them: " + ("**most**" if holds else "**not most**")
            )
        lines.append(
            f"- {env} `{variant}` ({_seeds(rule['seeds'])}): `mean` {base:.1f}, `cv` "
            f"{left:.1f}{vs_dqn}; {text}."
        )
    return nothing


def working_threshold(frame: pd.DataFrame, env: str, thresholds: Sequence[float]) -> float | None:
    """The smallest threshold at which the cv rule keeps the `mean` policy's driving.

    Chosen on the in-distribution rows alone: collision-free at most ``MATCH_CF`` below the
    `mean` policy's and p̃ at most ``KEEP_PI`` (relative) below it. None if no threshold of
    ``thresholds`` with evaluated rows does.
    """
    mean = summary(frame, env, TRAIN_VARIANT, "mean")
    if mean is None:
        return None
    for t in sorted(thresholds):
        rule = summary(frame, env, TRAIN_VARIANT, cv_label(t))
        if rule is None:
            continue
        if (
            rule["collision_free"] >= mean["collision_free"] - MATCH_CF
            and rule["performance_index"] >= (1.0 - KEEP_PI) * mean["performance_index"]
        ):
            return t
    return None


def _kept_line(
    env: str, threshold: str, rule: dict[str, Any], mean: dict[str, Any], mean_name: str
) -> str:
    """A case's line of claims 3 and 4: the cv rule in distribution beside the `mean` policy."""
    return (
        f"- {env}: {threshold}; in distribution the cv rule is collision-free in "
        f"{_pct(rule['collision_free'])} % at p̃ {rule['performance_index']:.3f} "
        f"({rule.get('fallbacks_per_episode', math.nan):.2f} fallbacks per episode), the "
        f"{mean_name} in {_pct(mean['collision_free'])} % at "
        f"{mean['performance_index']:.3f}."
    )


def working_claims(frame: pd.DataFrame, thresholds: Sequence[float]) -> list[str]:
    """Claim 2 again, at each case's :func:`working_threshold`: Markdown lines."""
    lines = [
        "### 3. At a threshold that keeps the in-distribution driving",
        "",
        "A threshold is a property of the reward scale and the networks. Here, per case, the "
        "smallest threshold of the sweep at which the cv rule keeps the `mean` policy's "
        f"in-distribution result (collision-free within {100 * MATCH_CF:g} percentage point, "
        f"p̃ within {100 * KEEP_PI:g} %) is chosen from the in-distribution rows alone, and "
        "the variants outside it are read at that threshold.",
        "",
    ]
    verdicts: list[bool] = []
    nothing = 0
    for env in CASES:
        t = working_threshold(frame, env, thresholds)
        if t is None:
            lines.append(f"- {env}: no threshold of the sweep keeps it (or none evaluated).")
            continue
        rule = summary(frame, env, TRAIN_VARIANT, cv_label(t))
        mean = summary(frame, env, TRAIN_VARIANT, "mean")
        assert rule is not None and mean is not None
        lines.append(_kept_line(env, f"threshold {t:g}", rule, mean, "`mean` policy"))
        nothing += _removals(frame, env, cv_label(t), lines, verdicts)
    what = "at a threshold that keeps the in-distribution driving, the cv rule removes most"
    lines += ["", _verdict(verdicts, what + " of the `mean` policy's collisions", nothing), ""]
    return lines


def model_thresholds(
    frame: pd.DataFrame, env: str, thresholds: Sequence[float]
) -> dict[str, float | None]:
    """Per ensemble seed of ``env``, its own :func:`working_threshold` (None if none keeps it).

    The seeds' spreads differ in scale, so one threshold per case may fall back throughout
    for one seed and never for another; here each model's threshold is chosen on its own
    in-distribution rows, by the same rule.
    """
    ens = frame[(frame["env"] == env) & (frame["label"] != "dqn") & (frame["status"] == "done")]
    seeds = sorted(set(ens.loc[ens["label"] == "mean", "seed"].astype(str)))
    return {s: working_threshold(ens[ens["seed"] == s], env, thresholds) for s in seeds}


def per_model_frame(frame: pd.DataFrame, env: str, chosen: dict[str, float | None]) -> pd.DataFrame:
    """The rows of ``env`` for claim 4, each model's cv rule relabelled :data:`PER_MODEL`.

    DQN's rows, and per seed with a threshold in ``chosen`` its `mean` rows and its cv rows
    at that threshold. A seed without a working threshold drops out of both ensemble
    policies, so that the two are compared on the same models.
    """
    rows = frame[frame["env"] == env]
    parts = [rows[rows["label"] == "dqn"]]
    for seed, t in chosen.items():
        if t is None:
            continue
        mine = rows[(rows["seed"] == seed) & (rows["label"] != "dqn")]
        parts.append(mine[mine["label"] == "mean"])
        rule = mine[mine["label"] == cv_label(t)].copy()
        rule["label"] = PER_MODEL
        parts.append(rule)
    return pd.concat(parts, ignore_index=True)


def model_claims(frame: pd.DataFrame, thresholds: Sequence[float]) -> list[str]:
    """Claim 2 again, at each model's own working threshold: Markdown lines."""
    lines = [
        "### 4. At a threshold chosen per model",
        "",
        "The same choice as in 3., made for each ensemble model on its own in-distribution "
        "rows; each model is then read outside the distribution at its own threshold, and "
        "the figures are means over the models that have one.",
        "",
    ]
    verdicts: list[bool] = []
    nothing = 0
    for env in CASES:
        chosen = model_thresholds(frame, env, thresholds)
        if not chosen:
            lines.append(f"- {env}: pending (no evaluated ensemble model).")
            continue
        named = ", ".join(
            f"{seed} {'none' if t is None else f'{t:g}'}" for seed, t in chosen.items()
        )
        sub = per_model_frame(frame, env, chosen)
        rule = summary(sub, env, TRAIN_VARIANT, PER_MODEL)
        mean = summary(sub, env, TRAIN_VARIANT, "mean")
        if rule is None or mean is None:
            lines.append(f"- {env}: thresholds {named}: no model has one.")
            continue
        lines.append(
            _kept_line(env, f"thresholds {named}", rule, mean, "`mean` policy of the same models")
        )
        nothing += _removals(sub, env, PER_MODEL, lines, verdicts)
    what = "at each model's own working threshold, the cv rule removes most"
    lines += ["", _verdict(verdicts, what + " of the `mean` policy's collisions", nothing), ""]
    return lines


def _seeds(n: int) -> str:
    return f"{n} seed" + ("s" if n != 1 else "")


def _verdict(verdicts: list[bool], what: str, nothing: int = 0) -> str:
    """The claim's verdict over the cases or variants that test it."""
    if not verdicts:
        if nothing:
            return f"**Found: not tested** ({what}: no collisions to remove)."
        return f"**Found: pending** ({what}: no runs evaluated yet)."
    tested = f"{len(verdicts)} tested" + (f", {nothing} without collisions" if nothing else "")
    if all(verdicts):
        return f"**Found: holds** ({what}; {tested})."
    return f"**Found: does not hold** ({what}; not in {verdicts.count(False)} of {tested})."


def pending_text(frame: pd.DataFrame, n_expected: int) -> str:
    """The report's statement of the runs it has and the runs still to come."""
    pending = pending_runs(frame)
    if not pending:
        return f"All {n_expected} ensemble runs are in."
    names = ", ".join(f"{env} {seed}" for env, seed in pending)
    return (
        f"**Pending: {len(pending)} of {n_expected} runs** ({names}): their rows are marked "
        "`pending` and the claims are checked on the runs that are in."
    )


def policy_table(
    frame: pd.DataFrame, env: str, variant: str, policies: Sequence[tuple[str, str]]
) -> str:
    """A Markdown table of ``policies`` (label, safety) on one variant."""
    table = []
    pending = frame[(frame["env"] == env) & (frame["status"] == "pending")]
    for label, safety in policies:
        name = POLICY_NAMES.get((label, safety), label)
        s = summary(frame, env, variant, label, safety)
        waiting = pending[(pending["label"] == label) & (pending["variant"] == variant)]
        seeds_waiting = ", ".join(sorted(waiting["seed"].astype(str)))
        if s is None:
            table.append(
                {
                    "policy": name,
                    "seeds": "pending" + (f" ({seeds_waiting})" if seeds_waiting else ""),
                }
            )
            continue
        seeds = str(s["seeds"]) + (f" (pending: {seeds_waiting})" if seeds_waiting else "")
        fb = s.get("fallbacks_per_episode", math.nan)
        table.append(
            {
                "policy": name,
                "seeds": seeds,
                "collision-free %": _pct(s["collision_free"], s["collision_free_sd"]),
                "worst seed %": f"{100 * s['worst']:.1f}",
                "collisions / 1000 ep.": f"{s['failures_per_1000']:.1f}",
                "p̃": _num(s["performance_index"], s["performance_index_sd"]),
                "reached d_max %": _pct(s.get("reached_d_max", math.nan)),
                "fallbacks / ep.": f"{fb:.2f}" if np.isfinite(fb) else "",
                "episodes with a fallback %": (
                    _pct(s["episodes_with_fallback"]) if np.isfinite(fb) else ""
                ),
                "largest c_v (median ep.)": (
                    f"{s['median_episode_max_cv']:.3f}"
                    if np.isfinite(s.get("median_episode_max_cv", math.nan))
                    else ""
                ),
                "largest c_v": f"{s['max_cv']:.3f}"
                if np.isfinite(s.get("max_cv", math.nan))
                else "",
            }
        )
    return pd.DataFrame(table).fillna("").to_markdown(index=False)


def cv_table(frame: pd.DataFrame, env: str) -> str:
    """c_v of the mean-Q policy's decisions per variant (medians over seeds)."""
    rows = frame[
        (frame["env"] == env) & (frame["label"] == "cv_dist") & (frame["status"] == "done")
    ]
    table = []
    for variant in VARIANTS[env]:
        g = rows[rows["variant"] == variant]
        if g.empty:
            continue
        entry: dict[str, Any] = {
            "variant": variant,
            "seeds": len(g),
            "decisions": int(g["decisions"].sum()),
        }
        for q in QUANTILES:
            col = f"cv_q{round(100 * q):02d}"
            entry[f"{round(100 * q)} %"] = f"{g[col].median():.3f}"
        for level in SHARES:
            entry[f"≤ {level:g}"] = f"{100 * g[f'cv_le_{level:g}'].median():.1f} %"
        table.append(entry)
    return pd.DataFrame(table).to_markdown(index=False) if table else ""


# --------------------------------------------------------------------------- figures


def threshold_figure(frame: pd.DataFrame, env: str, threshold: float, path: Path) -> bool:
    """Collision-free and p̃ of the cv rule against its threshold, one column per variant."""
    done = frame[(frame["env"] == env) & (frame["status"] == "done")]
    rules = done[done["label"].astype(str).str.match(r"^cv(\d|$)")].copy()
    if rules.empty:
        return False
    rules["threshold"] = [threshold_of(e) for e in rules["extra"]]
    plt = pyplot()
    variants = VARIANTS[env]
    fig, axes = plt.subplots(
        2, len(variants), figsize=(4.2 * len(variants), 6.4), squeeze=False, sharex=True
    )
    for col, variant in enumerate(variants):
        g = rules[rules["variant"] == variant].groupby("threshold")
        for row, (metric, name) in enumerate(
            (("collision_free", "collision-free"), ("performance_index", "p̃"))
        ):
            ax = axes[row][col]
            stats = g[metric].agg(["mean", "min", "max"]).sort_index()
            ax.plot(
                stats.index, stats["mean"], "o-", color="C0", label="ensemble cv (mean over seeds)"
            )
            ax.fill_between(stats.index, stats["min"], stats["max"], color="C0", alpha=0.2, lw=0)
            for label, style, color in (("mean", "--", "C1"), ("dqn", ":", "C2")):
                s = summary(frame, env, variant, label)
                if s is not None:
                    ax.axhline(s[metric], ls=style, color=color, label=POLICY_NAMES[(label, "off")])
            ax.axvline(threshold, color="0.5", lw=0.8)
            ax.set_xscale("log")
            ax.grid(alpha=0.3)
            if row == 0:
                what = (
                    VARIANT_DEFS[variant].name
                    if variant in VARIANT_DEFS
                    else "train (in distribution)"
                )
                ax.set_title(what)
            else:
                ax.set_xlabel("threshold on c_v")
            if col == 0:
                ax.set_ylabel(name)
    axes[0][0].legend(fontsize=8, loc="lower right")
    fig.suptitle(f"{env}: the cv rule's threshold (grey: {threshold:g}); band: min-max over seeds")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def trace_figure(trace: dict[str, Any], threshold: float, path: Path) -> None:
    """c_v of the executed action per decision, the threshold, the fallbacks, the gap."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8.0, 4.0))
    t, cv, fb = trace["time"], trace["cv"], trace["fallback"]
    ax.plot(t, cv, "-", color="C0", lw=1.2, label="c_v of the executed action")
    ax.plot(t[fb], cv[fb], "v", color="C3", ms=5, label="fallback (no action under the threshold)")
    ax.axhline(threshold, color="0.3", ls="--", lw=1.0, label=f"threshold {threshold:g}")
    if fb.any():
        ax.axvline(t[np.argmax(fb)], color="C3", lw=0.8, alpha=0.6, label="first fallback")
    ax.set_yscale("log")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("c_v")
    ax.grid(alpha=0.3)
    handles, labels = ax.get_legend_handles_labels()
    if np.isfinite(trace["gap"]).any():
        ax2 = ax.twinx()
        ax2.plot(t, trace["gap"], color="C2", lw=1.0, alpha=0.8)
        ax2.set_ylabel("distance to the stopped car [m]", color="C2")
        handles.append(ax2.lines[0])
        labels.append("distance to the stopped car")
    ax.legend(handles, labels, fontsize=8, loc="best")
    end = "collision" if trace["collision"] else "off road" if trace["off_road"] else "no collision"
    ax.set_title(f"standstill, episode seed {trace['seed']}: {end}, {int(fb.sum())} fallbacks")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


# --------------------------------------------------------------------------- the report


def render_md(
    frame: pd.DataFrame,
    command: str,
    *,
    threshold: float,
    thresholds: Sequence[float],
    n_expected: int,
    figures: dict[str, str],
    trace: dict[str, Any] | None,
    ood_csv: str,
    training: str = "",
    equal_steps: Sequence[str] = (),
    group: str = GROUP,
) -> str:
    """``<out>.md`` from the rows of ``<out>.csv``.

    ``training``: :func:`training_text`; ``equal_steps``: :func:`equal_steps_lines`;
    ``group``: the agent-net of the ensemble and the DQN models.
    """
    name = group_name(group)
    cv = cv_label(threshold)
    done = frame[frame["status"] == "done"]
    wall = (
        float(pd.to_numeric(done.get("wall_time"), errors="coerce").fillna(0).sum())
        if len(done)
        else 0.0
    )
    n_eps = sorted({int(n) for n in done.loc[done["label"] != "cv_dist", "n_episodes"].dropna()})
    reused = int((done.get("source", pd.Series(dtype=str)).astype(str) == ood_csv).sum())
    lines = [
        "# The uncertainty ensemble against DQN, in and out of distribution",
        "",
        f"Made by `{command}` ({wall / 60:.0f} min of evaluation in all, the reused rows' "
        f"included). {pending_text(frame, n_expected)}",
        "",
        *([training, ""] if training else []),
        f"The ensemble is {name}, K = 10 randomized-prior members (docs/ensemble.md); DQN "
        f"is {name} of the committed grid (results/runs). Each row is evaluated on the "
        f"same fixed episodes of its variant ({', '.join(f'{n:,}' for n in n_eps) or '–'} per "
        "row), through the evaluate command's code: `mean` is `uncertainty=mean`, `cv` is "
        f"`uncertainty=cv threshold={threshold:g}` (the author's threshold) with its IDM "
        "fallback, `DQN + rules` and `DQN + shield` are the DQN models under `safety=rules` "
        "and `safety=on`, `ensemble mean + shield` the `mean` policy under `safety=on`. "
        "Figures are means ± standard deviations over the training seeds; "
        "collisions per 1,000 episodes count the episodes that end in a collision or off the "
        "road, averaged over seeds. A fallback is a decision with no action under the "
        "threshold; `largest c_v` is the largest c_v of the highest-mean action in an episode "
        "(its median over episodes, and its largest over all).",
        "",
    ]
    if reused:
        lines += [
            f"{reused} DQN rows are reused from `{ood_csv}` (made by `python -m experiments.ood`,"
            " the same models, variants, safety modes and episodes); the others were evaluated "
            "here.",
            "",
        ]
    lines += ["## The author's claims, as found", "", *claims(frame, threshold)]
    lines += working_claims(frame, thresholds)
    lines += model_claims(frame, thresholds)
    policies = [("dqn", "off"), ("dqn", "on"), ("mean", "off"), (cv, "off"), ("mean", "on")]
    lines += ["## In distribution", ""]
    for env in CASES:
        lines += [f"### {env}", "", policy_table(frame, env, TRAIN_VARIANT, policies), ""]
    lines += list(equal_steps)
    lines += ["## Out of distribution", ""]
    ood_policies = [
        ("dqn", "off"),
        ("dqn", "rules"),
        ("dqn", "on"),
        ("mean", "off"),
        (cv, "off"),
        ("mean", "on"),
    ]
    for env in CASES:
        for variant in VARIANTS[env][1:]:
            what = VARIANT_DEFS[variant].summary
            lines += [
                f"### {env} `{variant}`: {what}",
                "",
                policy_table(frame, env, variant, ood_policies),
                "",
            ]
    lines += [
        "## c_v of the decisions, in and out of distribution",
        "",
        "The mean-Q policy's executed actions: quantiles of their c_v and the share of "
        "decisions at most each level (medians over seeds). A decision of the cv rule falls "
        "back where the highest-mean action's c_v is above the threshold and no other action's "
        "is at most it.",
        "",
    ]
    for env in CASES:
        table = cv_table(frame, env)
        lines += [f"### {env}", "", table or "pending", ""]
    lines += ["## The threshold's trade-off", ""]
    if thresholds:
        lines += [
            f"The cv rule at the thresholds {', '.join(f'{t:g}' for t in thresholds)}: the "
            "points of a 1-2-5 series from the 5 % quantile of c_v in distribution to the 95 % "
            "quantile out of it (the table above). Dashed: the `mean` policy; dotted: DQN; "
            "grey: the main threshold.",
            "",
        ]
        for env in CASES:
            if env in figures:
                lines += [f"![{env}]({figures[env]})", ""]
    else:
        lines += ["pending (no ensemble model yet)", ""]
    lines += ["## c_v over one `standstill` episode", ""]
    if trace is not None:
        end = (
            "collides"
            if trace["collision"]
            else "leaves the road"
            if trace["off_road"]
            else "ends without a collision"
        )
        lines += [
            f"Model `{trace['model']}`, cv rule at {trace['threshold']:g}"
            + (
                " (this model's working threshold, claim 4)"
                if trace.get("own_threshold")
                else " (the main threshold: no threshold of the sweep keeps this model's driving)"
            )
            + ". The episode is the evaluation "
            f"episode of seed {trace['seed']}, of the first {trace['search']} evaluation "
            f"episodes {trace['why']} (the `mean` policy "
            f"{'crashes' if trace['mean_crashed'] else 'does not crash'} in it). The cv rule "
            f"falls back at {int(trace['fallback'].sum())} of "
            f"{len(trace['cv'])} decisions and {end} after {trace['distance']:.0f} m. The "
            "distance to the stopped car is bumper to bumper along the road, as the scenario "
            "generator measures it.",
            "",
            f"![c_v over a standstill episode]({figures['trace']})",
            "",
        ]
    else:
        lines += ["pending (no highway ensemble model yet)", ""]
    return "\n".join(lines)


def group_name(group: str) -> str:
    """The agent-net as the docs write it: ``agent1-cnn`` is ``Agent1-CNN``."""
    agent, _, net = group.partition("-")
    return f"{agent.capitalize()}-{net.upper()}"


def default_out(group: str) -> Path:
    """Where the report of ``group`` goes: ``results/ensemble`` for :data:`GROUP`."""
    return Path("results/ensemble" if group == GROUP else f"results/ensemble_{group}")


def expected_episodes(
    label: str, episodes: int, cv_episodes: int, sweep_episodes: int, threshold: float
) -> int:
    """How many episodes this command evaluates a row of ``label`` on."""
    if label == "cv_dist":
        return cv_episodes
    if label in ("dqn", "mean", cv_label(threshold)):
        return episodes
    return sweep_episodes


def main(argv: Sequence[str] | None = None) -> None:
    """Evaluate what is missing, then write ``<out>.csv``, ``<out>.md`` and the figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--episodes", type=int, default=1000, help="episodes per row of the main tables"
    )
    ap.add_argument("--runs", type=Path, default=Path("results/runs_ensemble"))
    ap.add_argument("--dqn", type=Path, default=Path("results/runs"))
    ap.add_argument("--ood", type=Path, default=Path("results/ood.csv"), help="DQN rows to reuse")
    ap.add_argument(
        "--group",
        default=GROUP,
        choices=GROUPS,
        help="the agent-net of the ensemble runs and of the DQN models set against them",
    )
    ap.add_argument(
        "--out",
        type=Path,
        default=None,
        help="default: results/ensemble for agent2-cnn, else results/ensemble_<group>",
    )
    ap.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS))
    ap.add_argument("--threshold", type=float, default=THRESHOLD)
    ap.add_argument("--thresholds", type=float, nargs="+", default=None, help="the sweep's")
    ap.add_argument("--sweep-episodes", type=int, default=None, help="default: --episodes")
    ap.add_argument("--cv-episodes", type=int, default=None, help="default: min(200, --episodes)")
    ap.add_argument("--keep-existing", action="store_true")
    ap.add_argument("--render", action="store_true")
    args = ap.parse_args(argv)
    args.out = args.out or default_out(args.group)
    argv = list(sys.argv[1:] if argv is None else argv)
    sweep_episodes = args.sweep_episodes or args.episodes
    cv_episodes = args.cv_episodes or min(200, args.episodes)
    csv_path, md_path, fig_dir = args.out.with_suffix(".csv"), args.out.with_suffix(".md"), args.out
    words = [a for a in argv if a not in ("--keep-existing", "--render")]
    command = " ".join(["python -m experiments.ensemble_report", *(shlex.quote(a) for a in words)])

    group = args.group
    ensembles = {env: ensemble_models(args.runs, env, args.seeds, group) for env in CASES}
    dqn = {env: dqn_models(args.dqn, env, group) for env in CASES}
    n_expected = len(CASES) * len(args.seeds)
    present = sum(p is not None for m in ensembles.values() for p in m.values())
    print(
        f"ensemble runs: {present} of {n_expected} under {args.runs}; DQN models: "
        f"{sum(len(v) for v in dqn.values())} under {args.dqn}",
        file=sys.stderr,
    )

    rows = (
        [r for r in ood.read_rows(csv_path) if r.get("status", "done") in ("done", "")]
        if (args.keep_existing or args.render)
        else []
    )
    rows = [
        r
        for r in rows
        if int(float(r["n_episodes"]))
        == expected_episodes(
            str(r["label"]), args.episodes, cv_episodes, sweep_episodes, args.threshold
        )
    ]
    main_jobs = policy_jobs(ensembles, dqn, args.threshold, group)
    dist_jobs = cv_dist_jobs(ensembles, group)
    if not args.render:
        todo = ood.missing(main_jobs, rows)
        rows += reuse_ood_rows(args.ood, todo, args.episodes)
        todo = ood.missing(todo, rows)
        print(f"policies: {len(todo)} evaluations to run", file=sys.stderr)
        rows = ood.run_jobs(todo, args.episodes, csv_path, rows, what="policies")
        todo = ood.missing(dist_jobs, rows)
        print(f"c_v of the decisions: {len(todo)} evaluations to run", file=sys.stderr)
        rows = ood.run_jobs(todo, cv_episodes, csv_path, rows, what="c_v", runner=cv_dist_row)
    frame = numeric(pd.DataFrame(rows, columns=None if rows else list(ood.KEY)))
    thresholds = sorted(args.thresholds) if args.thresholds else sweep_thresholds(frame)
    if thresholds and not any(math.isclose(t, args.threshold) for t in thresholds):
        thresholds = sorted([*thresholds, args.threshold])
    sweep = sweep_jobs(ensembles, thresholds, args.threshold, group)
    if not args.render:
        todo = ood.missing(sweep, rows)
        print(
            f"threshold sweep ({', '.join(f'{t:g}' for t in thresholds)}): "
            f"{len(todo)} evaluations to run",
            file=sys.stderr,
        )
        rows = ood.run_jobs(todo, sweep_episodes, csv_path, rows, what="sweep")
    # Only the rows of this command's jobs: a kept row of a model or threshold no longer
    # asked for would otherwise enter the tables.
    wanted = {j.key() for j in (*main_jobs, *dist_jobs, *sweep)}
    rows = [r for r in rows if tuple(str(r[k]) for k in ood.KEY) in wanted]
    rows += pending_rows(ensembles, args.threshold, group)
    frame = numeric(pd.DataFrame(rows, columns=None if rows else list(ood.KEY)))
    csv_path.parent.mkdir(parents=True, exist_ok=True)
    frame.to_csv(csv_path, index=False)

    figures: dict[str, str] = {}
    for env in CASES:
        path = fig_dir / f"threshold_{env}.png"
        if threshold_figure(frame, env, args.threshold, path):
            figures[env] = (
                str(path.relative_to(md_path.parent))
                if path.is_relative_to(md_path.parent)
                else str(path)
            )
    trace = None
    highway = [(s, p) for s, p in ensembles.get("highway", {}).items() if p is not None]
    if highway:
        seed, model = highway[0]
        search = min(SEARCH_EPISODES, args.episodes)
        print(f"c_v figure: searching {search} standstill episodes of {model}", file=sys.stderr)
        # At the author's threshold the rule may fall back from the first decision on; a
        # working threshold shows when the spread rises as the stopped car comes near. The
        # model's own, as the seeds' spreads differ in scale (claim 4).
        own = model_thresholds(frame, "highway", thresholds).get(f"seed{seed}")
        trace_t = own or args.threshold
        trace = {**standstill_trace(model, trace_t, search), "own_threshold": own is not None}
        path = fig_dir / "cv_standstill.png"
        trace_figure(trace, trace_t, path)
        figures["trace"] = (
            str(path.relative_to(md_path.parent))
            if path.is_relative_to(md_path.parent)
            else str(path)
        )
    md = render_md(
        frame,
        command,
        threshold=args.threshold,
        thresholds=thresholds,
        n_expected=n_expected,
        figures=figures,
        trace=trace,
        ood_csv=str(args.ood),
        training=training_text(ensembles),
        equal_steps=equal_steps_lines(ensembles, dqn),
        group=group,
    )
    md_path.write_text(md, encoding="utf-8")
    print(f"wrote {csv_path}, {md_path} and {len(figures)} figures in {fig_dir}", file=sys.stderr)


if __name__ == "__main__":
    main()
