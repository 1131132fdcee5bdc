"""Learning checks with real training (marked slow: `pytest -m slow`)."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from truck_lanes.agents.config import AgentConfig, EvalConfig, RunConfig, TrainConfig
from truck_lanes.agents.training import train_run


@pytest.mark.slow
def test_agent1_cnn_learns_to_stay_on_the_road(tmp_path: Path) -> None:
    # Random Agent1 actions end every evaluation episode off the road or in a crash
    # (results/sanity_world.md). A short run with the paper's algorithm, on a compressed
    # schedule, must learn the paper's first Agent1 behaviour: safe driving, p̃ near "stay".
    cfg = RunConfig(
        agent=AgentConfig(name="agent1"),
        train=TrainConfig(
            total_timesteps=30_000,
            learning_starts=2_000,
            buffer_size=30_000,
            target_update_interval=1_000,
            exploration_steps=15_000,
        ),
        eval=EvalConfig(freq=10_000, n_episodes=200, save_replay_buffer=False),
        seed=0,
    )
    summary = train_run(cfg, tmp_path)
    rows = pd.read_csv(tmp_path / "evaluations.csv")
    assert list(rows["timesteps"]) == [10_000, 20_000, 30_000]
    assert summary.last_collision_free is not None and summary.last_collision_free >= 0.9
    assert rows["performance_index"].iloc[-1] > 0.85
