"""Tests of the paper sweeps (conf/experiment/paper_*.yaml) and the launchers (conf/hydra/launcher).

The grid tests run the real primary config and experiment configs through Hydra's multirun with
a stand-in task that records each job's composed config instead of training, so they check the
expansion (which runs, how long, where they land) in a few seconds. The SLURM test runs two
real smoke trainings through submitit's local executor with the SLURM config's resources.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
CONF = REPO / "conf"
HAS_RUN = (REPO / "truck_lanes" / "run.py").is_file()
needs_run = pytest.mark.skipif(not HAS_RUN, reason="truck_lanes/run.py is not written yet")

# A Hydra app on the real configs whose task records the composed job config.
RECORDER = textwrap.dedent(
    """
    import json, os
    from pathlib import Path

    import hydra
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf

    from truck_lanes.run import CONFIG_PATH  # also registers the RunConfig schema

    @hydra.main(version_base="1.3", config_path=CONFIG_PATH, config_name="config")
    def main(cfg):
        run_cfg = OmegaConf.to_object(cfg)  # runs the schema's checks, like train() does
        hc = HydraConfig.get()
        record = {
            "env": run_cfg.env.name,
            "agent": run_cfg.agent.name,
            "net": run_cfg.net.name,
            "seed": run_cfg.seed,
            "total_timesteps": run_cfg.train.total_timesteps,
            "resume": run_cfg.resume,
            "torch_threads": run_cfg.torch_threads,
            "num": hc.job.num,
            "pid": os.getpid(),
            "launcher": hc.runtime.choices["hydra/launcher"],
            "launcher_cfg": OmegaConf.to_container(hc.launcher),
        }
        out = Path(hc.runtime.output_dir)
        (out / "job.json").write_text(json.dumps(record))

    if __name__ == "__main__":
        Path("launcher_pid.txt").write_text(str(os.getpid()))
        main()
    """
)


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    env.setdefault("HYDRA_FULL_ERROR", "1")
    return env


def record_sweep(tmp_path: Path, *overrides: str) -> list[dict[str, Any]]:
    """Run the recorder app as a multirun in ``tmp_path``; return the jobs' records."""
    app = tmp_path / "recorder.py"
    app.write_text(RECORDER)
    proc = subprocess.run(
        [sys.executable, str(app), *overrides],
        cwd=tmp_path,
        env=_env(),
        capture_output=True,
        text=True,
        check=False,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    records = []
    for path in sorted((tmp_path / "multirun").rglob("job.json")):
        record = json.loads(path.read_text())
        record["dir"] = path.parent.relative_to(tmp_path).as_posix()
        records.append(record)
    return records


@needs_run
def test_paper_highway_grid(tmp_path: Path) -> None:
    # No -m: the experiment itself sets hydra.mode=MULTIRUN.
    jobs = record_sweep(tmp_path, "experiment=paper_highway")
    assert len(jobs) == 5 * 2 * 2
    grid = {(j["agent"], j["net"], j["seed"]) for j in jobs}
    assert grid == {
        (a, n, s) for a in ("agent1", "agent2") for n in ("fcnn", "cnn") for s in range(5)
    }
    for j in jobs:
        assert j["env"] == "highway"
        assert j["dir"] == f"multirun/paper_highway/highway/{j['agent']}-{j['net']}/seed{j['seed']}"
        # Paper: 2M steps, 3M for Agent2-FCNN (docs/training.md).
        expected = 3_000_000 if (j["agent"], j["net"]) == ("agent2", "fcnn") else 2_000_000
        assert j["total_timesteps"] == expected
        assert j["resume"] is True
        assert j["torch_threads"] == 1
    # The longest runs are launched first.
    first = sorted(jobs, key=lambda j: j["num"])[:5]
    assert {(j["agent"], j["net"]) for j in first} == {("agent2", "fcnn")}


@needs_run
def test_paper_overtake_grid_with_the_local_joblib_launcher(tmp_path: Path) -> None:
    jobs = record_sweep(
        tmp_path,
        "-m",
        "experiment=paper_overtake",
        "hydra/launcher=local",
        "hydra.launcher.n_jobs=2",
    )
    assert len(jobs) == 5 * 2
    assert {(j["agent"], j["seed"]) for j in jobs} == {
        (a, s) for a in ("agent1", "agent2") for s in range(5)
    }
    for j in jobs:
        assert (j["env"], j["net"], j["total_timesteps"]) == ("overtake", "cnn", 2_000_000)
        assert j["dir"] == f"multirun/paper_overtake/overtake/{j['agent']}-cnn/seed{j['seed']}"
        assert j["launcher"] == "local"
    # The jobs ran in (at most n_jobs) worker processes, not in the launching one.
    launcher_pid = int((tmp_path / "launcher_pid.txt").read_text())
    assert launcher_pid not in {j["pid"] for j in jobs}
    assert 1 <= len({j["pid"] for j in jobs}) <= 2
    launcher = jobs[0]["launcher_cfg"]
    assert launcher["_target_"].endswith("JoblibLauncher")
    assert launcher["n_jobs"] == 2


@needs_run
def test_command_line_narrows_a_sweep(tmp_path: Path) -> None:
    jobs = record_sweep(tmp_path, "experiment=paper_highway", "agent=agent2", "net=fcnn", "seed=3")
    assert [(j["agent"], j["net"], j["seed"], j["total_timesteps"]) for j in jobs] == [
        ("agent2", "fcnn", 3, 3_000_000)
    ]
    assert jobs[0]["dir"] == "multirun/paper_highway/highway/agent2-fcnn/seed3"


def test_experiments_do_not_choose_a_launcher() -> None:
    # The launcher belongs in the primary config or on the command line (docs/training.md,
    # "Facts measured on the development machine").
    for name in ("paper_highway", "paper_overtake", "bf16_check"):
        cfg = yaml.safe_load((CONF / "experiment" / f"{name}.yaml").read_text())
        defaults = cfg.get("defaults", [])
        assert not any("hydra/launcher" in str(d) for d in defaults), name
        assert "launcher" not in cfg.get("hydra", {}), name
        assert cfg["experiment_name"] == name


def _compose(*overrides: str) -> Any:
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")
    from hydra import compose, initialize_config_dir

    import truck_lanes.run  # noqa: F401  (registers the RunConfig schema)

    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        return compose("config", overrides=list(overrides), return_hydra_config=True)


@needs_run
def test_launcher_configs_compose_against_the_plugin_schemas() -> None:
    local = _compose("experiment=paper_highway", "hydra/launcher=local").hydra.launcher
    assert local._target_.endswith("JoblibLauncher")
    assert local.n_jobs == 2
    assert int(local.batch_size) == 1

    slurm = _compose(
        "experiment=paper_highway", "hydra/launcher=slurm", "hydra.launcher.partition=gpu"
    ).hydra.launcher
    assert slurm._target_.endswith("SlurmLauncher")
    assert slurm.partition == "gpu"
    assert slurm.cpus_per_task == 1
    assert slurm.timeout_min >= 360  # room for a 3M-step FCNN run
    assert slurm.mem_gb >= 2
    assert any("OMP_NUM_THREADS=1" in line for line in slurm.setup)
    # A typo in a field fails at compose time (the plugin's structured schema).
    with pytest.raises(Exception, match="partion"):
        _compose("hydra/launcher=slurm", "hydra.launcher.partion=gpu")


def slurm_settings_for_local() -> list[str]:
    """The SLURM config's resource fields that submitit's local executor shares, as overrides."""
    from hydra_plugins.hydra_submitit_launcher.config import BaseQueueConf, SlurmQueueConf

    shared = set(BaseQueueConf.__dataclass_fields__) & set(SlurmQueueConf.__dataclass_fields__)
    cfg = yaml.safe_load((CONF / "hydra" / "launcher" / "slurm.yaml").read_text())
    out = []
    for key, value in cfg.items():
        if key in shared and value is not None and not (isinstance(value, str) and "${" in value):
            out.append(f"hydra.launcher.{key}={json.dumps(value)}")
    return out


@needs_run
def test_slurm_config_runs_two_smoke_jobs_through_submitit_local(tmp_path: Path) -> None:
    pytest.importorskip("submitit")
    settings = slurm_settings_for_local()
    assert "hydra.launcher.cpus_per_task=1" in settings
    sweep = tmp_path / "sweep"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "truck_lanes.run",
            "-m",
            "experiment=smoke",
            "seed=0,1",
            "hydra/launcher=submitit_local",
            f"hydra.sweep.dir={sweep}",
            *settings,
        ],
        cwd=tmp_path,
        env=_env(),
        capture_output=True,
        text=True,
        check=False,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    for seed in (0, 1):
        run_dir = sweep / "highway" / "agent2-cnn" / f"seed{seed}"
        lines = (run_dir / "evaluations.csv").read_text().splitlines()
        assert lines[0].startswith("timesteps,collision_free,performance_index")
        assert len(lines) >= 2
        assert (run_dir / "final_model.zip").is_file()
        assert (run_dir / ".hydra" / "config.yaml").is_file()
    # submitit ran them as its own jobs, with its logs under the sweep folder.
    assert list((sweep / ".submitit").rglob("*_result.pkl"))
