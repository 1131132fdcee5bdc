"""Tests of the experiments package on synthetic run folders and on the 0.1 archive.

The run folders follow docs/CONTRACTS.md (evaluations.csv columns, .hydra/ files, model and
buffer files) and carry known numbers, so the table cells can be checked by hand.
"""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from experiments import (
    aggregate,
    collect_run,
    dips,
    failure_summary,
    figures,
    loading,
    run_dirs,
    tables,
)

REPO = Path(__file__).resolve().parents[1]
ARCHIVE = REPO / "results" / "archive" / "v0.1"
TABLE_BEGIN, TABLE_END = tables.block_markers("table2")
LATE_BEGIN, LATE_END = tables.block_markers("late")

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
    """Run a module of the package as the docs say: ``python -m experiments.<name> ARGS``."""
    module = "experiments." + name.removesuffix(".py")
    cmd = [sys.executable, "-m", module, *(str(a) for a in args)]
    return subprocess.run(cmd, capture_output=True, text=True, check=False, cwd=REPO)


def outside_blocks(text: str) -> str:
    """``text`` without the contents of its generated blocks."""
    return re.sub(r"(<!-- (\w+):begin[^>]*-->).*?(<!-- \2:end -->)", r"\1\3", text, flags=re.S)


def cell(table: pd.DataFrame, env: str, agent: str, net: str) -> pd.Series:
    sel = table[(table["env"] == env) & (table["agent"] == agent) & (table["net"] == net)]
    assert len(sel) == 1
    return sel.iloc[0]


def test_run_dirs_env_ids_are_the_packages():
    import truck_lanes

    assert run_dirs.ENV_IDS == truck_lanes.ENV_IDS


def test_table2_mean_std_n_steps(runs_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "results"
    table = aggregate.aggregate([runs_root], out, figures_on=False)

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
    # Highway: no runs yet (not zeros), beside the paper's 86 % and 0.96; overtaking: not in
    # the paper and no runs, so all dashes.
    assert cells[1:7] == ["no runs yet", "86 %", "no runs yet", "0.96", "0", "–"]
    assert cells[7:] == ["–"] * 6


def test_long_dataframe(runs_root: Path) -> None:
    data = loading.load_evaluations([runs_root])
    assert list(data.columns[:5]) == ["env", "agent", "net", "seed", "timesteps"]
    assert len(data) == 3 + 2 + 2 + 2
    assert set(data["env"]) == {"highway"}
    final = loading.final_evaluations(data)
    assert len(final) == 4
    assert sorted(final["timesteps"]) == [100_000, 100_000, 100_000, 150_000]
    # Agent1 rows have no Agent2 action shares.
    a1 = data[data["agent"] == "agent1"]
    assert loading.action_share_columns(a1) == [
        "action_share/stay",
        "action_share/left",
        "action_share/right",
    ]


def test_curve_stats_over_seeds_of_different_lengths(runs_root: Path) -> None:
    data = loading.load_evaluations([runs_root])
    rows = data[data["agent"] == "agent1"]
    stats = loading.curve_stats(rows, "performance_index")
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
    doc.write_text(f"# Results\n\n{TABLE_BEGIN}\nold\n{TABLE_END}\n\nafter\n")
    proc = run_script("aggregate.py", runs_root, "--out", out, "--docs", doc, "--no-analysis")
    assert proc.returncode == 0, proc.stderr
    assert {p.name for p in (out / "figures").iterdir()} == {
        *aggregate.FIGURES,
        *aggregate.CROSSING_FIGURES,
        aggregate.DIPS_FIGURE,
    }
    for name in ("before_after.md", "dips.md", "late_training.md", "runs.md"):
        assert (out / name).is_file(), name
    assert (out / "table2.csv").is_file()
    assert (out / "evaluations_all.csv").is_file()
    text = doc.read_text()
    assert "old" not in text
    assert text.endswith("after\n")
    assert "| Agent1-CNN |" in text
    assert text.count(TABLE_BEGIN) == 1


def test_pi_histogram_sums_final_rows_over_seeds(runs_root: Path) -> None:
    final = loading.final_evaluations(loading.load_evaluations([runs_root]))
    cols = loading.pi_histogram_columns(final.columns)
    assert cols[:3] == ["pi_hist/0", "pi_hist/1", "pi_hist/2"]
    assert len(cols) == N_BINS
    a1 = final[final["agent"] == "agent1"][cols].sum(axis=0)
    # seed0 put its 1,000 final episodes in bin 40, seed1 in bin 41.
    assert a1["pi_hist/40"] == 1000
    assert a1["pi_hist/41"] == 1000
    assert a1.sum() == 2000


def test_histograms_of_another_bin_count_are_refused(runs_root: Path, tmp_path: Path) -> None:
    data = loading.load_evaluations([runs_root]).drop(columns=["pi_hist/59"])
    with pytest.raises(ValueError, match="59 pi_hist bins"):
        figures.plot_pi_histograms(data, tmp_path)


def test_duplicate_runs_count_once(runs_root: Path, tmp_path: Path) -> None:
    collected = tmp_path / "results" / "runs"
    src = runs_root / "paper_highway" / "highway" / "agent2-cnn" / "seed0"
    collect_run.collect_run(src, collected)
    with pytest.warns(UserWarning, match="duplicate"):
        data = loading.load_evaluations([collected, runs_root])
    final = loading.final_evaluations(data)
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
    table = tables.table2(loading.load_evaluations([runs_root]))
    ov = cell(table, "overtake", "agent1", "cnn")
    assert ov["n_seeds"] == 1
    assert ov["performance_index_mean"] == pytest.approx(1.05)
    assert math.isnan(ov["performance_index_std"])  # one seed: no spread
    md = tables.table2_markdown(table, n_runs=5)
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
    table = tables.table2(loading.load_evaluations([runs_root, smoke]))
    assert cell(table, "highway", "agent1", "fcnn")["n_seeds"] == 0
    with pytest.raises(loading.NoRunsError):
        loading.load_evaluations([smoke])
    table = tables.table2(loading.load_evaluations([smoke], exclude_experiments=()))
    assert cell(table, "highway", "agent1", "fcnn")["n_seeds"] == 1
    proc = run_script(
        "aggregate.py",
        smoke,
        "--out",
        tmp_path / "o",
        "--no-figures",
        "--no-docs",
        "--no-analysis",
        "--exclude-experiment",
        "",
    )
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "o" / "table2.md").is_file()


def test_empty_root_fails_clearly(tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(loading.NoRunsError, match=r"no evaluations\.csv found"):
        loading.load_evaluations([empty])
    proc = run_script("aggregate.py", empty, "--out", tmp_path / "out", "--no-docs")
    assert proc.returncode == 2
    assert "no evaluations.csv found under" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "out").exists()


def test_a_named_root_that_does_not_exist_is_named(tmp_path: Path) -> None:
    missing = tmp_path / "nonexistent"
    proc = run_script("aggregate.py", missing, "--out", tmp_path / "out", "--no-docs")
    assert proc.returncode == 2
    assert f"{missing} does not exist" in proc.stderr
    assert "no evaluations.csv" not in proc.stderr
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


def test_command_of_a_resumed_run_is_the_command_that_made_it(
    runs_root: Path, tmp_path: Path
) -> None:
    src = runs_root / "paper_highway" / "highway" / "agent1-cnn" / "seed1"
    hydra_dir = src / ".hydra"
    task = ["env=highway", "agent=agent1", "net=cnn", "seed=1", "resume=true"]
    (hydra_dir / "overrides.yaml").write_text(yaml.safe_dump(task))
    hydra_yaml = yaml.safe_load((hydra_dir / "hydra.yaml").read_text())
    hydra_yaml["hydra"]["mode"] = "RUN"
    hydra_yaml["hydra"]["overrides"] = {
        "hydra": ["hydra.run.dir=/elsewhere/outputs/seed1", "hydra.mode=RUN"],
        "task": task,
    }
    (hydra_dir / "hydra.yaml").write_text(yaml.safe_dump(hydra_yaml))
    command = collect_run.reproduce_command(src).splitlines()
    assert command[-1] == "python -m truck_lanes.run env=highway agent=agent1 net=cnn seed=1"
    comments = "\n".join(command[:-1])
    assert "continued it from a checkpoint with resume=true" in comments
    assert "# Launched with: hydra.run.dir=/elsewhere/outputs/seed1" in comments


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
    aggregate.aggregate([runs_root], tmp_path / "results", figures_on=False, docs=doc)
    generated = (tmp_path / "results" / "table2.md").read_text()
    table = generated.split("\n\n", 1)[1].strip()
    new = doc.read_text()
    assert table in new
    # Only the generated blocks changed.
    assert outside_blocks(new) == outside_blocks(text)
    assert "No seed has runs of both envs 0.1 and 0.2 yet." in new  # no archive given
    assert "No run has 5 evaluations yet." in new  # the synthetic runs are short
    # Regenerating is idempotent.
    aggregate.aggregate([runs_root], tmp_path / "results", figures_on=False, docs=doc)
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
    for p in failure_summary.LANE_PATTERNS:
        assert r[p] == (0 if p == "rear-end" else 1), p
    md = failure_summary.to_markdown(df, "cmd")
    assert "| agent2-cnn | 3 | 6 |" in md and "**agent2-cnn, all 1 seeds**" in md


def test_failure_summary_counts_the_crossings_kinds_as_they_are(tmp_path: Path) -> None:
    from experiments.collision_analysis import CROSSING_KINDS

    kinds = ["in front of a near car", "in front of a near car", "forced braking only"]
    rows = [{"model": "m.zip", "kind": k, "last_actions": "accel2 keep keep"} for k in kinds]
    pd.DataFrame(rows).to_csv(tmp_path / "failures_crossing_agent2-cnn_seed0.csv", index=False)
    r = failure_summary.summarise(tmp_path).loc[0]
    assert (r["env"], r["failed"]) == ("crossing", 3)
    for p in failure_summary.PATTERNS:
        assert r[p] == kinds.count(p), p
    assert set(CROSSING_KINDS) <= set(failure_summary.PATTERNS)
    md = failure_summary.to_markdown(failure_summary.summarise(tmp_path), "cmd")
    assert "| failed | in front of a near car | forced braking only |" in md


def test_learning_speed_finds_each_seeds_first_learned_step_and_the_worst_after(
    runs_root: Path,
) -> None:
    data = loading.load_evaluations([runs_root])
    speed = tables.learning_speed(data)
    # agent1-cnn: both seeds at 1.0 from 50k; seed 1 falls to 0.9 at 100k.
    a1 = cell(speed, "highway", "agent1", "cnn")
    assert a1["seeds"] == "0 1"
    assert (a1["first_learned/seed0"], a1["first_learned/seed1"]) == (50_000, 50_000)
    assert a1["all_learned"] == 50_000
    assert (a1["worst_after"], a1["worst_after_seed"], a1["worst_after_step"]) == (0.9, 1, 100_000)
    assert (a1["evaluations_at_100"], a1["evaluations"]) == (4, 5)
    # agent2-cnn: seed 0 reaches 0.99 at 100k, seed 1 (0.97) never does.
    a2 = cell(speed, "highway", "agent2", "cnn")
    assert a2["first_learned/seed0"] == 100_000 and math.isnan(a2["first_learned/seed1"])
    assert math.isnan(a2["all_learned"]) and math.isnan(a2["worst_after"])
    md = tables.learning_speed_markdown(speed)
    row = "| Highway | Agent1-CNN | 2 | 50k, 50k | 90.0 % from 50k on (seed 1 at 100k) | 4 of 5 |"
    assert row in md
    assert "| Highway | Agent2-CNN | 2 | 100k, never | – | 0 of 4 |" in md
    # A lower threshold counts seed 1 of agent2-cnn as learned at 100k too.
    low = cell(tables.learning_speed(data, learned=0.95), "highway", "agent2", "cnn")
    assert low["all_learned"] == 100_000 and low["worst_after"] == pytest.approx(0.97)
    empty = tables.learning_speed(data.iloc[0:0])
    assert empty.empty and tables.learning_speed_markdown(empty) == "No runs yet.\n"


def test_runs_md_lists_the_steps_a_run_was_resumed_from(runs_root: Path) -> None:
    run_dir = runs_root / "paper_highway" / "highway" / "agent2-cnn" / "seed1"
    # Two restarts, in the format truck_lanes.run logs them, with a done line at the end.
    (run_dir / "run.log").write_text(
        "[t][truck_lanes.run][INFO] - training agent2-cnn on highway, seed 1\n"
        "[t][truck_lanes.run][INFO] - resuming from model_50000.zip (step 50,000, "
        "50,000 transitions in replay)\n"
        "[t][truck_lanes.run][INFO] - resuming from model_1234567.zip (step 1,234,567, "
        "500,000 transitions in replay)\n"
        "[t][truck_lanes.run][INFO] - done: 100,000 steps in 0:02:00 (800 steps/s)\n"
    )
    assert loading.resumed_at(run_dir) == [50_000, 1_234_567]
    assert loading.resumed_at(runs_root) == []  # no run.log there
    md = tables.runs_markdown(loading.load_evaluations([runs_root]))
    rows = {line.split(" | ")[2]: line for line in md.splitlines() if "| Agent2-CNN |" in line}
    assert "| 2 | 50,000, 1,234,567 |" in rows["1"]
    assert f"| {tables.DASH} |" in rows["0"]  # trained in one go


def test_late_training_summarises_the_last_k_evaluations(runs_root: Path, tmp_path: Path) -> None:
    data = loading.load_evaluations([runs_root])
    late = tables.late_training(data, k=2)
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
    late3 = tables.late_training(data, k=3)
    assert list(late3["n_seeds"]) == [1]
    md = tables.late_training_markdown(late, k=2)
    assert (
        "| Highway | Agent1-CNN | 2 | 50k–150k | 95.0 ± 7.1 % | 97.5 ± 3.5 % | 90.0 % | 1 of 2 |"
        in md
    )
    assert "No run has 9 evaluations yet." in tables.late_training_markdown(
        tables.late_training(data, k=9), k=9
    )
    doc = tmp_path / "doc.md"
    doc.write_text(f"a\n{LATE_BEGIN}\nold\n{LATE_END}\nb\n")
    assert tables.embed_block(doc, "late", md)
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


def test_before_after_compares_the_same_seeds_at_a_common_step(tmp_path: Path) -> None:
    old, new = tmp_path / "v01", tmp_path / "v02"
    steps = [1_000_000, 1_050_000, 1_100_000]
    for seed, cf_old, cf_new in ((0, [0.9, 1.0, 0.95], [1.0, 1.0]), (1, [1.0] * 3, [0.8, 1.0])):
        write_run(
            old / "overtake" / "agent2-cnn" / f"seed{seed}",
            env="overtake",
            agent="agent2",
            net="cnn",
            seed=seed,
            steps=steps,
            collision_free=cf_old,
            performance_index=[1.1, 1.1, 1.2],
        )
        # The 0.2 run is still training: it reached 1.05M only.
        write_run(
            new / "overtake" / "agent2-cnn" / f"seed{seed}",
            env="overtake",
            agent="agent2",
            net="cnn",
            seed=seed,
            steps=steps[:2],
            collision_free=cf_new,
            performance_index=[1.15, 1.16],
        )
    # A seed only 0.2 has does not enter the comparison.
    write_run(
        new / "overtake" / "agent2-cnn" / "seed4",
        env="overtake",
        agent="agent2",
        net="cnn",
        seed=4,
        steps=steps,
        collision_free=[0.0] * 3,
        performance_index=[0.5] * 3,
    )
    ba = tables.before_after(loading.load_evaluations([old]), loading.load_evaluations([new]))
    r = cell(ba, "overtake", "agent2", "cnn")
    assert (r["n_seeds"], r["seeds"]) == (2, "0 1")
    assert (r["step_min"], r["step_max"]) == (1_050_000, 1_050_000)
    assert r["v01_collision_free"] == pytest.approx(1.0)  # both seeds at 1.05M
    assert r["v02_collision_free"] == pytest.approx(1.0)
    assert r["v01_performance_index"] == pytest.approx(1.1)
    assert r["v02_performance_index"] == pytest.approx(1.16)
    assert r["v01_late_collision_free"] == pytest.approx((0.95 + 1.0) / 2)
    assert r["v02_late_collision_free"] == pytest.approx((1.0 + 0.9) / 2)
    assert (r["v01_late_perfect"], r["v02_late_perfect"], r["late_evaluations"]) == (3, 3, 4)
    md = tables.before_after_markdown(ba)
    assert "| Overtaking | Agent2-CNN | 2 | 0 1 | 1.05M | 100.0 % | 100.0 % |" in md
    assert "3 of 4" in md
    assert "No seed" in tables.before_after_markdown(tables.before_after(pd.DataFrame(), ba))


def test_dip_phases_against_the_target_updates(tmp_path: Path) -> None:
    # 30k between target copies, an evaluation every 50k: the phases cycle 20k, 10k, 30k.
    assert list(dips.phase(np.array([50_000, 100_000, 150_000, 200_000]), 30_000)) == [
        20_000,
        10_000,
        30_000,
        20_000,
    ]
    steps = list(range(500_000, 1_050_000, 50_000))
    cf = [1.0] * len(steps)
    cf[steps.index(600_000)] = 0.6  # a dip, 600k = 20 x 30k: phase 30k
    cf[steps.index(800_000)] = 0.95  # too shallow for a dip
    cf[-1] = 0.5  # the last evaluation has no right neighbour: no dip
    run = write_run(
        tmp_path / "r" / "overtake" / "agent2-cnn" / "seed0",
        env="overtake",
        agent="agent2",
        net="cnn",
        seed=0,
        steps=steps,
        collision_free=cf,
        performance_index=[1.0] * len(steps),
    )
    config = yaml.safe_load((run / ".hydra" / "config.yaml").read_text())
    config.update({"train": {"target_update_interval": 30_000}, "eval": {"freq": 50_000}})
    (run / ".hydra" / "config.yaml").write_text(yaml.safe_dump(config))
    evals = dips.analyse({"0.2": [tmp_path / "r"]}, tmp_path / "out" / "dips")
    found = dips.dip_list(evals)
    assert list(found["timesteps"]) == [600_000]
    assert list(found["phase"]) == [30_000]
    assert found["drop"].item() == pytest.approx(0.4)
    table = dips.phase_table(evals)
    assert set(table["phase"]) == {10_000, 20_000, 30_000}
    assert table["evaluations"].sum() == len(steps) - 2
    md = (tmp_path / "out" / "dips.md").read_text()
    assert "| 0.2 | Overtaking | Agent2-CNN | 1 |" in md
    assert "1 dips" in md
    assert (tmp_path / "out" / "dips.png").read_bytes()[:8] == PNG_MAGIC


def test_returning_crash_horizon_is_the_overtaking_scenarios() -> None:
    assert failure_summary.overtaking_horizon() == pytest.approx(1000.0)
    assert failure_summary.overtaking_horizon(200.0) == pytest.approx(200.0)


def test_experiments_import_only_the_public_api_of_truck_lanes() -> None:
    import ast
    import importlib

    public = {"truck_lanes", "truck_lanes.sim", "truck_lanes.envs", "truck_lanes.agents"}
    # The command-line entry points are public too: an experiment may run one's own code.
    public |= {"truck_lanes.evaluate", "truck_lanes.render", "truck_lanes.run"}
    for path in sorted((REPO / "experiments").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    assert not alias.name.startswith("truck_lanes."), (path.name, alias.name)
            elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("truck_lanes"):
                assert node.module in public, (path.name, node.module)
                exported = set(importlib.import_module(node.module).__all__)
                for alias in node.names:
                    assert alias.name in exported, (path.name, node.module, alias.name)


def test_experiments_is_imported_as_a_package_not_through_sys_path() -> None:
    patch = re.compile(r"sys\.path\.\w+\(.*" + "experiments")
    for path in (REPO / "tests").glob("*.py"):
        assert not patch.search(path.read_text()), path.name
    assert aggregate.__name__ == "experiments.aggregate"


@pytest.mark.skipif(not (ARCHIVE / "runs").is_dir(), reason="no 0.1 archive")
def test_the_archive_regenerates_its_table2(tmp_path: Path) -> None:
    out = tmp_path / "results"
    proc = run_script(
        "aggregate.py",
        ARCHIVE / "runs",
        "--out",
        out,
        "--no-docs",
        "--no-analysis",
        "--no-figures",
        "--archive",
        ARCHIVE / "runs",
    )
    assert proc.returncode == 0, proc.stderr
    ours = pd.read_csv(out / "table2.csv")
    committed = pd.read_csv(ARCHIVE / "table2.csv")
    cols = ["env", "agent", "net", "n_seeds", "collision_free_mean", "performance_index_mean"]
    pd.testing.assert_frame_equal(ours[cols], committed[cols])
    # The archive against itself: the same numbers before and after.
    ba = pd.read_csv(out / "before_after.csv")
    assert len(ba) == 5
    np.testing.assert_allclose(ba["v01_collision_free"], ba["v02_collision_free"])
    assert "dips / evaluations at 10k" in (out / "dips.md").read_text()


@pytest.mark.skipif(not (ARCHIVE / "runs").is_dir(), reason="no 0.1 archive")
def test_collision_analysis_replays_the_archived_failures() -> None:
    from experiments import collision_analysis

    run = ARCHIVE / "runs" / "overtake" / "agent2-cnn" / "seed1"
    sim = collision_analysis.run_sim_options(run)
    assert sim == {"obs_lane_flags": "front_axle", "obs_distance": 200.0}
    n = 64  # 6 failed episodes among them
    df, summary = collision_analysis.analyse(run / "final_model.zip", "overtake", n, sim)
    committed = pd.read_csv(ARCHIVE / "analysis" / "failures_overtake_agent2-cnn_seed1.csv")
    committed = committed[committed["seed"] < 1_000_000_000 + n]
    assert len(df) == len(committed) > 0
    assert summary["crashes"] + summary["off_road"] == len(df)
    ours = df.sort_values("seed").reset_index(drop=True)
    committed = committed.sort_values("seed").reset_index(drop=True)
    for col in ("seed", "kind", "ego_lane", "setpoint_lane", "last_actions"):
        assert list(ours[col]) == list(committed[col]), col
    np.testing.assert_allclose(ours["time_s"], committed["time_s"])
    np.testing.assert_allclose(ours["ego_speed"], committed["ego_speed"])


def write_crossing_run(run_dir: Path, seed: int, final_cf: float, final_fb: float) -> Path:
    """A synthetic TruckCrossing-v0 run of Agent2-CNN with a forced_braking column."""
    write_run(
        run_dir,
        env="crossing",
        agent="agent2",
        net="cnn",
        seed=seed,
        steps=[50_000, 100_000],
        collision_free=[0.5, final_cf],
        performance_index=[0.4, 0.8 + 0.1 * seed],
        experiment="crossing",
    )
    csv = run_dir / "evaluations.csv"
    frame = pd.read_csv(csv)
    frame.insert(len(frame.columns) - 1, "forced_braking", [2.0, final_fb])
    frame.to_csv(csv, index=False)
    (run_dir / "final_model.zip").write_bytes(b"final")
    return run_dir


CROSSING_BASELINES_CSV = (
    "policy,note,collision_free_%,collisions,performance_index,forced_braking_per_episode\n"
    "reference,reference: critical gap 7.5 s,100.0,0,1.0,0.002\n"
    "gap-4.5s,critical gap varied,99.1,9,1.138,0.441\n"
)


def test_crossing_block_beside_its_reference_and_out_of_table2(
    runs_root: Path, tmp_path: Path
) -> None:
    baselines = tmp_path / "baselines.csv"
    baselines.write_text(CROSSING_BASELINES_CSV)
    without = tmp_path / "without"
    aggregate.aggregate(
        [runs_root], without, figures_on=False, archive=None, crossing_baselines=baselines
    )
    crossing = runs_root / "crossing" / "crossing" / "agent2-cnn"
    write_crossing_run(crossing / "seed0", 0, 0.90, 0.5)
    write_crossing_run(crossing / "seed1", 1, 0.96, 0.1)
    out = tmp_path / "with"
    doc = tmp_path / "doc.md"
    begin, end = tables.block_markers("crossing")
    doc.write_text(f"# Results\n\n{begin}\nold\n{end}\n")
    aggregate.aggregate(
        [runs_root], out, archive=None, docs=doc, crossing_baselines=baselines, band="std"
    )
    # The paper's analyses are those of the grid alone.
    for name in ("table2.md", "table2.csv", "late_training.md", "learning_speed.md", "dips.md"):
        assert (out / name).read_text() == (without / name).read_text(), name
    table = pd.read_csv(out / "table_crossing.csv")
    assert list(table["variant"]) == ["Agent2-CNN", "reference", "gap-4.5s"]
    agent = table.iloc[0]
    assert agent["n_seeds"] == 2
    assert agent["steps_max"] == 100_000
    assert agent["collision_free_mean"] == pytest.approx(0.93)
    assert agent["collision_free_std"] == pytest.approx(np.std([0.90, 0.96], ddof=1))
    assert agent["performance_index_mean"] == pytest.approx(0.85)
    assert agent["forced_braking_mean"] == pytest.approx(0.3)
    assert table.iloc[2]["collision_free_mean"] == pytest.approx(0.991)
    text = doc.read_text()
    assert "old" not in text
    row = "| Agent2-CNN (ours) | 93.0 ± 4.2 % | 0.850 ± 0.071 | 0.300 ± 0.283 | 2 | 100k |"
    assert row in text
    assert "| reference | 100.0 % | 1.000 | 0.002 | – | – | reference: critical gap 7.5 s |" in text
    for name in aggregate.CROSSING_FIGURES:
        assert (out / "figures" / name).read_bytes()[:8] == PNG_MAGIC
    assert "| crossing | Agent2-CNN | 1 |" in (out / "runs.md").read_text()
    # Without crossing runs its variant says so.
    empty = pd.read_csv(without / "table_crossing.csv")
    assert empty.iloc[0]["n_seeds"] == 0
    assert "| Agent2-CNN (ours) | no runs yet |" in (without / "table_crossing.md").read_text()


def test_collect_crossing_run_keeps_forced_braking_and_the_cnn_model(tmp_path: Path) -> None:
    run = write_crossing_run(tmp_path / "xrun" / "seed0", 0, 0.9, 0.5)
    dest = collect_run.collect_run(run, tmp_path / "runs")
    assert dest == tmp_path / "runs" / "crossing" / "agent2-cnn" / "seed0"
    assert "forced_braking" in pd.read_csv(dest / "evaluations.csv").columns
    assert (dest / "final_model.zip").read_bytes() == b"final"
    assert not (dest / "replay_buffer.pkl").exists()
    assert "env=crossing agent=agent2 net=cnn seed=0" in (dest / "COMMAND.txt").read_text()
