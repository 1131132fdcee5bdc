"""The training CLI: composition, validation, a smoke run, and resume after a kill."""

import csv
import os
import pickle
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

import truck_lanes
from truck_lanes.agents import checkpoints as ck_mod
from truck_lanes.agents.config import RunConfig
from truck_lanes.agents.training import train_run
from truck_lanes.run import CONFIG_PATH

REPO = Path(__file__).resolve().parent.parent
CONF_DIR = str(REPO / "conf")


def run_cli(*overrides: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "truck_lanes.run", *overrides],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def compose_cfg(*overrides: str, hydra_cfg: bool = True):
    import truck_lanes.run  # noqa: F401  (registers the schema)

    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose("config", overrides=list(overrides), return_hydra_config=hydra_cfg)


def rows(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


def steps_of(path: Path) -> list[int]:
    return [int(float(r["timesteps"])) for r in rows(path)]


def test_config_path_points_at_conf():
    assert CONFIG_PATH == "pkg://truck_lanes.conf" or Path(CONFIG_PATH) == REPO / "conf"


def test_bare_config_is_agent2_cnn_highway_with_paper_hyperparameters():
    run = OmegaConf.to_object(compose_cfg(hydra_cfg=False))
    assert isinstance(run, RunConfig)
    assert (run.agent.name, run.net.name, run.env.name) == ("agent2", "cnn", "highway")
    t = run.train
    assert (
        t.total_timesteps,
        t.gamma,
        t.learning_starts,
        t.buffer_size,
        t.batch_size,
        t.target_update_interval,
        t.exploration_steps,
        t.learning_rate,
    ) == (2_000_000, 0.99, 50_000, 500_000, 32, 30_000, 500_000, 2.5e-4)
    assert (t.exploration_initial_eps, t.exploration_final_eps) == (1.0, 0.1)
    assert t.drop_last_transition and t.max_grad_norm is None
    assert (run.eval.freq, run.eval.n_episodes) == (50_000, 1000)
    assert run.net.hidden == [64]


@pytest.mark.parametrize(
    ("agent", "net", "steps", "hidden"),
    [
        ("agent1", "fcnn", 2_000_000, [512, 512]),
        ("agent2", "fcnn", 3_000_000, [512, 512]),
        ("agent1", "cnn", 2_000_000, [64]),
    ],
)
def test_paper_run_lengths_and_run_dir(agent, net, steps, hidden):
    cfg = compose_cfg(f"agent={agent}", f"net={net}", "seed=3", "env=overtake")
    assert cfg.train.total_timesteps == steps and list(cfg.net.hidden) == hidden
    assert cfg.env.id is None  # derived from env.name, not written in conf/env/
    run = OmegaConf.to_object(compose_cfg(f"agent={agent}", "env=overtake", hydra_cfg=False))
    assert run.env.env_id == "TruckOvertake-v0"
    assert cfg.hydra.run.dir == f"outputs/overtake/{agent}-{net}/seed3"
    assert cfg.hydra.sweep.subdir == f"overtake/{agent}-{net}/seed3"


def test_help_lists_every_config_group_of_conf_with_its_options(tmp_path):
    from truck_lanes.run import config_groups, help_text

    text = help_text()
    assert "  replay: per, uniform  (" in text
    assert "agent_net:" not in text  # chosen by ${agent}_${net}, not by the user
    # A group added to conf/ shows without anyone editing the help text.
    conf = tmp_path / "conf"
    for group, option in (("agent", "a1"), ("new_group", "x"), ("new_group", "y")):
        (conf / group).mkdir(parents=True, exist_ok=True)
        (conf / group / f"{option}.yaml").write_text("name: n\n")
    (conf / "config.yaml").write_text("defaults:\n  - agent: a1\n")
    assert config_groups(conf) == {"agent": ["a1"], "new_group": ["x", "y"]}


def test_smoke_experiment_is_small():
    cfg = compose_cfg("experiment=smoke")
    assert cfg.train.total_timesteps <= 3000 and cfg.eval.n_episodes <= 50
    assert cfg.train.learning_starts == 500 and cfg.eval.freq == 1000
    assert cfg.hydra.run.dir.startswith("outputs/smoke/")


@pytest.mark.parametrize(
    ("override", "named"),
    [
        ("train.lerning_rate=0.1", "lerning_rate"),
        ("seed=abc", "seed"),
        ("train.batch_size=1.5", "batch_size"),
        ("agent=agent3", "agent3"),
        ("net.name=rnn", "net.name"),
        ("train.gamma=1.5", "train.gamma"),
    ],
)
def test_bad_override_fails_at_start_naming_it(override, named, tmp_path):
    res = run_cli("experiment=smoke", f"hydra.run.dir={tmp_path}", override, timeout=300)
    assert res.returncode != 0
    assert named in res.stderr + res.stdout
    assert not (tmp_path / "evaluations.csv").exists()


def test_smoke_run_end_to_end(tmp_path):
    res = run_cli("experiment=smoke", f"hydra.run.dir={tmp_path}")
    assert res.returncode == 0, res.stderr[-3000:]
    out = res.stdout + res.stderr
    assert "done: 2,500 steps" in out and "steps/s" in out
    assert f"truck_lanes {truck_lanes.__version__}" in out  # the code version
    assert "torch.compile of the DQN update failed" not in out
    # The last step (2,500) is evaluated too, also off the eval.freq grid.
    assert steps_of(tmp_path / "evaluations.csv") == [1000, 2000, 2500]
    header = rows(tmp_path / "evaluations.csv")[0].keys()
    for col in (
        "collision_free",
        "performance_index",
        "action_share/keep",
        "action_share/right",
        "pi_hist/0",
        "pi_hist/59",
        "wall_time",
    ):
        assert col in header
    for f in (
        "model_1000.zip",
        "model_2000.zip",
        "model_2500.zip",
        "best_model.zip",
        "checkpoint.json",
        "run.json",
        "final_model.zip",
        "replay_buffer.pkl",
        ".hydra/config.yaml",
    ):
        assert (tmp_path / f).is_file(), f
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tmp_path / "tb"))
    acc.Reload()
    scalars = set(acc.Tags()["scalars"])
    for tag in (
        "eval/collision_free",
        "eval/performance_index",
        "eval/action_share/keep",
        "eval/action_share/brake9",
        "rollout/exploration_rate",
        "train/loss",
    ):
        assert tag in scalars, tag
    assert "eval/performance_index_hist" in acc.Tags()["histograms"]
    assert [e.step for e in acc.Scalars("eval/collision_free")] == [1000, 2000, 2500]
    # An existing run is not overwritten by accident.
    again = run_cli("experiment=smoke", f"hydra.run.dir={tmp_path}")
    assert again.returncode != 0 and "resume=true" in again.stdout + again.stderr


def smoke_cfg(total: int = 3000) -> RunConfig:
    cfg = RunConfig()
    cfg.train.total_timesteps = total
    cfg.train.learning_starts = 300
    cfg.train.buffer_size = 20_000
    cfg.train.target_update_interval = 400
    cfg.train.exploration_steps = 2000
    cfg.eval.freq = 1000
    cfg.eval.n_episodes = 20
    return cfg


def test_resume_after_kill_between_csv_row_and_checkpoint(tmp_path, monkeypatch):
    real = ck_mod.save_pickle_atomic
    calls = []

    def dying_save(obj, path):
        calls.append(obj.saved_at_timesteps)
        if len(calls) == 2:  # killed at step 2000, after the csv row, before the buffer
            raise KeyboardInterrupt
        real(obj, path)

    monkeypatch.setattr(ck_mod, "save_pickle_atomic", dying_save)
    with pytest.raises(KeyboardInterrupt):
        train_run(smoke_cfg(), tmp_path)
    assert steps_of(tmp_path / "evaluations.csv") == [1000, 2000]
    monkeypatch.setattr(ck_mod, "save_pickle_atomic", real)
    lines: list[str] = []
    cfg = smoke_cfg()
    cfg.resume = True
    summary = train_run(cfg, tmp_path, printer=lines.append)
    assert summary.resumed_from == 1000 and summary.timesteps == 3000
    assert any("dropped 1 evaluation row" in s for s in lines)
    assert steps_of(tmp_path / "evaluations.csv") == [1000, 2000, 3000]
    with (tmp_path / "replay_buffer.pkl").open("rb") as f:
        buf = pickle.load(f)
    # Every env step since the start is in the buffer once (or was dropped by the rule).
    assert buf.saved_at_timesteps == 3000 and buf.size() + buf.n_dropped == 3000


def test_resume_after_sigkill_loses_and_duplicates_no_row(tmp_path):
    args = [
        sys.executable,
        "-m",
        "truck_lanes.run",
        "experiment=smoke",
        f"hydra.run.dir={tmp_path}",
        "train.total_timesteps=6000",
    ]
    log_path = tmp_path.parent / f"{tmp_path.name}_killed.log"
    with log_path.open("w") as log:
        proc = subprocess.Popen(args, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
    csv_path = tmp_path / "evaluations.csv"
    # Generous: on a loaded machine (training beside the suite) the smoke run is slow, and
    # only the condition, not the time, decides when the kill lands.
    deadline = time.monotonic() + 600
    reached = False
    while time.monotonic() < deadline and proc.poll() is None:
        if (
            (tmp_path / "replay_buffer.pkl").exists()
            and csv_path.exists()
            and len(steps_of(csv_path)) >= 2
        ):
            reached = True
            break
        time.sleep(0.05)
    if not reached:
        proc.kill()
        proc.wait()
        pytest.fail(
            "the run to be killed never had 2 evaluations and a replay buffer "
            f"(exit code {proc.returncode}):\n{log_path.read_text()[-3000:]}"
        )
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    killed_at = steps_of(csv_path)
    assert 2 <= len(killed_at) < 6
    record_at_kill = (
        (tmp_path / "checkpoint.json").read_text()
        if (tmp_path / "checkpoint.json").exists()
        else None
    )
    res = run_cli(
        "experiment=smoke",
        f"hydra.run.dir={tmp_path}",
        "train.total_timesteps=6000",
        "resume=true",
        timeout=600,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert "resuming from model_" in res.stdout + res.stderr
    assert steps_of(csv_path) == [1000, 2000, 3000, 4000, 5000, 6000]
    with (tmp_path / "replay_buffer.pkl").open("rb") as f:
        buf = pickle.load(f)
    # Every env step once: all 6,000, or, where the kill landed between a checkpoint's buffer
    # and its record (the buffer is then refused), the steps since the one resumed from.
    out = res.stdout + res.stderr
    resumed_at = int(
        re.search(r"resuming from model_\d+\.zip \(step ([\d,]+)", out)[1].replace(",", "")
    )
    expected = 6000 - resumed_at if "EMPTY replay buffer" in out else 6000
    assert buf.size() + buf.n_dropped == expected, (
        f"killed with evaluations at {killed_at}, checkpoint.json {record_at_kill}; "
        f"resumed run:\n{out[-3000:]}"
    )
