"""experiments/ood.py: the jobs it builds and the rows it writes."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from experiments import ood

ROOT = Path(__file__).resolve().parent.parent


def test_jobs_cover_every_variant_seed_and_safety_mode(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.chdir(ROOT)
    jobs = ood.jobs(list(ood.DEFAULT_POLICIES), ["off", "on"], None)
    models = [j for j in jobs if j.label == "dqn"]
    # 4 shipped CNN variants x 5 seeds, each on 3 variants of its case, under 2 modes.
    assert len(models) == 20 * 3 * 2
    assert {(j.env, j.variant) for j in jobs} == {
        ("highway", v) for v in ("train", "standstill", "fast_cars")
    } | {("overtake", v) for v in ("train", "fast_oncoming", "oncoming_platoon")}
    scripted = [j for j in jobs if j.label == "reference"]
    assert len(scripted) == 6 and all(j.safety == "off" and not j.pinned for j in scripted)
    assert len({j.key() for j in jobs}) == len(jobs)


def test_a_policy_entry_carries_extra_fields_to_the_evaluate_command() -> None:
    (job,) = ood.expand(
        "ens-cv=some/highway/ens-cnn/seed0/m.zip threshold=0.02", "highway", ["off"]
    )
    assert job.group == "ens-cnn" and job.seed == "seed0" and job.extra == ("threshold=0.02",)


def test_a_row_and_its_table(tmp_path) -> None:  # type: ignore[no-untyped-def]
    (job,) = ood.expand("reference", "highway", ["off"])
    job = ood.Job(**{**job.__dict__, "variant": "standstill"})
    row = ood.run_job(job, episodes=3)
    assert row["variant"] == "standstill" and row["n_episodes"] == 3
    assert row["collisions"] == 0 and 0.0 <= row["reached_d_max"] <= 1.0
    md = ood.render_md(pd.DataFrame([row]), "python -m experiments.ood", None)
    assert "### standstill: a stopped car" in md and "| reference" in md
