"""The archived envs 0.1 runs stay reproducible with their explicit 0.1 options, and every
committed model carries the env spec of its run."""

from __future__ import annotations

import shutil
from pathlib import Path

import pandas as pd
import pytest
import torch as th
import yaml

from experiments.check_archive import DEFAULT_TOLERANCE, verdict
from experiments.stamp_env_spec import rewrite_data, stamp, stamp_all
from truck_lanes.agents.policy import load_policy
from truck_lanes.agents.run_dir import ENV_SPEC_ATTR, EnvSpec, read_model_env_spec
from truck_lanes.envs.evaluation import evaluate

RESULTS = Path(__file__).resolve().parent.parent / "results"
ARCHIVE = RESULTS / "archive" / "v0.1" / "runs"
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
    tolerance = 1e-12 if same_cpu else DEFAULT_TOLERANCE
    assert result.performance_index == pytest.approx(last["performance_index"], abs=tolerance)


def test_every_committed_model_carries_the_env_spec_of_its_run_record() -> None:
    lines = stamp_all([RESULTS], check=True)
    assert len(lines) == len(list(RESULTS.rglob("*.zip"))) > 0
    assert all(ln.startswith("ok") for ln in lines), [ln for ln in lines if "ok" not in ln]


def test_stamping_rewrites_only_the_data_member(tmp_path: Path) -> None:
    committed = ARCHIVE / "overtake/agent2-cnn/seed1"
    run = tmp_path / "run"
    shutil.copytree(committed, run)
    model = run / "final_model.zip"
    rewrite_data(model, lambda data: {k: v for k, v in data.items() if k != ENV_SPEC_ATTR})
    assert read_model_env_spec(model) is None
    assert stamp_all([tmp_path]) == [f"stamped   {model} from {run / '.hydra' / 'config.yaml'}"]
    # The weights, the optimizer state, every member's date: the same bytes as committed.
    assert model.read_bytes() == (committed / "final_model.zip").read_bytes()
    spec = read_model_env_spec(model)
    assert spec is not None and (spec.env_id, spec.scenario) == ("TruckOvertake-v0", "overtake")
    assert spec.sim == {"obs_lane_flags": "front_axle", "obs_distance": 200.0}
    # A zip whose spec contradicts its run's record is reported, not overwritten.
    stamp(model, EnvSpec("TruckHighway-v0", "highway", "agent2"))
    (line,) = stamp_all([tmp_path])
    assert line.startswith("DIFFERS") and read_model_env_spec(model).scenario == "highway"


@pytest.mark.parametrize(
    ("evaluated", "expected"),
    [
        ((0.95, 1.1463), "ok"),
        ((0.95, 1.1463 + 3e-6), "~ok"),
        ((0.95, 1.1463 + 3e-4), "DIFF"),
        ((0.96, 1.1463), "DIFF"),
    ],
)
def test_check_archive_tells_exact_close_and_different(
    evaluated: tuple[float, float], expected: str
) -> None:
    """A sixth-decimal p̃ difference across CPUs passes; another share or a larger gap does not."""
    assert verdict((0.95, 1.1463), evaluated, DEFAULT_TOLERANCE) == expected
