"""PER through DoubleDQN and the CLI: smoke runs, save/load/resume, uniform unchanged."""

import csv
import hashlib
import io
import json
import pickle
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import stable_baselines3
import torch as th
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from truck_lanes.agents import DoubleDQN, net_policy_kwargs
from truck_lanes.agents.config import RunConfig
from truck_lanes.agents.per import PER_ALPHA, PER_BETA0, PrioritizedReplayBuffer
from truck_lanes.agents.training import train_run

from .stub_env import StubTruckEnv

REPO = Path(__file__).resolve().parent.parent
BASELINE = REPO / "tests" / "data" / "smoke_uniform_v0_2.json"


def compose_run(*overrides: str) -> RunConfig:
    import truck_lanes.run  # noqa: F401  (registers the schema)

    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        run = OmegaConf.to_object(compose("config", overrides=list(overrides)))
    assert isinstance(run, RunConfig)
    return run


def policy_digest(model_zip: Path) -> str:
    """sha256 over the policy's parameters (names and float bytes, in name order)."""
    with zipfile.ZipFile(model_zip) as z:
        state = th.load(io.BytesIO(z.read("policy.pth")), map_location="cpu", weights_only=True)
    h = hashlib.sha256()
    for k in sorted(state):
        h.update(k.encode())
        h.update(state[k].detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def test_replay_group_defaults_to_uniform_and_per_has_schauls_defaults():
    assert compose_run().replay.name == "uniform"
    r = compose_run("replay=per").replay
    assert (r.name, r.alpha, r.beta0, r.eps) == ("per", PER_ALPHA, PER_BETA0, 1e-6)
    assert (r.alpha, r.beta0) == (0.6, 0.4)  # Schaul et al. 2016, Table 3
    run = compose_run("experiment=per")
    assert (run.replay.name, run.agent.name, run.net.name) == ("per", "agent2", "cnn")
    assert run.train.total_timesteps == 2_000_000
    with pytest.raises(ValueError, match=r"replay\.alpha"):
        compose_run("replay=per", "replay.alpha=1.5")
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        hy = compose("config", overrides=["experiment=per"], return_hydra_config=True).hydra
    # Outside aggregate.py's default roots, whose run key has no replay (see per.yaml).
    assert hy.sweep.dir == "multirun_per"
    assert dict(hy.sweeper.params) == {"env": "highway,overtake", "seed": "0,1,2"}


def per_smoke_cfg(total: int = 2000) -> RunConfig:
    cfg = RunConfig()
    cfg.replay.name = "per"
    cfg.replay.beta_steps = 4000
    cfg.train.total_timesteps = total
    cfg.train.learning_starts = 300
    cfg.train.buffer_size = 20_000
    cfg.train.target_update_interval = 400
    cfg.train.exploration_steps = 2000
    cfg.train.compile_update = False
    cfg.eval.freq = 1000
    cfg.eval.n_episodes = 10
    cfg.agent.name = "agent2"
    return cfg


def test_per_smoke_run_trains_saves_loads_and_resumes_with_its_priorities(tmp_path, monkeypatch):
    summary = train_run(per_smoke_cfg(2000), tmp_path)
    assert summary.timesteps == 2000
    with (tmp_path / "replay_buffer.pkl").open("rb") as f:
        saved = pickle.load(f)
    assert isinstance(saved, PrioritizedReplayBuffer) and saved.saved_at_timesteps == 2000
    p = saved.priorities()
    # Updates happened: the priorities spread out from the initial 1 (and not all equal).
    assert p.std() > 0.01 and saved.max_priority > 1.0
    assert saved.beta == pytest.approx(PER_BETA0 + (1 - PER_BETA0) * 2000 / 4000)

    model = DoubleDQN.load(tmp_path / "model_2000.zip")
    assert model.replay_buffer_class is PrioritizedReplayBuffer
    assert model.replay_buffer_kwargs["reports_td_errors"] is True
    model.load_replay_buffer(tmp_path / "replay_buffer.pkl")
    buf = model.replay_buffer
    assert isinstance(buf, PrioritizedReplayBuffer)
    np.testing.assert_array_equal(buf.priorities(), p)
    # β is right straight after the load, from the model's own step count.
    assert buf.num_timesteps == model.num_timesteps == 2000
    assert buf.beta == pytest.approx(0.7)

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tmp_path / "tb"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"train/per_beta", "train/per_max_priority", "train/per_mean_is_weight"} <= tags
    weights = [e.value for e in acc.Scalars("train/per_mean_is_weight")]
    assert all(0.0 < w <= 1.0 for w in weights)

    # The run resumes from its checkpoint with those priorities, and β goes on from 2000.
    cfg = per_smoke_cfg(3000)
    cfg.resume = True
    seen: list[tuple[int, float, np.ndarray]] = []
    real_sample = PrioritizedReplayBuffer.sample_prioritized

    def spy(self, batch_size):
        if not seen:
            seen.append((self.num_timesteps, self.beta, self.priorities()[: len(p)].copy()))
        return real_sample(self, batch_size)

    monkeypatch.setattr(PrioritizedReplayBuffer, "sample_prioritized", spy)
    summary = train_run(cfg, tmp_path)
    assert summary.resumed_from == 2000 and summary.timesteps == 3000
    step, beta, first_p = seen[0]
    assert step == 2001 and beta == pytest.approx(0.4 + 0.6 * 2001 / 4000)
    # The first sample after the resume draws from the saved priorities (plus one new slot).
    np.testing.assert_array_equal(first_p[: len(p)], p)


def test_double_dqn_learn_updates_priorities_of_the_sampled_slots():
    env = StubTruckEnv("agent2", episode_steps=15)
    m = DoubleDQN(
        env=env,
        policy_kwargs=net_policy_kwargs("cnn"),
        buffer_size=2000,
        learning_starts=200,
        replay_buffer_class=PrioritizedReplayBuffer,
        seed=0,
    )
    m.learn(400)
    buf = m.replay_buffer
    assert isinstance(buf, PrioritizedReplayBuffer)
    p = buf.priorities()
    assert (p != 1.0).sum() > 100  # sampled slots got |δ| + ε
    assert buf.num_timesteps == m.num_timesteps == 400


def versions() -> dict[str, str]:
    return {
        "torch": th.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "numpy": np.__version__,
    }


def test_replay_uniform_smoke_run_matches_the_recorded_uniform_run(tmp_path):
    """``replay=uniform`` reproduces, bit for bit, a smoke run recorded without any PER code.

    Bit-for-bit results hold only for the library versions that recorded them, so on any
    other torch, SB3 or numpy this test is SKIPPED and says so in the summary of every run
    (``-rfEs`` in pyproject.toml's addopts); to check new versions, re-record ``BASELINE``
    with them on a checkout of its ``recorded_at_commit``.
    """
    base = json.loads(BASELINE.read_text())
    if base["versions"] != versions():
        pytest.skip(
            f"NOT CHECKED: uniform replay bit for bit against {BASELINE.name}, which was "
            f"recorded with {base['versions']}; this venv has {versions()}"
        )
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "truck_lanes.run",
            "experiment=smoke",
            "replay=uniform",
            f"hydra.run.dir={tmp_path}",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=900,  # the compile at the first update is slow on a loaded machine
    )
    assert res.returncode == 0, res.stderr[-3000:]
    with (tmp_path / "evaluations.csv").open() as f:
        rows = [{k: v for k, v in r.items() if k != "wall_time"} for r in csv.DictReader(f)]
    # Since the final step is evaluated too (docs/runs.md), the run has one row more, at 2,500.
    n = len(base["evaluations"])
    assert rows[:n] == base["evaluations"]
    assert [r["timesteps"] for r in rows[n:]] == ["2500"]
    # The parameters' last bits depend on the CPU's matmul kernels (AVX-512 and AVX2 round
    # differently), so the digest is compared only on the kind of CPU that recorded it.
    if base.get("cpu_capability") == th.backends.cpu.get_cpu_capability():
        assert policy_digest(tmp_path / "final_model.zip") == base["policy_sha256"]
