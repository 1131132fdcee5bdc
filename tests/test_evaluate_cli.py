"""`python -m truck_lanes.evaluate`: scripted policies, a trained model, and error paths."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import pandas as pd
import pytest

import truck_lanes  # noqa: F401
from truck_lanes.agents import DoubleDQN, SB3Policy, net_policy_kwargs
from truck_lanes.envs.evaluation import evaluate
from truck_lanes.evaluate import EvaluateConfig, run


def test_scripted_policy_prints_table_and_writes_csvs(tmp_path: Path, capsys) -> None:
    result = run(
        EvaluateConfig(policy="stay", n_episodes=30, out_dir=str(tmp_path), progress=False)
    )
    out = capsys.readouterr().out
    assert "collision-free" in out and "p̃ histogram" in out
    summary = pd.read_csv(tmp_path / "eval_stay_highway.csv")
    assert summary.loc[0, "collision_free"] == result.collision_free == 1.0
    assert summary.loc[0, "performance_index"] == pytest.approx(result.performance_index)
    episodes = pd.read_csv(tmp_path / "eval_stay_highway_episodes.csv")
    assert len(episodes) == 30
    assert episodes["performance_index"].mean() == pytest.approx(result.performance_index)


def test_trained_model_zip_is_evaluated_like_any_policy(tmp_path: Path) -> None:
    env = gym.make("TruckHighway-v0", agent="agent2")
    model = DoubleDQN(
        env=env, policy_kwargs=net_policy_kwargs("cnn"), learning_starts=10, buffer_size=100, seed=0
    )
    path = tmp_path / "model.zip"
    model.save(path)
    result = run(
        EvaluateConfig(
            policy=str(path), env="highway", n_episodes=20, out_dir=str(tmp_path), progress=False
        )
    )
    direct = evaluate(SB3Policy(model), "highway", 20)
    assert result.agent == "agent2"
    assert set(result.action_shares) == set(direct.action_shares)
    assert result.performance_index == pytest.approx(direct.performance_index, abs=1e-12)
    assert result.collision_free == direct.collision_free


def test_missing_checkpoint_names_the_path(tmp_path: Path) -> None:
    missing = tmp_path / "nowhere" / "model.zip"
    with pytest.raises(FileNotFoundError, match="nowhere"):
        run(EvaluateConfig(policy=str(missing), n_episodes=5, out_dir=str(tmp_path)))
    assert not any(tmp_path.glob("*.csv"))


def test_bad_values_fail_with_the_field(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="env='city' is not allowed"):
        run(EvaluateConfig(policy="stay", env="city", out_dir=str(tmp_path)))
    with pytest.raises(ValueError, match="policy='mobil' is not allowed"):
        run(EvaluateConfig(policy="mobil", out_dir=str(tmp_path)))


def test_cli_typo_fails_at_compose_time(tmp_path: Path) -> None:
    repo = Path(__file__).resolve().parent.parent
    env = {**os.environ, "PYTHONPATH": str(repo)}
    proc = subprocess.run(
        [sys.executable, "-m", "truck_lanes.evaluate", "polcy=stay"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env=env,
    )
    assert proc.returncode != 0
    assert "Key 'polcy' not in 'EvaluateConfig'" in proc.stdout + proc.stderr
    assert not any(tmp_path.iterdir())  # nothing written
