"""Tests of experiments/aggregate.py and experiments/collect_run.py on synthetic run folders.

The run folders follow docs/CONTRACTS.md (evaluations.csv columns, .hydra/ files, model and
buffer files) and carry known numbers, so the table cells can be checked by hand.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "experiments"))

import aggregate  # noqa: E402
import collect_run  # noqa: E402
import failure_summary  # noqa: E402
import run_dirs  # noqa: E402

ACTIONS = {
    "agent1": ("stay", "left", "right"),
    "agent2": ("keep", "brake2", "brake9", "accel2", "left", "right"),
}
N_BINS = 60
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def write_run(
    run_dir: Path,
    *,
    env: str,
    agent: str,
    net: str,
    seed: int,
    steps: list[int],
    collision_free: list[float],
    performance_index: list[float],
    hydra_files: bool = True,
    final_hist_bin: int = 40,
    experiment: str = "paper_highway",
) -> Path:
    """Write a run directory with the contract's files and the given evaluation numbers."""
    run_dir.mkdir(parents=True)
    rows = []
    for i, (t, cf, pi) in enumerate(zip(steps, collision_free, performance_index, strict=True)):
        row: dict[str, float] = {
            "timesteps": t,
            "collision_free": cf,
            "performance_index": pi,
            "performance_index_std": 0.05,
            "near_collisions": 0.01,
            "mean_speed": 21.0,
        }
        names = ACTIONS[agent]
        for j, name in enumerate(names):
            row[f"action_share/{name}"] = (j + 1) / sum(range(1, len(names) + 1))
        hist = np.zeros(N_BINS)
        # The final evaluation puts all 1,000 episodes into one known bin.
        hist[final_hist_bin if i == len(steps) - 1 else 30] = 1000
        for b in range(N_BINS):
            row[f"pi_hist/{b}"] = hist[b]
        row["wall_time"] = 12.5
        rows.append(row)
    pd.DataFrame(rows).to_csv(run_dir / "evaluations.csv", index=False)
    if hydra_files:
        hydra_dir = run_dir / ".hydra"
        hydra_dir.mkdir()
        overrides = [f"env={env}", f"agent={agent}", f"net={net}", f"seed={seed}"]
        (hydra_dir / "config.yaml").write_text(
            yaml.safe_dump(
                {
                    "seed": seed,
                    "env": {"id": f"Truck{env.capitalize()}-v0"},
                    "experiment_name": experiment,
                }
            )
        )
        (hydra_dir / "overrides.yaml").write_text(yaml.safe_dump(overrides))
        hydra_yaml = {
            "hydra": {
                "mode": "MULTIRUN",
                "job": {"name": "run", "num": 3},
                "overrides": {
                    "hydra": ["hydra/launcher=local", "hydra.launcher.n_jobs=2"],
                    "task": overrides,
                },
                "runtime": {"choices": {"env": env, "agent": agent, "net": net}},
            }
        }
        (hydra_dir / "hydra.yaml").write_text(yaml.safe_dump(hydra_yaml))
    # Files that must never be collected.
    (run_dir / "tb").mkdir()
    (run_dir / "tb" / "events.out.tfevents.1.host").write_bytes(b"tb")
    (run_dir / "replay_buffer.pkl").write_bytes(b"buffer")
    (run_dir / "run.log").write_text("log")
    for t in steps:
        (run_dir / f"model_{t}.zip").write_bytes(f"model {t}".encode())
    (run_dir / "best_model.zip").write_bytes(b"best")
    return run_dir


@pytest.fixture()
def runs_root(tmp_path: Path) -> Path:
    """2 variants x 2 seeds on the highway, seeds of different lengths."""
    root = tmp_path / "multirun" / "paper_highway" / "highway"
    write_run(
        root / "agent1-cnn" / "seed0",
        env="highway",
        agent="agent1",
        net="cnn",
        seed=0,
        steps=[50_000, 100_000, 150_000],
        collision_free=[1.0, 1.0, 1.0],
        performance_index=[0.90, 0.95, 1.02],
        final_hist_bin=40,
    )
    write_run(
        root / "agent1-cnn" / "seed1",
        env="highway",
        agent="agent1",
        net="cnn",
        seed=1,
        steps=[50_000, 100_000],
        collision_free=[1.0, 0.9],
        performance_index=[0.92, 0.98],
        final_hist_bin=41,
    )
    write_run(
        root / "agent2-cnn" / "seed0",
        env="highway",
        agent="agent2",
        net="cnn",
        seed=0,
        steps=[50_000, 100_000],
        collision_free=[0.5, 0.99],
        performance_index=[0.80, 1.10],
    )
    write_run(
        root / "agent2-cnn" / "seed1",
        env="highway",
        agent="agent2",
        net="cnn",
        seed=1,
        steps=[50_000, 100_000],
        collision_free=[0.6, 0.97],
        performance_index=[0.85, 1.06],
    )
    return tmp_path / "multirun"


def run_script(name: str, *args: object) -> subprocess.CompletedProcess[str]:
    """Run experiments/<name> as the docs say: ``python experiments/<name> ARGS``."""
    cmd = [sys.executable, str(REPO / "experiments" / name), *(str(a) for a in args)]
    return subprocess.run(cmd, capture_output=True, text=True, check=False)


def cell(table: pd.DataFrame, env: str, agent: str, net: str) -> pd.Series:
    sel = table[(table["env"] == env) & (table["agent"] == agent) & (table["net"] == net)]
    assert len(sel) == 1
    return sel.iloc[0]


def test_table2_mean_std_n_steps(runs_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "results"
    table = aggregate.aggregate([runs_root], out, figures=False)

    a1 = cell(table, "highway", "agent1", "cnn")
    assert a1["n_seeds"] == 2
    assert a1["seeds"] == "0 1"
    assert (a1["steps_min"], a1["steps_max"]) == (100_000, 150_000)
    # Final evaluations: seed0 (1.0, 1.02) at 150k, seed1 (0.9, 0.98) at 100k.
    assert a1["collision_free_mean"] == pytest.approx(0.95)
    assert a1["collision_free_std"] == pytest.approx(np.std([1.0, 0.9], ddof=1))
    assert a1["performance_index_mean"] == pytest.approx(1.00)
    assert a1["performance_index_std"] == pytest.approx(np.std([1.02, 0.98], ddof=1))
    assert a1["paper_collision_free"] == pytest.approx(1.0)
    assert a1["paper_performance_index"] == pytest.approx(1.01)

    a2 = cell(table, "highway", "agent2", "cnn")
    assert a2["n_seeds"] == 2
    assert (a2["steps_min"], a2["steps_max"]) == (100_000, 100_000)
    assert a2["collision_free_mean"] == pytest.approx(0.98)
    assert a2["performance_index_mean"] == pytest.approx(1.08)
    assert a2["performance_index_std"] == pytest.approx(np.std([1.10, 1.06], ddof=1))

    # Every Table II variant has a row; the missing ones are empty, with the paper's values.
    assert len(table) == 6
    for env, agent, net in [
        ("highway", "agent1", "fcnn"),
        ("highway", "agent2", "fcnn"),
        ("overtake", "agent1", "cnn"),
        ("overtake", "agent2", "cnn"),
    ]:
        empty = cell(table, env, agent, net)
        assert empty["n_seeds"] == 0
        assert math.isnan(empty["collision_free_mean"])
        assert pd.isna(empty["steps_min"])
    assert cell(table, "highway", "agent2", "fcnn")["paper_collision_free"] == 0.86
    assert cell(table, "overtake", "agent2", "cnn")["paper_performance_index"] == 1.11

    # The CSV round-trips the same numbers.
    csv = pd.read_csv(out / "table2.csv")
    assert len(csv) == 6
    row = csv[(csv["agent"] == "agent1") & (csv["net"] == "cnn") & (csv["env"] == "highway")]
    assert row["collision_free_mean"].item() == pytest.approx(0.95)
    assert row["steps_max"].item() == 150_000

    md = (out / "table2.md").read_text()
    agent1_line = next(line for line in md.splitlines() if line.startswith("| Agent1-CNN |"))
    assert "95.0 ± 7.1 %" in agent1_line
    assert "1.000 ± 0.028" in agent1_line
    assert "100k–150k" in agent1_line
    fcnn_line = next(line for line in md.splitlines() if line.startswith("| Agent2-FCNN |"))
    cells = [c.strip() for c in fcnn_line.strip("|").split("|")]
    # Highway: ours –, paper 86 %, ours –, paper 0.96, n 0, steps –; overtaking: all – / 0.
    assert cells[1:7] == ["–", "86 %", "–", "0.96", "0", "–"]
    assert cells[7:] == ["–", "–", "–", "–", "0", "–"]


def test_long_dataframe(runs_root: Path) -> None:
    data = aggregate.load_evaluations([runs_root])
    assert list(data.columns[:5]) == ["env", "agent", "net", "seed", "timesteps"]
    assert len(data) == 3 + 2 + 2 + 2
    assert set(data["env"]) == {"highway"}
    final = aggregate.final_evaluations(data)
    assert len(final) == 4
    assert sorted(final["timesteps"]) == [100_000, 100_000, 100_000, 150_000]
    # Agent1 rows have no Agent2 action shares.
    a1 = data[data["agent"] == "agent1"]
    assert aggregate.action_share_columns(a1) == [
        "action_share/stay",
        "action_share/left",
        "action_share/right",
    ]


def test_curve_stats_over_seeds_of_different_lengths(runs_root: Path) -> None:
    data = aggregate.load_evaluations([runs_root])
    rows = data[data["agent"] == "agent1"]
    stats = aggregate.curve_stats(rows, "performance_index")
    assert list(stats.index) == [50_000, 100_000, 150_000]
    assert list(stats["n"]) == [2, 2, 1]
    assert stats.loc[100_000, "mean"] == pytest.approx((0.95 + 0.98) / 2)
    assert stats.loc[100_000, "min"] == pytest.approx(0.95)
    assert stats.loc[100_000, "max"] == pytest.approx(0.98)
    assert stats.loc[150_000, "std"] == pytest.approx(0.0)


def test_figures_are_written(runs_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "results"
    aggregate.aggregate([runs_root], out, band="std")
    for name in aggregate.FIGURES:
        path = out / "figures" / name
        assert path.is_file(), name
        assert path.read_bytes()[:8] == PNG_MAGIC


def test_cli_regenerates_everything_and_embeds_the_table(runs_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "results"
    doc = tmp_path / "results_doc.md"
    doc.write_text(f"# Results\n\n{aggregate.TABLE_BEGIN}\nold\n{aggregate.TABLE_END}\n\nafter\n")
    proc = run_script("aggregate.py", runs_root, "--out", out, "--update-docs", doc)
    assert proc.returncode == 0, proc.stderr
    assert {p.name for p in (out / "figures").iterdir()} == set(aggregate.FIGURES)
    assert (out / "table2.csv").is_file()
    assert (out / "evaluations_all.csv").is_file()
    text = doc.read_text()
    assert "old" not in text
    assert text.endswith("after\n")
    assert "| Agent1-CNN |" in text
    assert text.count(aggregate.TABLE_BEGIN) == 1


def test_pi_histogram_sums_final_rows_over_seeds(runs_root: Path) -> None:
    final = aggregate.final_evaluations(aggregate.load_evaluations([runs_root]))
    cols = aggregate.pi_histogram_columns(final.columns)
    assert cols[:3] == ["pi_hist/0", "pi_hist/1", "pi_hist/2"]
    assert len(cols) == N_BINS
    a1 = final[final["agent"] == "agent1"][cols].sum(axis=0)
    # seed0 put its 1,000 final episodes in bin 40, seed1 in bin 41.
    assert a1["pi_hist/40"] == 1000
    assert a1["pi_hist/41"] == 1000
    assert a1.sum() == 2000


def test_histogram_edges_match_the_harness() -> None:
    evaluation = pytest.importorskip("truck_lanes.envs.evaluation")
    edges = np.linspace(0.0, aggregate.PI_HIST_MAX, N_BINS + 1)
    np.testing.assert_allclose(evaluation.PI_HIST_EDGES, edges)


def test_duplicate_runs_count_once(runs_root: Path, tmp_path: Path) -> None:
    collected = tmp_path / "results" / "runs"
    src = runs_root / "paper_highway" / "highway" / "agent2-cnn" / "seed0"
    collect_run.collect_run(src, collected)
    with pytest.warns(UserWarning, match="duplicate"):
        data = aggregate.load_evaluations([collected, runs_root])
    final = aggregate.final_evaluations(data)
    assert len(final) == 4
    a2s0 = final[(final["agent"] == "agent2") & (final["seed"] == 0)]
    # Equal length: the first root (the collected copy) wins.
    assert Path(a2s0["run_dir"].item()).is_relative_to(collected.resolve())


def test_variant_from_directory_names_and_config(tmp_path: Path) -> None:
    bare = write_run(
        tmp_path / "r" / "overtake" / "agent2-cnn" / "seed7",
        env="overtake",
        agent="agent2",
        net="cnn",
        seed=7,
        steps=[50_000],
        collision_free=[1.0],
        performance_index=[1.1],
        hydra_files=False,
    )
    info = run_dirs.read_run_info(bare)
    assert info.key == ("overtake", "agent2", "cnn", 7)

    odd = write_run(
        tmp_path / "outputs" / "2026-01-01" / "12-00-00",
        env="highway",
        agent="agent1",
        net="fcnn",
        seed=3,
        steps=[50_000],
        collision_free=[1.0],
        performance_index=[1.0],
    )
    assert run_dirs.read_run_info(odd).key == ("highway", "agent1", "fcnn", 3)

    nameless = write_run(
        tmp_path / "x" / "y",
        env="highway",
        agent="agent1",
        net="cnn",
        seed=0,
        steps=[50_000],
        collision_free=[1.0],
        performance_index=[1.0],
        hydra_files=False,
    )
    with pytest.raises(ValueError, match="cannot tell"):
        run_dirs.read_run_info(nameless)


def test_overtake_runs_fill_their_cells(runs_root: Path, tmp_path: Path) -> None:
    write_run(
        runs_root / "paper_overtake" / "overtake" / "agent1-cnn" / "seed0",
        env="overtake",
        agent="agent1",
        net="cnn",
        seed=0,
        steps=[50_000, 100_000],
        collision_free=[1.0, 1.0],
        performance_index=[1.0, 1.05],
    )
    table = aggregate.table2(aggregate.load_evaluations([runs_root]))
    ov = cell(table, "overtake", "agent1", "cnn")
    assert ov["n_seeds"] == 1
    assert ov["performance_index_mean"] == pytest.approx(1.05)
    assert math.isnan(ov["performance_index_std"])  # one seed: no spread
    md = aggregate.table2_markdown(table, n_runs=5)
    line = next(r for r in md.splitlines() if r.startswith("| Agent1-CNN |"))
    assert "| 1.050 | 1.06 | 1 | 100k |" in line


def test_smoke_runs_are_left_out_by_default(runs_root: Path, tmp_path: Path) -> None:
    smoke = tmp_path / "outputs"
    write_run(
        smoke / "highway" / "agent1-fcnn" / "seed0",
        env="highway",
        agent="agent1",
        net="fcnn",
        seed=0,
        steps=[1000, 2000],
        collision_free=[0.1, 0.2],
        performance_index=[0.5, 0.6],
        experiment="smoke",
    )
    table = aggregate.table2(aggregate.load_evaluations([runs_root, smoke]))
    assert cell(table, "highway", "agent1", "fcnn")["n_seeds"] == 0
    with pytest.raises(aggregate.NoRunsError):
        aggregate.load_evaluations([smoke])
    table = aggregate.table2(aggregate.load_evaluations([smoke], exclude_experiments=()))
    assert cell(table, "highway", "agent1", "fcnn")["n_seeds"] == 1
    proc = run_script(
        "aggregate.py", smoke, "--out", tmp_path / "o", "--no-figures", "--exclude-experiment", ""
    )
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "o" / "table2.md").is_file()


def test_empty_root_fails_clearly(tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(aggregate.NoRunsError, match=r"no evaluations\.csv found"):
        aggregate.load_evaluations([empty])
    proc = run_script("aggregate.py", empty, "--out", tmp_path / "out")
    assert proc.returncode == 2
    assert "no evaluations.csv found under" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "out").exists()


def test_collect_copies_the_right_files(runs_root: Path, tmp_path: Path) -> None:
    src = runs_root / "paper_highway" / "highway" / "agent1-cnn" / "seed0"
    (src / "final_model.zip").write_bytes(b"final")
    dest_root = tmp_path / "results" / "runs"
    dest = collect_run.collect_run(src, dest_root)
    assert dest == dest_root / "highway" / "agent1-cnn" / "seed0"
    files = {p.relative_to(dest).as_posix() for p in dest.rglob("*") if p.is_file()}
    assert files == {
        "evaluations.csv",
        "run.log",
        ".hydra/config.yaml",
        ".hydra/overrides.yaml",
        "final_model.zip",
        "COMMAND.txt",
        "run.json",
    }
    record = json.loads((dest / "run.json").read_text())  # synthesized: the run has none
    assert record["synthesized"] and (record["scenario"], record["agent"]) == ("highway", "agent1")
    assert (dest / "evaluations.csv").read_bytes() == (src / "evaluations.csv").read_bytes()
    assert (dest / "final_model.zip").read_bytes() == b"final"
    command = (dest / "COMMAND.txt").read_text().splitlines()
    assert command[-1] == "python -m truck_lanes.run env=highway agent=agent1 net=cnn seed=0"
    assert any("hydra/launcher=local" in line for line in command[:-1])


def test_collect_takes_the_last_checkpoint_without_final_model(
    runs_root: Path, tmp_path: Path
) -> None:
    src = runs_root / "paper_highway" / "highway" / "agent1-cnn" / "seed0"
    dest = collect_run.collect_run(src, tmp_path / "runs")
    # model_150000 beats model_50000 and model_100000 (numeric, not lexical, order).
    assert sorted(p.name for p in dest.glob("*.zip")) == ["model_150000.zip"]


def test_collect_leaves_fcnn_models_behind(tmp_path: Path) -> None:
    src = write_run(
        tmp_path / "m" / "highway" / "agent2-fcnn" / "seed4",
        env="highway",
        agent="agent2",
        net="fcnn",
        seed=4,
        steps=[50_000],
        collision_free=[0.8],
        performance_index=[0.9],
    )
    (src / "final_model.zip").write_bytes(b"final")
    dest = collect_run.collect_run(src, tmp_path / "runs")
    assert not list(dest.glob("*.zip"))
    assert (dest / "evaluations.csv").is_file()


def test_collect_cli_sweep_root_and_existing_destination(runs_root: Path, tmp_path: Path) -> None:
    dest_root = tmp_path / "results" / "runs"
    proc = run_script("collect_run.py", runs_root, dest_root)
    assert proc.returncode == 0, proc.stderr
    assert len(run_dirs.find_run_dirs([dest_root])) == 4
    assert not list(dest_root.rglob("replay_buffer.pkl"))
    assert not list(dest_root.rglob("tb"))
    # A second collection refuses to overwrite, unless forced.
    again = run_script("collect_run.py", runs_root, dest_root)
    assert again.returncode == 1
    assert "--force" in again.stderr
    forced = run_script("collect_run.py", runs_root, dest_root, "--force")
    assert forced.returncode == 0, forced.stderr
    missing = run_script("collect_run.py", tmp_path / "nothing", dest_root)
    assert missing.returncode == 2
    assert "nothing does not exist" in missing.stderr
    (tmp_path / "empty").mkdir()
    empty = run_script("collect_run.py", tmp_path / "empty", dest_root)
    assert empty.returncode == 2
    assert "no evaluations.csv found" in empty.stderr


def test_results_doc_embeds_the_generated_table_and_links_every_figure(
    runs_root: Path, tmp_path: Path
) -> None:
    text = (REPO / "docs" / "results.md").read_text()
    for name in aggregate.FIGURES:
        assert f"(../results/figures/{name})" in text, name
    doc = tmp_path / "results.md"
    doc.write_text(text)
    aggregate.aggregate([runs_root], tmp_path / "results", figures=False, update_docs=doc)
    generated = (tmp_path / "results" / "table2.md").read_text()
    table = generated.split("\n\n", 1)[1].strip()
    new = doc.read_text()
    assert table in new
    # Only the blocks between the markers changed.
    assert new.split(aggregate.TABLE_BEGIN)[0] == text.split(aggregate.TABLE_BEGIN)[0]

    def between_blocks(t: str) -> str:
        return t.split(aggregate.TABLE_END)[1].split(aggregate.LATE_BEGIN)[0]

    assert between_blocks(new) == between_blocks(text)
    assert new.split(aggregate.LATE_END)[1] == text.split(aggregate.LATE_END)[1]
    assert "No run has 5 evaluations yet." in new  # the synthetic runs are short
    # Regenerating is idempotent.
    aggregate.aggregate([runs_root], tmp_path / "results", figures=False, update_docs=doc)
    assert doc.read_text() == new


def test_failure_summary_counts_each_pattern(tmp_path: Path) -> None:
    base = {"model": "m.zip", "time_s": 5.0, "distance_m": 100.0, "ego_speed": 20.0}
    rows = [
        {
            **base,
            "kind": "off road",
            "ego_lane": 1,
            "setpoint_lane": 2,
            "last_actions": "keep left left",
        },
        {
            **base,
            "kind": "off road",
            "ego_lane": 1,
            "setpoint_lane": 1,
            "last_actions": "keep keep left",
        },
        {
            **base,
            "kind": "lane change",
            "other_oncoming": True,
            "ego_lane": 0,
            "setpoint_lane": 0,
            "last_actions": "keep right keep",
        },
        {
            **base,
            "kind": "runs into the car ahead",
            "other_oncoming": True,
            "ego_lane": 1,
            "setpoint_lane": 1,
            "last_actions": "keep keep keep",
        },
        {
            **base,
            "kind": "lane change",
            "other_oncoming": False,
            "ego_lane": 1,
            "setpoint_lane": 1,
            "last_actions": "left keep keep",
        },
        {
            **base,
            "kind": "hit from behind",
            "other_oncoming": False,
            "ego_lane": 0,
            "setpoint_lane": 0,
            "last_actions": "brake9 keep keep",
        },
    ]
    pd.DataFrame(rows).to_csv(tmp_path / "failures_overtake_agent2-cnn_seed3.csv", index=False)
    (tmp_path / "failures_highway_agent1-cnn_seed0.csv").write_text("")  # no failed episode
    (tmp_path / "unrelated.csv").write_text("a\n1\n")
    df = failure_summary.summarise(tmp_path)
    assert list(df["env"]) == ["highway", "overtake"]
    assert df.loc[0, "failed"] == 0
    r = df.loc[1]
    assert (r["seed"], r["failed"]) == (3, 6)
    for p in failure_summary.PATTERNS:
        assert r[p] == (0 if p == "rear-end" else 1), p
    md = failure_summary.to_markdown(df, "cmd")
    assert "| agent2-cnn | 3 | 6 |" in md and "**agent2-cnn, all 1 seeds**" in md


def test_late_training_summarises_the_last_k_evaluations(runs_root: Path, tmp_path: Path) -> None:
    data = aggregate.load_evaluations([runs_root])
    late = aggregate.late_training(data, k=2)
    # agent1-cnn: seed0's last two are (1.0, 1.0), seed1's (1.0, 0.9).
    a1 = cell(late, "highway", "agent1", "cnn")
    assert a1["n_seeds"] == 2
    assert a1["late_collision_free_mean"] == pytest.approx((1.0 + 0.95) / 2)
    assert a1["late_collision_free_worst"] == pytest.approx(0.9)
    assert a1["seeds_collision_free_throughout"] == 1
    assert a1["late_collision_free_spread_max"] == pytest.approx(0.1)
    assert a1["final_collision_free_mean"] == pytest.approx((1.0 + 0.9) / 2)
    assert a1["late_performance_index_mean"] == pytest.approx(((0.95 + 1.02) / 2 + 0.95) / 2)
    a2 = cell(late, "highway", "agent2", "cnn")
    assert a2["late_collision_free_worst"] == pytest.approx(0.5)
    assert a2["seeds_collision_free_throughout"] == 0
    # With k = 3 only agent1-cnn seed 0 has enough evaluations.
    late3 = aggregate.late_training(data, k=3)
    assert list(late3["n_seeds"]) == [1]
    md = aggregate.late_training_markdown(late, k=2)
    assert "| Highway | Agent1-CNN | 2 | 95.0 ± 7.1 % | 97.5 ± 3.5 % | 90.0 % | 1 of 2 |" in md
    assert "No run has 9 evaluations yet." in aggregate.late_training_markdown(
        aggregate.late_training(data, k=9), k=9
    )
    doc = tmp_path / "doc.md"
    doc.write_text(f"a\n{aggregate.LATE_BEGIN}\nold\n{aggregate.LATE_END}\nb\n")
    aggregate.embed_table(doc, md, aggregate.LATE_BEGIN, aggregate.LATE_END)
    text = doc.read_text()
    assert "old" not in text and "| Highway | Agent1-CNN | 2 |" in text and text.endswith("b\n")


def test_returning_crash_timing(tmp_path: Path) -> None:
    rows = [
        {
            "model": "m.zip",
            "kind": "lane change",
            "ego_speed": 25.0,
            "other_speed": other,
            "other_oncoming": True,
            "ego_lane": 0,
            "setpoint_lane": 0,
            "last_actions": actions,
        }
        for other, actions in ((15.0, "keep right keep"), (25.0, "right keep keep"))
    ]
    pd.DataFrame(rows).to_csv(tmp_path / "failures_overtake_agent1-cnn_seed0.csv", index=False)
    stats = failure_summary.returning_crashes(failure_summary.load_failures(tmp_path), 200.0)
    assert stats is not None
    assert stats["n"] == 2 and stats["right_second_to_last"] == 1
    assert stats["closing_median"] == pytest.approx(45.0)
    assert (stats["warning_min"], stats["warning_max"]) == pytest.approx((4.0, 5.0))
    assert "2 crashes with an oncoming car" in failure_summary.returning_markdown(stats, 200.0)
    assert failure_summary.returning_crashes(pd.DataFrame(), 200.0) is None
