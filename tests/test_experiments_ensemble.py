"""experiments/ensemble_report.py: pending runs, the claims from the numbers, the whole report."""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import pandas as pd
import pytest

from experiments import ensemble_report as er
from experiments import loading, run_dirs


def _row(env: str, variant: str, label: str, seed: int, cf: float, pi: float, **kw: Any) -> dict:
    return {
        "env": env,
        "variant": variant,
        "label": label,
        "group": er.GROUP,
        "seed": f"seed{seed}",
        "safety": kw.pop("safety", "off"),
        "policy": "m.zip",
        "extra": "",
        "n_episodes": 1000,
        "collision_free": cf,
        "performance_index": pi,
        "status": "done",
        **kw,
    }


def _frame(mean_cf: float, mean_pi: float, ood_mean_cf: float, ood_cv_cf: float) -> pd.DataFrame:
    """DQN (two seeds) and the ensemble's rules (one seed) on the highway, train and standstill."""
    rows = [_row("highway", "train", "dqn", s, 0.99, 1.00) for s in (0, 1)]
    rows += [_row("highway", "standstill", "dqn", s, 0.40, 2.0) for s in (0, 1)]
    rows += [
        _row("highway", "train", "mean", 0, mean_cf, mean_pi),
        _row("highway", "train", "cv", 0, 1.0, 0.95),
        _row("highway", "standstill", "mean", 0, ood_mean_cf, 2.0),
        _row("highway", "standstill", "cv", 0, ood_cv_cf, 0.5),
    ]
    return er.numeric(pd.DataFrame(rows))


def test_missing_runs_are_pending_rows_and_the_report_is_still_written(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    # One run collected, one as the training command names its folder; four missing.
    for rel in ("highway/agent2-cnn/seed0", "overtake/agent2-cnn-ensemble/seed2"):
        (runs / rel).mkdir(parents=True)
        (runs / rel / "final_model.zip").write_bytes(b"")
    (runs / "highway/agent2-cnn/seed1").mkdir(parents=True)  # a run folder without its model
    found = {env: er.ensemble_models(runs, env, er.SEEDS) for env in er.CASES}
    assert [s for s, p in found["highway"].items() if p is not None] == [0]
    assert [s for s, p in found["overtake"].items() if p is not None] == [2]
    pending = pd.DataFrame(er.pending_rows(found, er.THRESHOLD))
    assert set(pending["status"]) == {"pending"}
    # 4 runs x 3 variants of their case x the two rules.
    assert len(pending) == 4 * 3 * 2
    frame = er.numeric(pending)
    assert er.pending_text(frame, 6).startswith("**Pending: 4 of 6 runs**")
    assert "All 6 ensemble runs are in." == er.pending_text(frame.iloc[0:0], 6)

    # No model anywhere: nothing to evaluate, and every row of the report is pending.
    out = tmp_path / "report" / "ensemble"
    empty = tmp_path / "empty"
    empty.mkdir()
    er.main(["--runs", str(empty), "--dqn", str(empty), "--ood", str(empty / "none.csv"),
             "--out", str(out)])  # fmt: skip
    md = out.with_suffix(".md").read_text()
    assert "**Pending: 6 of 6 runs**" in md
    assert "**Found: pending**" in md and "pending (seed0, seed1, seed2)" in md
    csv = pd.read_csv(out.with_suffix(".csv"))
    assert set(csv["status"]) == {"pending"} and len(csv) == 6 * 3 * 2


def test_the_claims_follow_the_numbers() -> None:
    # The ensemble as good as DQN in distribution; the rule halves no collisions: not "most".
    text = "\n".join(er.claims(_frame(0.99, 1.005, 0.0, 0.4), er.THRESHOLD))
    assert "it **matches** DQN" in text
    assert "`mean` 1000.0, `cv` 600.0; DQN: 600.0" in text and "**not most**" in text
    assert text.count("**Found: holds**") == 1 and text.count("**Found: does not hold**") == 1
    # Worse than DQN in distribution by more than the tolerance; the rule removes 90 %.
    text = "\n".join(er.claims(_frame(0.95, 1.0, 0.0, 0.9), er.THRESHOLD))
    assert "`mean` (1 seed): collision-free 95.0 %" in text and "**falls short of**" in text
    assert "removes 90 % of them: **most**" in text
    assert text.count("**Found: does not hold**") == 1 and text.count("**Found: holds**") == 1
    # Better p̃ by more than the tolerance, collision-free within it: beats.
    assert "it **beats** DQN" in "\n".join(er.claims(_frame(0.99, 1.05, 0.0, 1.0), er.THRESHOLD))
    # The cases and variants without ensemble rows are pending, not counted.
    assert "overtake `fast_oncoming`: pending" in text


def test_the_sweep_spans_the_measured_cv_on_the_grid() -> None:
    rows = [
        _row("highway", "train", "cv_dist", 0, 1.0, 1.0, cv_q05=0.03, cv_q95=0.2),
        _row("highway", "standstill", "cv_dist", 0, 1.0, 1.0, cv_q05=0.1, cv_q95=0.7),
        _row("highway", "train", "cv_dist", 1, 1.0, 1.0, cv_q05=0.015, cv_q95=0.3),
    ]
    assert er.sweep_thresholds(er.numeric(pd.DataFrame(rows))) == [
        0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0
    ]  # fmt: skip
    assert er.sweep_thresholds(er.numeric(pd.DataFrame(rows[:0]))) == []
    jobs = er.sweep_jobs({"highway": {0: Path("m.zip"), 1: None}}, [0.01, 0.02, 0.05], 0.02)
    # The main threshold is the main table's cv row, not a sweep row.
    assert {j.label for j in jobs} == {"cv0.01", "cv0.05"} and len(jobs) == 2 * 3


def _ensemble_run(root: Path, algo: str | None) -> Path:
    run = root / "highway" / ("agent2-cnn-ensemble" if algo else "agent2-cnn") / "seed0"
    run.mkdir(parents=True)
    (run / "evaluations.csv").write_text("timesteps,collision_free\n50000,0.5\n")
    record = {"scenario": "highway", "agent": "agent2", "net": "cnn", "seed": 0}
    if algo:
        record["algo"] = algo
    (run / "run.json").write_text(json.dumps(record))
    return run


def test_an_ensemble_run_keeps_its_algo_and_stays_out_of_the_grid(tmp_path: Path) -> None:
    run = _ensemble_run(tmp_path / "outputs", "ensemble")
    info = run_dirs.read_run_info(run)
    assert info.algo == "ensemble" and info.relative_dir() == Path("highway/agent2-cnn/seed0")
    # Without algo in run.json, the -ensemble folder still says it.
    (run / "run.json").write_text(json.dumps({"scenario": "highway", "agent": "agent2",
                                              "net": "cnn", "seed": 0}))  # fmt: skip
    assert run_dirs.read_run_info(run).algo == "ensemble"
    assert run_dirs.read_run_info(_ensemble_run(tmp_path / "grid", None)).algo == "dqn"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        data = loading.load_evaluations([tmp_path / "outputs"], required=False)
    assert data.empty and any("algo 'ensemble'" in str(w.message) for w in caught)


@pytest.fixture(scope="module")
def tiny_ensemble(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An untrained two-member ensemble, saved where a collected run's model lies."""
    from truck_lanes.agents import EnsembleDQN, net_policy_kwargs

    from .stub_env import StubTruckEnv

    root = tmp_path_factory.mktemp("runs_ensemble")
    path = root / "highway" / er.GROUP / "seed0" / "final_model.zip"
    path.parent.mkdir(parents=True)
    model = EnsembleDQN(
        env=StubTruckEnv("agent2"),
        policy_kwargs=net_policy_kwargs("cnn"),
        buffer_size=100,
        learning_starts=10,
        seed=0,
        n_members=2,
        prior_scale=3.0,
        compile_update=False,
    )
    model.save(path)
    return root


def test_the_report_evaluates_what_exists_and_a_rerun_only_what_is_missing(
    tiny_ensemble: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "ensemble"
    # A DQN model whose rows experiments.ood has made already: reused, never loaded.
    dqn = tmp_path / "dqn" / "highway" / er.GROUP / "seed3" / "final_model.zip"
    dqn.parent.mkdir(parents=True)
    dqn.write_bytes(b"")
    ood_rows = [
        _row("highway", v, "dqn", 3, 1.0, 1.0, safety=m, policy=str(dqn), n_episodes=3)
        for v in ("train", "standstill", "fast_cars")
        for m in er.DQN_SAFETY
    ]
    ood_csv = tmp_path / "ood.csv"
    pd.DataFrame(ood_rows).drop(columns="status").to_csv(ood_csv, index=False)
    args = ["--episodes", "3", "--runs", str(tiny_ensemble), "--dqn", str(tmp_path / "dqn"),
            "--ood", str(ood_csv), "--out", str(out), "--thresholds", "0.02", "1e9"]  # fmt: skip
    er.main(args)
    err = capsys.readouterr().err
    # Progress: what, rows done / total, elapsed; the DQN rows are not evaluated.
    assert "policies: 9 evaluations to run" in err
    assert "policies [8/9] highway/fast_cars cv agent2-cnn seed0" in err and " s)" in err
    # The mean-Q policy under the shield, on every variant, in its own table row.
    assert "policies [9/9] highway/fast_cars mean agent2-cnn seed0 safety=on" in err
    assert "| ensemble mean + shield |" in out.with_suffix(".md").read_text()
    frame = pd.read_csv(out.with_suffix(".csv"), keep_default_na=False)
    done = frame[frame["status"] == "done"]
    cv = done[(done["label"] == "cv") & (done["variant"] == "train")].iloc[0]
    assert int(cv["n_episodes"]) == 3 and float(cv["fallbacks_per_episode"]) >= 0
    assert float(cv["max_cv"]) >= float(cv["median_episode_max_cv"]) > 0
    # A threshold above any c_v never falls back: the rule is the mean-Q policy.
    never = done[(done["label"] == "cv1e+09") & (done["variant"] == "train")].iloc[0]
    mean = done[(done["label"] == "mean") & (done["variant"] == "train")].iloc[0]
    assert float(never["fallbacks_per_episode"]) == 0.0
    assert float(never["performance_index"]) == pytest.approx(float(mean["performance_index"]))
    assert {"cv_q50", "cv_le_0.02"} <= set(done.columns)
    assert (out / "threshold_highway.png").is_file() and (out / "cv_standstill.png").is_file()
    md = out.with_suffix(".md").read_text()
    assert "**Pending: 5 of 6 runs**" in md and "![highway](ensemble/threshold_highway.png)" in md
    assert f"9 DQN rows are reused from `{ood_csv}`" in md
    ours = done[done["label"] != "dqn"]
    assert set(ours["policy"]) == {str(tiny_ensemble / "highway/agent2-cnn/seed0/final_model.zip")}
    # Kept rows are not evaluated again.
    er.main([*args, "--keep-existing"])
    err = capsys.readouterr().err
    assert "policies: 0 evaluations to run" in err and "sweep: 0" not in err
    assert "threshold sweep (0.02, 1e+09): 0 evaluations to run" in err
    assert len(pd.read_csv(out.with_suffix(".csv"))) == len(frame)


def test_the_report_states_each_runs_training_length(tmp_path: Path) -> None:
    short, full = tmp_path / "a" / "final_model.zip", tmp_path / "b" / "final_model.zip"
    for model, steps in ((short, 1_000_000), (full, er.PAPER_STEPS)):
        model.parent.mkdir()
        record = {"scenario": "highway", "agent": "agent2", "net": "cnn", "seed": 0}
        (model.parent / "run.json").write_text(json.dumps({**record, "done_timesteps": steps}))
    text = er.training_text({"highway": {0: short, 1: None}, "overtake": {0: full}})
    assert text.startswith("Training steps of the ensemble runs: highway seed 0 1,000,000; ")
    assert "overtake seed 0 2,000,000" in text and "seed 1" not in text
    assert "Shorter than the paper's 2,000,000 steps" in text
    assert "Shorter" not in er.training_text({"overtake": {0: full}})
    assert er.training_text({"highway": {0: None}}) == ""


def test_the_equal_steps_table_sets_the_ensemble_against_dqn_at_its_length(
    tmp_path: Path,
) -> None:
    def run(name: str, rows: list[tuple[int, float, float]]) -> Path:
        model = tmp_path / name / "final_model.zip"
        model.parent.mkdir()
        frame = pd.DataFrame(rows, columns=["timesteps", "collision_free", "performance_index"])
        frame.to_csv(model.parent / "evaluations.csv", index=False)
        return model

    ens = run("ens", [(50_000, 1.0, 0.01), (100_000, 0.9, 1.05)])
    dqn = [
        run("dqn0", [(50_000, 0.0, 0.2), (100_000, 1.0, 1.10), (150_000, 0.5, 0.5)]),
        run("dqn1", [(50_000, 0.0, 0.2), (100_000, 0.8, 1.00), (150_000, 0.5, 0.5)]),
    ]
    lines = er.equal_steps_lines({"overtake": {0: ens, 1: None}}, {"overtake": dqn})
    rows = [line for line in lines if line.startswith("| overtake")]
    dqn_cell = "90.0 ± 14.1 % / 1.050 ± 0.071 (2 seeds)"
    assert rows == [f"| overtake | 0 | 100,000 | 90.0 % / 1.050 | {dqn_cell} |"]
    assert er.equal_steps_lines({"overtake": {0: None}}, {"overtake": dqn}) == []


def test_the_working_threshold_is_chosen_in_distribution_and_read_outside_it() -> None:
    # The author's threshold falls back throughout; 0.1 keeps the driving; 0.2 as well.
    rows = [
        _row("highway", "train", "mean", 0, 1.0, 1.10),
        _row("highway", "train", "cv", 0, 1.0, 0.87, episodes_with_fallback=1.0,
             fallbacks_per_episode=44.0),
        _row("highway", "train", "cv0.05", 0, 1.0, 0.90),
        _row("highway", "train", "cv0.1", 0, 1.0, 1.095, fallbacks_per_episode=0.7),
        _row("highway", "train", "cv0.2", 0, 1.0, 1.10),
        _row("highway", "standstill", "mean", 0, 0.95, 5.0),
        _row("highway", "standstill", "cv", 0, 1.0, 0.1),
        _row("highway", "standstill", "cv0.1", 0, 0.995, 5.8),
        # An outside-variant row may not sway the choice: 0.05 is best there, yet unchosen.
        _row("highway", "standstill", "cv0.05", 0, 1.0, 9.0),
    ]  # fmt: skip
    frame = er.numeric(pd.DataFrame(rows))
    assert er.working_threshold(frame, "highway", [0.02, 0.05, 0.1, 0.2]) == 0.1
    assert er.working_threshold(frame, "highway", [0.02, 0.05]) is None
    assert er.working_threshold(frame, "overtake", [0.1]) is None
    text = "\n".join(er.working_claims(frame, [0.02, 0.05, 0.1, 0.2]))
    assert "- highway: threshold 0.1;" in text
    assert "`mean` 50.0, `cv` 5.0" in text and "removes 90 % of them: **most**" in text
    assert "overtake: no threshold of the sweep keeps it" in text
    # At the author's threshold the rule is flagged as the fallback driving throughout.
    flagged = "\n".join(er.claims(frame, er.THRESHOLD))
    assert "highway: at 0.02 the cv rule falls back in 100 % of the in-distribution" in flagged


def test_each_model_is_read_at_its_own_working_threshold() -> None:
    # Seed 0's spread is small: 0.1 keeps its driving. Seed 1's is large: only 0.5 does.
    rows = [
        _row("highway", "train", "mean", 0, 1.0, 1.10),
        _row("highway", "train", "cv0.1", 0, 1.0, 1.10),
        _row("highway", "train", "cv0.5", 0, 1.0, 1.10),
        _row("highway", "train", "mean", 1, 1.0, 1.12),
        _row("highway", "train", "cv0.1", 1, 1.0, 0.87),
        _row("highway", "train", "cv0.5", 1, 1.0, 1.12),
        _row("highway", "standstill", "mean", 0, 0.90, 5.0),
        _row("highway", "standstill", "cv0.1", 0, 1.0, 5.0),
        _row("highway", "standstill", "cv0.5", 0, 0.90, 5.0),
        _row("highway", "standstill", "mean", 1, 0.90, 5.0),
        _row("highway", "standstill", "cv0.1", 1, 1.0, 1.0),
        _row("highway", "standstill", "cv0.5", 1, 0.92, 5.0),
        # A DQN model of the same seed name is another model: it never picks a threshold.
        _row("highway", "train", "dqn", 1, 0.5, 0.5),
    ]
    frame = er.numeric(pd.DataFrame(rows))
    assert er.model_thresholds(frame, "highway", [0.1, 0.5]) == {"seed0": 0.1, "seed1": 0.5}
    # One threshold for the case must be 0.5 and removes little; per model, seed 0 reads 0.1.
    assert er.working_threshold(frame, "highway", [0.1, 0.5]) == 0.5
    text = "\n".join(er.model_claims(frame, [0.1, 0.5]))
    assert "- highway: thresholds seed0 0.1, seed1 0.5;" in text
    # mean: (100 + 100) / 2 collisions; per-model rule: (0 + 80) / 2 = 40, 60 % removed.
    assert "`mean` 100.0, `cv` 40.0" in text and "removes 60 % of them: **most**" in text
    assert "overtake: pending" in text
    # A seed without a working threshold leaves both ensemble policies' figures.
    chosen = {"seed0": 0.1, "seed1": None}
    sub = er.per_model_frame(frame, "highway", chosen)
    assert set(sub.loc[sub["label"] != "dqn", "seed"]) == {"seed0"}
    assert set(sub["label"]) == {"dqn", "mean", er.PER_MODEL}


def test_the_report_of_another_agent_reads_its_own_runs(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    for rel in ("highway/agent1-cnn/seed0", "highway/agent2-cnn/seed1"):
        (runs / rel).mkdir(parents=True)
        (runs / rel / "final_model.zip").write_bytes(b"")
    found = er.ensemble_models(runs, "highway", er.SEEDS, "agent1-cnn")
    assert [s for s, p in found.items() if p is not None] == [0]
    assert er.default_out("agent1-cnn") == Path("results/ensemble_agent1-cnn")
    assert er.default_out(er.GROUP) == Path("results/ensemble")
    assert er.group_name("agent1-cnn") == "Agent1-CNN"
    assert {r["group"] for r in er.pending_rows({"highway": found}, 0.02, "agent1-cnn")} == {
        "agent1-cnn"
    }
    with pytest.raises(SystemExit):
        er.main(["--group", "agent3-cnn"])
