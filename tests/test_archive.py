"""The archived envs 0.1 runs stay reproducible with their explicit 0.1 options."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest
import torch as th
import yaml

from truck_lanes.agents.policy import load_policy
from truck_lanes.envs.evaluation import evaluate

ARCHIVE = Path(__file__).resolve().parent.parent / "results" / "archive" / "v0.1" / "runs"
ARCHIVE_CPU_CAPABILITY = "AVX512"
"""``torch.backends.cpu.get_cpu_capability()`` of the machine that made the archive."""


@pytest.mark.parametrize("run", ["highway/agent2-cnn/seed0", "overtake/agent2-cnn/seed1"])
def test_an_archived_model_evaluates_to_its_committed_final_row(run: str) -> None:
    run_dir = ARCHIVE / run
    cfg = yaml.safe_load((run_dir / ".hydra" / "config.yaml").read_text())
    assert cfg["env"]["sim"] == {"obs_lane_flags": "front_axle", "obs_distance": 200.0}
    last = pd.read_csv(run_dir / "evaluations.csv").iloc[-1]
    result = evaluate(
        load_policy(run_dir / "final_model.zip"), cfg["env"]["name"], 1000, sim=cfg["env"]["sim"]
    )
    assert result.collision_free == last["collision_free"]
    # Bit for bit on the kind of CPU that trained and evaluated the archive; on another (AVX2
    # against AVX-512) the network's float rounding differs and can flip a near-tie decision.
    same_cpu = th.backends.cpu.get_cpu_capability() == ARCHIVE_CPU_CAPABILITY
    tolerance = 1e-12 if same_cpu else 1e-4
    assert result.performance_index == pytest.approx(last["performance_index"], abs=tolerance)
