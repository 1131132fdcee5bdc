"""Policies in situations outside the training distribution (docs/environments.md).

Run (from the repository root)::

    python -m experiments.ood [--episodes 1000] [--safety off rules on] [--out results/ood]
        [--policies reference "dqn=results/runs/{env}/*-cnn/seed*/final_model.zip"]
        [--variants train standstill ...] [--keep-existing] [--render]

Every policy is evaluated on every variant of its case (``train`` is the training
distribution itself, for comparison), on the same fixed evaluation seeds, through the
evaluate command line's own code (:func:`truck_lanes.evaluate.run`), so that a model runs on
the env it was trained on and each safety mode means what ``python -m truck_lanes.evaluate
safety=<mode>`` means in this checkout.

``--policies``: each entry is ``LABEL=SPEC [key=value ...]`` or a scripted policy name
(``reference``). ``SPEC`` is a ``policy=`` of the evaluate command, a model path or a glob
of model paths in which ``{env}`` stands for the case; the ``key=value`` words are further
fields of the evaluate command (for example an ensemble's ``uncertainty=cv threshold=0.02``,
where that command has them). A model at ``.../<case>/<agent-net>/seed<k>/<file>.zip`` is
grouped by agent-net over its seeds. ``--safety``: the values of ``safety=`` to run each
model under; scripted policies run once, under the command's default.

``--keep-existing`` keeps the rows of ``<out>.csv`` and evaluates only the missing ones (to
add rows, e.g. new policies or a safety mode, without rerunning the rest). ``--render``
evaluates nothing and writes ``<out>.md`` again from ``<out>.csv``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import glob
import io
import shlex
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from omegaconf import OmegaConf

from truck_lanes.envs import SCENARIOS, VARIANTS, make_sim_params
from truck_lanes.evaluate import EvaluateConfig
from truck_lanes.evaluate import run as evaluate_run
from truck_lanes.sim import VARIANTS as VARIANT_DEFS

OOD_CASES = tuple(env for env in SCENARIOS if len(VARIANTS[env]) > 1)
"""The cases that have situations outside training (the crossing has none yet)."""

DEFAULT_POLICIES = ("reference", "dqn=results/runs/{env}/*-cnn/seed*/final_model.zip")
"""The reference driver and the committed grid's shipped DQN models (CNN; the FCNN models
are not shipped)."""
DEFAULT_SAFETY = ("off", "rules", "on")
KEY = ("env", "variant", "label", "group", "seed", "safety")
"""The columns that name a row of ``<out>.csv``."""


@dataclass(frozen=True)
class Job:
    """One evaluation: a policy on one variant under one safety mode."""

    env: str
    variant: str
    label: str
    group: str
    """What the row aggregates under: the agent-net of a model, else the policy's name."""
    seed: str
    """The model's training seed (``seed<k>``), or ``-``."""
    safety: str
    policy: str
    extra: tuple[str, ...]
    """Further ``key=value`` fields of the evaluate command."""
    pinned: bool = True
    """Pass ``safety=`` to the command; False: leave the command's default."""

    def key(self) -> tuple[str, ...]:
        """The row's name in ``<out>.csv``."""
        return (self.env, self.variant, self.label, self.group, self.seed, self.safety)


def default_safety() -> str:
    """The evaluate command's default ``safety=``, as a mode name (``off`` for False)."""
    value = EvaluateConfig().safety
    if isinstance(value, bool):
        return "on" if value else "off"
    return str(value)


def expand(entry: str, env: str, safety: list[str]) -> Iterator[Job]:
    """The jobs of one ``--policies`` entry on one case, without the variant."""
    words = shlex.split(entry)
    head, extra = words[0], tuple(words[1:])
    label, _, spec = head.partition("=")
    if not spec:  # a scripted policy, named by itself, under the command's default safety
        yield Job(env, "", label, label, "-", default_safety(), label, extra, pinned=False)
        return
    paths = sorted(glob.glob(spec.format(env=env)))
    if not paths and not any(c in spec for c in "*?["):
        paths = [spec.format(env=env)]
    for path in paths:
        p = Path(path)
        group, seed = p.parent.parent.name, p.parent.name
        for mode in safety:
            yield Job(env, "", label, group, seed, mode, path, extra)


def jobs(
    policies: list[str],
    safety: list[str],
    variants: list[str] | None,
    cases: tuple[str, ...] = OOD_CASES,
) -> list[Job]:
    """Every evaluation to run, case by case and variant by variant."""
    out = []
    for env in cases:
        for variant in VARIANTS[env]:
            if variants is not None and variant not in variants:
                continue
            for entry in policies:
                for job in expand(entry, env, safety):
                    out.append(dataclasses.replace(job, variant=variant))
    return out


def run_job(job: Job, episodes: int) -> dict[str, Any]:
    """Evaluate one job through the evaluate command's code; one row of ``<out>.csv``."""
    with tempfile.TemporaryDirectory() as tmp:
        words = [
            f"policy={job.policy}",
            f"env={job.env}",
            f"variant={job.variant}",
            f"n_episodes={episodes}",
            f"out={Path(tmp) / 'eval.csv'}",
            "progress=false",
            *job.extra,
        ]
        if job.pinned:
            # Quoted: YAML, which from_dotlist parses, reads a bare on/off as a bool.
            words.append(f"safety='{job.safety}'")
        cfg = OmegaConf.merge(OmegaConf.structured(EvaluateConfig), OmegaConf.from_dotlist(words))
        with contextlib.redirect_stdout(io.StringIO()):
            result = evaluate_run(cfg)  # type: ignore[arg-type]
        # An ensemble's rule writes its fallbacks and c_v per episode beside the summary.
        per_episode = pd.read_csv(Path(tmp) / "eval_episodes.csv")
    ep = result.episodes
    d_max = make_sim_params(job.env, None, job.variant).scenario.d_max
    row: dict[str, Any] = {
        **dict(zip(KEY, job.key(), strict=True)),
        "policy": job.policy,
        "extra": " ".join(job.extra),
        "agent": result.agent,
        "n_episodes": result.n_episodes,
        "collision_free": result.collision_free,
        "collisions": int(ep.collided.sum()),
        "off_road": int((ep.off_road & ~ep.collided).sum()),
        "performance_index": result.performance_index,
        "reached_d_max": float(np.mean(ep.distance >= d_max)),
        "mean_speed": result.mean_speed,
        "near_collisions": result.near_collisions,
        "reference_collision_free": result.reference_collision_free,
        "interventions": float(sum(result.interventions.values())),
        "wall_time": result.wall_time,
    }
    if "fallbacks" in per_episode.columns:
        fallbacks = per_episode["fallbacks"].to_numpy()
        max_cv = per_episode["max_cv"].to_numpy(dtype=float)
        row["fallbacks_per_episode"] = float(np.mean(fallbacks))
        row["episodes_with_fallback"] = float(np.mean(fallbacks > 0))
        row["max_cv"] = float(np.max(max_cv))
        row["median_episode_max_cv"] = float(np.median(max_cv))
    return row


def read_rows(csv_path: Path) -> list[dict[str, Any]]:
    """The rows of a results CSV written by :func:`run_jobs` (none if it does not exist)."""
    if not csv_path.exists():
        return []
    frame = pd.read_csv(csv_path, dtype={"seed": str}, keep_default_na=False)
    return frame.to_dict("records")


def missing(todo: list[Job], rows: list[dict[str, Any]]) -> list[Job]:
    """The jobs of ``todo`` that no row of ``rows`` holds (by :data:`KEY`)."""
    done = {tuple(str(r[k]) for k in KEY) for r in rows}
    return [j for j in todo if j.key() not in done]


def run_jobs(
    todo: list[Job],
    episodes: int,
    csv_path: Path,
    rows: list[dict[str, Any]] | None = None,
    what: str = "",
    runner: Callable[[Job, int], dict[str, Any]] = run_job,
) -> list[dict[str, Any]]:
    """Evaluate ``todo`` one by one, after ``rows``; write all rows after each evaluation.

    Prints a progress line per job to stderr: what it evaluated, jobs done / total, the
    result and the elapsed time. Writing after every row lets an interrupted run resume with
    ``--keep-existing``.

    Args:
        todo: the jobs to evaluate.
        episodes: evaluation episodes per job.
        csv_path: the CSV that gets ``rows`` and the new rows.
        rows: rows kept from before, written first.
        what: a prefix of the progress lines.
        runner: evaluates one job into its row; :func:`run_job` (the evaluate command).

    Returns:
        ``rows`` and the new rows.
    """
    rows = list(rows or [])
    t0 = time.perf_counter()
    prefix = f"{what} " if what else ""
    for i, job in enumerate(todo, 1):
        row = runner(job, episodes)
        rows.append(row)
        fallback = (
            f", fallbacks/ep. {float(row['fallbacks_per_episode']):.2f}"
            if "fallbacks_per_episode" in row
            else ""
        )
        print(
            f"{prefix}[{i}/{len(todo)}] {job.env}/{job.variant} {job.label} {job.group} "
            f"{job.seed} safety={row['safety']} {' '.join(job.extra)}".rstrip()
            + f": collision-free {100 * float(row['collision_free']):.1f} %"
            f", p̃ {float(row['performance_index']):.3f}{fallback}"
            f" ({time.perf_counter() - t0:.0f} s)",
            file=sys.stderr,
            flush=True,
        )
        csv_path.parent.mkdir(parents=True, exist_ok=True)
        pd.DataFrame(rows).to_csv(csv_path, index=False)
    return rows


def mean_sd(values: pd.Series, scale: float = 1.0, digits: int = 1) -> str:
    """``mean ± sd`` of ``values`` (sd over them, ddof 1), or the one value, as text."""
    v = values.to_numpy(dtype=float) * scale
    if len(v) == 1:
        return f"{v[0]:.{digits}f}"
    return f"{v.mean():.{digits}f} ± {v.std(ddof=1):.{digits}f}"


def render_md(frame: pd.DataFrame, command: str, wall: float | None) -> str:
    """``<out>.md``: per case and variant, the policies' figures aggregated over seeds."""
    lines = [
        "# Policies outside the training distribution",
        "",
        f"Made by `{command}`"
        + (f" ({wall / 60:.0f} min of evaluation)." if wall is not None else ".")
        + f" {int(frame['n_episodes'].iloc[0])} evaluation episodes per row and variant, "
        'the same seeds for every row (docs/environments.md, "Situations outside training"). '
        "`train` is the training distribution. A model row is the mean ± standard deviation "
        "over its training seeds (`seeds`); collisions and off-road ends are summed over them. "
        "p̃ is relative to the reference driver on the same variant, so the reference's p̃ is "
        "1 by definition; where the reference is stuck (it stands behind the stopped car of "
        "`standstill` in many episodes) p̃ of a policy that drives on is large, so `reached "
        "d_max` and the mean speed are given beside it. Safety `off` is the policy alone; "
        "another mode is the evaluate command's `safety=<mode>` at the time of the run "
        "(docs/safety.md): "
        + ", ".join(f"`{m}`" for m in frame["safety"].unique() if m != "off")
        + "; interventions are per episode, all kinds together.",
        "",
    ]
    for env in SCENARIOS:
        part = frame[frame["env"] == env]
        if part.empty:
            continue
        lines += [f"## {env}", ""]
        for variant in VARIANTS[env]:
            rows = part[part["variant"] == variant]
            if rows.empty:
                continue
            what = VARIANT_DEFS[variant].summary if variant in VARIANT_DEFS else "training"
            lines += [f"### {variant}: {what}", ""]
            table = []
            for (label, group, safety), g in rows.groupby(["label", "group", "safety"], sort=False):
                table.append(
                    {
                        "policy": label if label == group else f"{label} {group}",
                        "safety": safety,
                        "seeds": len(g),
                        "collision-free %": mean_sd(g["collision_free"], 100.0),
                        "worst seed %": f"{100 * g['collision_free'].min():.1f}",
                        "collisions": int(g["collisions"].sum()),
                        "off road": int(g["off_road"].sum()),
                        "p̃": mean_sd(g["performance_index"], digits=3),
                        "reached d_max %": mean_sd(g["reached_d_max"], 100.0),
                        "mean speed m/s": mean_sd(g["mean_speed"], digits=2),
                        "near coll./ep.": mean_sd(g["near_collisions"], digits=3),
                        "interv./ep.": mean_sd(g["interventions"], digits=2)
                        if safety != "off"
                        else "",
                    }
                )
            lines += [pd.DataFrame(table).to_markdown(index=False), ""]
    return "\n".join(lines)


def main() -> None:
    """Evaluate (or re-render) and write ``<out>.csv`` and ``<out>.md``."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--safety", nargs="+", default=list(DEFAULT_SAFETY))
    ap.add_argument("--policies", nargs="+", default=list(DEFAULT_POLICIES))
    ap.add_argument("--variants", nargs="+", default=None)
    ap.add_argument("--out", default="results/ood")
    ap.add_argument("--keep-existing", action="store_true")
    ap.add_argument("--render", action="store_true")
    args = ap.parse_args()
    out = Path(args.out)
    csv_path, md_path = out.with_suffix(".csv"), out.with_suffix(".md")
    # Kept or re-rendered rows are those a full run makes (each depends only on its job), so
    # the command that makes the file is the one without these two flags.
    words = [a for a in sys.argv[1:] if a not in ("--keep-existing", "--render")]
    command = " ".join(["python -m experiments.ood", *(shlex.quote(a) for a in words)])
    if args.render:
        frame = pd.read_csv(csv_path, dtype={"seed": str}, keep_default_na=False)
        wall = float(np.sum(frame["wall_time"].astype(float)))
        md_path.write_text(render_md(frame, command, wall), encoding="utf-8")
        print(f"wrote {md_path}")
        return
    todo = jobs(args.policies, args.safety, args.variants)
    rows = read_rows(csv_path) if args.keep_existing else []
    todo = missing(todo, rows)
    rows = run_jobs(todo, args.episodes, csv_path, rows)
    frame = pd.DataFrame(rows)
    frame.to_csv(csv_path, index=False)
    wall = float(np.sum(frame["wall_time"].astype(float)))
    md_path.write_text(render_md(frame, command, wall), encoding="utf-8")
    print(f"wrote {csv_path} and {md_path}")


if __name__ == "__main__":
    main()
