"""experiments/per_comparison.py on synthetic run folders."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
import yaml

from experiments import aggregate, loading
from experiments import per_comparison as pc
from experiments.run_dirs import read_run_info

REPO = Path(__file__).resolve().parents[1]

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
STEPS = [50_000 * k for k in range(1, 9)]


def write_run(root, env, seed, cf, pi, *, replay=None, sim=None):
    run = root / env / "agent2-cnn" / f"seed{seed}"
    (run / ".hydra").mkdir(parents=True)
    pd.DataFrame({"timesteps": STEPS, "collision_free": cf, "performance_index": pi}).to_csv(
        run / "evaluations.csv", index=False
    )
    cfg = {
        "seed": seed,
        "experiment_name": "per" if replay else "paper_highway",
        "env": {"name": env, "sim": sim or {}},
        "agent": {"name": "agent2"},
        "net": {"name": "cnn"},
    }
    if replay:
        cfg["replay"] = {"name": replay, "alpha": 0.6}
    (run / ".hydra" / "config.yaml").write_text(yaml.safe_dump(cfg))
    return run


CF_U = [0.5, 0.8, 0.9, 1.0, 0.99, 1.0, 1.0, 1.0]
PI_U = [0.8, 0.9, 0.95, 1.0, 1.02, 1.04, 1.05, 1.06]
CF_P = [0.6, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.98]
PI_P = [0.9, 0.99, 1.01, 1.03, 1.05, 1.07, 1.08, 1.09]


@pytest.fixture
def roots(tmp_path):
    uni, per = tmp_path / "runs", tmp_path / "runs_per"
    for seed in (0, 1, 2):
        write_run(uni, "highway", seed, CF_U, PI_U)
    write_run(uni, "overtake", 0, CF_U, PI_U)
    write_run(uni, "overtake", 1, CF_U, PI_U, sim={"obs_distance": 200.0})  # another version
    write_run(per, "highway", 0, CF_P, PI_P, replay="per")
    write_run(per, "highway", 1, CF_P, [p - 0.1 for p in PI_P], replay="per")
    write_run(per, "overtake", 0, CF_P, PI_P, replay="per")
    write_run(per, "highway", 2, CF_U, PI_U)  # uniform in the PER root: not a PER run
    return uni, per


def test_table_values_pending_rows_and_skips(roots, tmp_path):
    uni, per = roots
    with pytest.warns(UserWarning) as record:
        table = pc.compare(uni, per, tmp_path / "out", figures=False)
    messages = " ".join(str(w.message) for w in record)
    assert "replay 'uniform', expected 'per'" in messages
    assert "another env version" in messages
    t = table.set_index(["env", "replay", "seed"])
    u0 = t.loc[("highway", "uniform", 0)]
    assert u0["first_step_collision_free_100"] == 200_000  # the 4th evaluation
    assert u0["first_step_pi_ge_1"] == 200_000
    assert u0["final_pi"] == 1.06 and u0["final_collision_free"] == 1.0
    assert u0["last5_pi"] == pytest.approx(sum(PI_U[-5:]) / 5)
    assert u0["last5_collision_free"] == pytest.approx(sum(CF_U[-5:]) / 5)
    p0 = t.loc[("highway", "per", 0)]
    assert p0["first_step_collision_free_100"] == 100_000
    assert p0["first_step_pi_ge_1"] == 150_000
    p1 = t.loc[("highway", "per", 1)]
    assert math.isnan(p1["first_step_pi_ge_1"])  # its p̃ peaks at 0.99: never
    assert math.isnan(t.loc[("highway", "per", 2)]["final_step"])  # pending
    assert math.isnan(t.loc[("overtake", "uniform", 1)]["final_step"])  # other env version
    assert len(table) == 2 * 2 * 3
    md = (tmp_path / "out" / "per_table.md").read_text()
    assert md.count("pending") >= 8 + 8 + 8  # 3 pending rows (8 cells each), 1 for seed 2
    assert "| **per** mean | n = 2 |" in md
    assert "| **uniform** mean | n = 3 |" in md
    assert "100.0 %" in md and "1.060" in md and "| never |" in md
    assert "150k (1 of 2)" in md  # the mean first p̃ step over the seeds that got there
    assert (tmp_path / "out" / "per_table.csv").is_file()


def test_nothing_there_yet_is_all_pending_and_draws(tmp_path):
    table = pc.compare(tmp_path / "none", tmp_path / "none2", tmp_path / "out")
    assert table["final_step"].isna().all()
    md = (tmp_path / "out" / "per_table.md").read_text()
    assert md.count("| **per** mean | n = 0 |") == 2
    for env in pc.ENVS:
        assert (tmp_path / "out" / f"per_{env}.png").read_bytes()[:8] == PNG_MAGIC


def test_cli_writes_figures(roots, tmp_path):
    uni, per = roots
    out = tmp_path / "out"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "experiments.per_comparison",
            "--uniform",
            str(uni),
            "--per",
            str(per),
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        check=False,
        cwd=REPO,
    )
    assert proc.returncode == 0, proc.stderr
    assert "7 of 12 runs found" in proc.stderr
    assert "### highway" in proc.stdout
    for env in pc.ENVS:
        assert (out / f"per_{env}.png").read_bytes()[:8] == PNG_MAGIC


def test_a_per_run_never_counts_as_a_grid_seed(roots, tmp_path):
    """A PER run collected among the grid runs is skipped by Table II, with a warning."""
    uni, _per = roots
    stray = write_run(uni, "highway", 3, CF_P, PI_P, replay="per")
    assert read_run_info(stray).replay == "per"
    assert read_run_info(uni / "highway" / "agent2-cnn" / "seed0").replay == "uniform"
    with pytest.warns(UserWarning, match="not a grid run"):
        data = loading.load_evaluations([uni])
    assert 3 not in set(data.loc[data["env"] == "highway", "seed"])


def test_run_json_names_the_replay(roots):
    _uni, per = roots
    run = per / "highway" / "agent2-cnn" / "seed0"
    (run / "run.json").write_text(
        '{"format": 1, "scenario": "highway", "agent": "agent2", "net": "cnn", "seed": 0,'
        ' "replay": "per"}'
    )
    (run / ".hydra" / "config.yaml").unlink()  # run.json alone decides
    assert read_run_info(run).replay == "per"


def test_the_one_aggregate_command_draws_the_per_comparison(roots, tmp_path):
    uni, per = roots
    doc = tmp_path / "results.md"
    doc.write_text("# R\n\n<!-- per:begin -->\nSTALE-BLOCK\n<!-- per:end -->\n")
    out = tmp_path / "out"
    with pytest.warns(UserWarning):
        aggregate.aggregate([uni], out, figures_on=False, docs=doc, per=per)
    table = pd.read_csv(out / "per" / "per_table.csv")
    assert set(table["replay"]) == {"uniform", "per"}
    assert table["final_step"].notna().sum() == 3 + 1 + 3  # uniform hw+ot, per hw+ot
    text = doc.read_text()
    assert "STALE-BLOCK" not in text and "| **per** mean | n = 2 |" in text


def test_late_training_columns_count_and_bound_the_evaluations_from_1m():
    steps = [900_000, 1_000_000, 1_050_000, 1_100_000]
    frame = pd.DataFrame(
        {"timesteps": steps, "collision_free": [0.5, 1.0, 0.97, 1.0], "performance_index": 1.0}
    )
    row = pc.run_row(pc.Run("overtake", "per", 0, Path("."), frame, {}))
    assert row["n_late_at_100"] == 2  # the 0.5 at 900k is before the window
    assert row["late_worst_collision_free"] == pytest.approx(0.97)
    early = pc.run_row(pc.Run("overtake", "per", 0, Path("."), frame.iloc[:1], {}))
    assert math.isnan(early["n_late_at_100"]) and math.isnan(early["late_worst_collision_free"])
