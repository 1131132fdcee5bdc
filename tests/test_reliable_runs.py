"""Reliable runs (docs/runs.md): run.json, resume refusals, the lock, damaged checkpoints,
Ctrl-C and SIGTERM, a full disk, one-line user errors, and evaluate/render on the model's
own env.

Each test drives the real CLI (a subprocess) or ``train_run`` as a user would, and asserts
the error text, the exit status and the files left behind. The trainings are tiny (a few
hundred steps, uncompiled updates) so the file stays fast.
"""

from __future__ import annotations

import contextlib
import errno
import importlib
import io
import json
import logging
import os
import pickle
import shutil
import signal
import socket
import subprocess
import sys
import time
import traceback
from pathlib import Path

import pytest
import torch
from stable_baselines3 import DQN

from truck_lanes.agents import DoubleDQN
from truck_lanes.agents.checkpoints import ResumePoint, write_checkpoint_record
from truck_lanes.agents.config import RunConfig
from truck_lanes.agents.run_dir import RunRefused, read_model_env_spec, snapshot
from truck_lanes.agents.training import train_run

REPO = Path(__file__).resolve().parent.parent
ARCHIVE_MODEL = REPO / "results/archive/v0.1/runs/highway/agent2-cnn/seed0/final_model.zip"
TINY = [
    "experiment=smoke",
    "train.total_timesteps=600",
    "train.learning_starts=100",
    "train.exploration_steps=300",
    "train.target_update_interval=200",
    "train.compile_update=false",
    "eval.freq=300",
    "eval.n_episodes=5",
]


def cli(module: str, *args: str, env: dict | None = None, timeout: float = 180):
    """``python -m truck_lanes.<module> *args``, run in this process through its ``main``.

    The same code path as the command line (Hydra's parsing, the error reporting, the exit
    status) without paying for a new interpreter and numba's cache load per call.
    """
    mod = importlib.import_module(f"truck_lanes.{module}")
    out, err = io.StringIO(), io.StringIO()
    saved_argv, saved_env, saved_cwd = sys.argv, dict(os.environ), os.getcwd()
    sys.argv = [f"truck_lanes.{module}", *args]
    os.environ.update(env or {})
    os.chdir(REPO)
    rc = 0
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                mod.main()
            except SystemExit as exc:
                rc = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
            except Exception:
                traceback.print_exc()
                rc = 1
    finally:
        sys.argv = saved_argv
        os.environ.clear()
        os.environ.update(saved_env)
        os.chdir(saved_cwd)
        logging.getLogger().handlers.clear()  # Hydra's job logging of this run
    return subprocess.CompletedProcess(args, rc, out.getvalue(), err.getvalue())


def one_line_error(res: subprocess.CompletedProcess, *needles: str) -> str:
    """The run failed with status 2 and a single ``error:`` line naming ``needles``."""
    err = res.stderr.strip()
    assert res.returncode == 2, (res.returncode, res.stdout[-2000:], err[-2000:])
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in res.stdout + res.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


@pytest.fixture(autouse=True)
def _restore_flush_denormal():
    yield
    torch.set_flush_denormal(False)  # train_run turns it on for the whole process


def tiny_cfg(total: int = 600, **eval_kw) -> RunConfig:
    cfg = RunConfig()
    t = cfg.train
    t.total_timesteps, t.learning_starts, t.buffer_size = total, 100, 5000
    t.exploration_steps, t.target_update_interval, t.compile_update = 300, 200, False
    cfg.eval.freq, cfg.eval.n_episodes = 300, 5
    for k, v in eval_kw.items():
        setattr(cfg.eval, k, v)
    return cfg


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory) -> Path:
    """One tiny run through the CLI, with a sim override, shared by the tests below."""
    run_dir = tmp_path_factory.mktemp("cli") / "run"
    res = cli("run", *TINY, f"hydra.run.dir={run_dir}", "+env.sim={obs_distance:300}")
    assert res.returncode == 0, res.stderr[-3000:]
    return run_dir


def copy_run(src: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "run"
    shutil.copytree(src, dst)
    return dst


# --------------------------------------------------------------------------- item 1


def test_run_describes_itself_in_run_json_and_in_the_model_zip(cli_run: Path) -> None:
    record = json.loads((cli_run / "run.json").read_text())
    assert record["format"] == 1
    assert (record["env_id"], record["scenario"]) == ("TruckHighway-v0", "highway")
    assert record["env_kwargs"] == {"agent": "agent2", "sim": {"obs_distance": 300}, "reward": {}}
    assert (record["agent"], record["net"], record["seed"]) == ("agent2", "cnn", 0)
    assert (record["replay"], record["safety"]) == ("uniform", "off")
    assert record["total_timesteps"] == record["done_timesteps"] == 600
    assert record["status"] == "finished" and record["last_checkpoint"] == "model_600.zip"
    assert record["truck_lanes_version"] and record["started"] and record["wall_time_s"] > 0
    assert json.loads((cli_run / "checkpoint.json").read_text())["model"] == "model_600.zip"
    # The zip carries the same spec, and a plain SB3 load still works and keeps it.
    spec = read_model_env_spec(cli_run / "final_model.zip")
    assert spec is not None and spec.sim == {"obs_distance": 300}
    model = DQN.load(cli_run / "final_model.zip", device="cpu")
    assert model.truck_lanes_env["env_kwargs"]["sim"] == {"obs_distance": 300}


def test_evaluate_builds_the_models_env_and_refuses_a_changed_view(cli_run, tmp_path) -> None:
    model = str(cli_run / "final_model.zip")
    ok = cli("evaluate", f"policy={model}", "n_episodes=3", f"out_dir={tmp_path}")
    assert ok.returncode == 0, ok.stderr[-2000:]
    assert "obs_distance': 300" in ok.stdout and "from the model zip" in ok.stdout
    bad = cli("evaluate", f"policy={model}", "n_episodes=3", "+sim={obs_distance:1000}")
    one_line_error(bad, "obs_range 300 -> 1000", "force=true")
    forced = cli(
        "evaluate", f"policy={model}", "n_episodes=3", "+sim={obs_distance:1000}", "force=true",
        f"out_dir={tmp_path}",
    )  # fmt: skip
    assert forced.returncode == 0 and "warning: force=true" in forced.stdout
    # render does the same, before it simulates (and writes no episode.gif).
    res = cli("render", f"policy={ARCHIVE_MODEL}", "+sim={obs_lane_flags:setpoint}")
    one_line_error(res, "obs_lane_flags 'front_axle' -> 'setpoint'")
    assert not (REPO / "episode.gif").exists()


def test_archived_model_is_evaluated_with_its_01_observation(tmp_path) -> None:
    from truck_lanes.agents.policy import load_policy
    from truck_lanes.envs.evaluation import evaluate

    res = cli("evaluate", f"policy={ARCHIVE_MODEL}", "n_episodes=40", f"out_dir={tmp_path}")
    assert res.returncode == 0, res.stderr[-2000:]
    assert "'obs_lane_flags': 'front_axle'" in res.stdout and "from the model zip" in res.stdout
    (summary,) = tmp_path.glob("eval_highway_agent2-cnn_seed0_final_model_highway.csv")
    import pandas as pd

    row = pd.read_csv(summary).iloc[0]
    old = {"obs_lane_flags": "front_axle", "obs_distance": 200.0}
    direct = evaluate(load_policy(ARCHIVE_MODEL), "highway", 40, sim=old)
    assert row["performance_index"] == pytest.approx(direct.performance_index, abs=1e-12)


@pytest.mark.slow
def test_archived_model_reproduces_its_last_evaluation_row(tmp_path) -> None:
    res = cli("evaluate", f"policy={ARCHIVE_MODEL}", f"out_dir={tmp_path}", timeout=600)
    assert res.returncode == 0
    assert "99.20 %" in res.stdout and "1.0771" in res.stdout


OVERTAKE_MODEL = REPO / "results/runs/overtake/agent2-cnn/seed0/final_model.zip"


def test_a_model_moved_out_of_its_run_folder_keeps_its_env(tmp_path) -> None:
    moved = tmp_path / "model.zip"
    shutil.copyfile(OVERTAKE_MODEL, moved)
    out = tmp_path / "moved.csv"
    res = cli("evaluate", f"policy={moved}", "n_episodes=3", f"out={out}")
    assert res.returncode == 0, res.stderr[-2000:]
    assert "overtake (TruckOvertake-v0), agent2" in res.stdout
    assert "from the model zip" in res.stdout
    assert out.read_text().splitlines()[1].split(",")[1] == "overtake"  # the env column


def test_a_model_without_a_recorded_env_needs_env(tmp_path) -> None:
    from experiments.stamp_env_spec import rewrite_data

    bare = tmp_path / "model.zip"
    shutil.copyfile(OVERTAKE_MODEL, bare)
    rewrite_data(bare, lambda data: {k: v for k, v in data.items() if k != "truck_lanes_env"})
    assert read_model_env_spec(bare) is None
    out = f"out={tmp_path / 'bare.csv'}"
    res = cli("evaluate", f"policy={bare}", "n_episodes=3", out)
    one_line_error(res, "does not record its training env", "env=", "highway, overtake")
    assert not any(tmp_path.glob("*.csv"))
    res = cli("render", f"policy={bare}", f"out={tmp_path / 'ep.gif'}")
    one_line_error(res, "does not record its training env", "env=")
    ok = cli("evaluate", f"policy={bare}", "env=overtake", "n_episodes=3", out)
    assert ok.returncode == 0, ok.stderr[-2000:]
    assert "using env=overtake" in ok.stdout


# --------------------------------------------------------------------------- item 2


@pytest.mark.parametrize(
    ("module", "args", "needles"),
    [
        ("run", ["+train.lerning_rate=0.1"], ["train.lerning_rate", "train.learning_rate"]),
        ("render", ["+fsp=1"], ["fsp", "did you mean fps"]),
        ("evaluate", ["+n_episode=3"], ["n_episode", "n_episodes"]),
    ],
)
def test_accepted_input_is_used_or_refused_at_start(module, args, needles, tmp_path) -> None:
    res = (
        cli(module, *TINY[:1], f"hydra.run.dir={tmp_path}/r", *args)
        if module == "run"
        else (cli(module, *args))
    )
    one_line_error(res, *needles)
    assert not (tmp_path / "r").exists() or not any((tmp_path / "r").iterdir())


def test_env_name_alone_picks_the_scenarios_own_env_id(tmp_path) -> None:
    # The env id is derived from the scenario, so env.name=overtake is env=overtake.
    res = cli("run", *TINY, "train.total_timesteps=200", "eval.freq=200",
              f"hydra.run.dir={tmp_path}/r", "env.name=overtake")  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    record = json.loads((tmp_path / "r" / "run.json").read_text())
    assert (record["env_id"], record["scenario"]) == ("TruckOvertake-v0", "overtake")


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a torch without CUDA")
def test_device_cuda_on_a_cpu_only_torch_fails_at_start(tmp_path) -> None:
    res = cli("run", *TINY, f"hydra.run.dir={tmp_path}", "device=cuda")
    one_line_error(res, "device='cuda'", "device=cpu")
    assert not any(tmp_path.iterdir())


# --------------------------------------------------------------------------- item 3


def test_resume_with_a_changed_config_is_refused_leaving_the_run_as_it_was(
    cli_run, tmp_path
) -> None:
    run = copy_run(cli_run, tmp_path)
    before = list(snapshot(run))
    res = cli(
        "run", *TINY, f"hydra.run.dir={run}", "+env.sim={obs_distance:300}", "resume=true",
        "train.learning_rate=0.001", "env=overtake",
    )  # fmt: skip
    line = one_line_error(res, "resume refused", "train.learning_rate: 0.00025 -> 0.001")
    assert "env.name: 'highway' -> 'overtake'" in line
    assert list(snapshot(run)) == before  # byte for byte
    # The same config again is accepted: nothing left to do, nothing changed either.
    same = cli("run", *TINY, f"hydra.run.dir={run}", "+env.sim={obs_distance:300}", "resume=true")
    assert same.returncode == 0 and "nothing to do" in same.stdout + same.stderr
    assert [f for f in snapshot(run) if f[0] != "run.log"] == [
        f for f in before if f[0] != "run.log"
    ]


def test_resume_without_a_replay_buffer_continues_with_an_empty_one(tmp_path) -> None:
    train_run(tiny_cfg(600, save_replay_buffer=False), tmp_path)
    assert not (tmp_path / "replay_buffer.pkl").exists()
    cfg = tiny_cfg(900, save_replay_buffer=False)
    cfg.resume = True
    lines: list[str] = []
    summary = train_run(cfg, tmp_path, printer=lines.append)
    assert summary.resumed_from == 600 and summary.timesteps == 900
    assert any("EMPTY replay buffer" in s and "save_replay_buffer=false" in s for s in lines)
    steps = [int(r.split(",")[0]) for r in (tmp_path / "evaluations.csv").read_text().split()[1:]]
    assert steps == [300, 600, 900]  # continued, not restarted from step 0


def test_a_buffer_of_a_later_step_is_refused_and_not_trained_on(tmp_path) -> None:
    # A kill after the buffer of the step-600 checkpoint was written and before its record:
    # checkpoint.json still names step 300, the buffer holds the transitions up to 600.
    train_run(tiny_cfg(600), tmp_path)
    write_checkpoint_record(
        tmp_path,
        ResumePoint(300, tmp_path / "model_300.zip", tmp_path / "replay_buffer.pkl"),
    )
    cfg = tiny_cfg(900)
    cfg.resume = True
    lines: list[str] = []
    summary = train_run(cfg, tmp_path, printer=lines.append)
    text = "\n".join(lines)
    assert "belongs to step 600, not 300" in text and "EMPTY replay buffer" in text
    assert summary.resumed_from == 300 and summary.timesteps == 900
    with (tmp_path / "replay_buffer.pkl").open("rb") as f:
        buf = pickle.load(f)
    # Steps 301-900 once each, not also the refused buffer's 1-600.
    assert buf.size() + buf.n_dropped == 600


def test_damaged_checkpoint_is_named_and_the_previous_one_used(tmp_path) -> None:
    train_run(tiny_cfg(600), tmp_path)
    damaged = tmp_path / "model_600.zip"
    damaged.write_bytes(damaged.read_bytes()[:500])
    (tmp_path / "replay_buffer.pkl").write_bytes(b"\x80\x05trunc")
    cfg = tiny_cfg(900)
    cfg.resume = True
    lines: list[str] = []
    summary = train_run(cfg, tmp_path, printer=lines.append)
    text = "\n".join(lines)
    assert f"checkpoint {damaged} is damaged" in text
    assert "falling back to model_300.zip (step 300)" in text
    # The run did save a buffer: the note says whose it is, not that there is none.
    assert "EMPTY replay buffer (replay_buffer.pkl belongs to step 600, whose model is " in text
    assert "saved none" not in text
    assert summary.resumed_from == 300 and summary.timesteps == 900
    steps = [int(r.split(",")[0]) for r in (tmp_path / "evaluations.csv").read_text().split()[1:]]
    assert steps == [300, 600, 900]


def test_a_run_without_checkpoint_json_resumes_from_its_newest_model(tmp_path) -> None:
    train_run(tiny_cfg(600), tmp_path)
    (tmp_path / "checkpoint.json").unlink()  # as a run made before the record
    cfg = tiny_cfg(900)
    cfg.resume = True
    lines: list[str] = []
    summary = train_run(cfg, tmp_path, printer=lines.append)
    assert summary.resumed_from == 600 and summary.timesteps == 900
    assert not any("EMPTY" in s for s in lines)  # the buffer saved at step 600 was used
    (line,) = [s for s in lines if "resuming from model_600.zip" in s]
    assert int(line.split(", ")[1].split()[0].replace(",", "")) > 500, line  # transitions


def _full_disk(monkeypatch, target: str) -> None:
    """Make the second write of ``target`` fail half-way with ENOSPC, as a full disk does."""
    full = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    if target == "model_600.zip":
        real_save = DoubleDQN.save

        def save(self, path, *args, **kwargs):
            if "model_600" in str(path):
                Path(path).write_bytes(b"PK\x03\x04 the first bytes of a zip")
                raise full
            return real_save(self, path, *args, **kwargs)

        monkeypatch.setattr(DoubleDQN, "save", save)
        return
    real_fsync, seen = os.fsync, []

    def fsync(fd: int) -> None:
        # The data is in the file (written, flushed) when fsync reports the full disk.
        if Path(os.readlink(f"/proc/self/fd/{fd}")).name.startswith(target):
            seen.append(fd)
            if len(seen) == 2:
                raise full
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="reads /proc/self/fd")
@pytest.mark.parametrize("target", ["model_600.zip", "replay_buffer.pkl", "evaluations.csv"])
def test_a_full_disk_names_the_file_leaves_nothing_partial_and_the_run_resumes(
    target, tmp_path, monkeypatch
) -> None:
    """Through the command line: one line, status 2, the command that resumes."""
    _full_disk(monkeypatch, target)
    run = tmp_path / "run"
    res = cli("run", *TINY, f"hydra.run.dir={run}")
    line = one_line_error(
        res, f"cannot write {run / target} (No space left on device): free space on the disk"
    )
    assert line.count("cannot write") == 1 and line.endswith(f"hydra.run.dir={run} resume=true")
    assert not [p.name for p in run.iterdir() if ".tmp" in p.name]
    assert not (run / "run.lock").exists()
    rows = (run / "evaluations.csv").read_text()
    assert rows.endswith("\n") and all(len(r.split(",")) > 5 for r in rows.split())
    monkeypatch.undo()
    res = cli("run", *TINY, f"hydra.run.dir={run}", "resume=true", "train.total_timesteps=900")
    assert res.returncode == 0, res.stderr[-2000:]
    assert "resuming from model_300.zip" in res.stdout + res.stderr
    steps = [int(r.split(",")[0]) for r in (run / "evaluations.csv").read_text().split()[1:]]
    assert steps == [300, 600, 900]


def test_an_unwritable_folder_names_the_file_and_the_fix(tmp_path, monkeypatch) -> None:
    from truck_lanes.agents.run_dir import write_json_atomic

    def refuse(src, dst):  # the folder became read-only after the temporary file was written
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(src))

    monkeypatch.setattr(os, "replace", refuse)
    with pytest.raises(RunRefused) as info:
        write_json_atomic(tmp_path / "run.json", {"status": "running"})
    assert str(info.value) == (
        f"cannot write {tmp_path / 'run.json'} (Permission denied): make {tmp_path} writable, "
        "then resume the run"
    )
    assert list(tmp_path.iterdir()) == []  # neither the file nor its temporary copy


def test_lock_stops_a_second_run_and_a_stale_lock_is_taken_over(cli_run, tmp_path) -> None:
    run = copy_run(cli_run, tmp_path)
    alive = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    try:
        (run / "run.lock").write_text(
            json.dumps({"host": socket.gethostname(), "pid": alive.pid, "since": "now"})
        )
        before = list(snapshot(run))
        res = cli(
            "run", *TINY, f"hydra.run.dir={run}", "+env.sim={obs_distance:300}", "resume=true"
        )
        one_line_error(res, f"in use by process {alive.pid}")
        assert list(snapshot(run)) == before
    finally:
        alive.kill()
        alive.wait()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (run / "run.lock").write_text(
        json.dumps({"host": socket.gethostname(), "pid": dead.pid, "since": "then"})
    )
    res = cli(
        "run", *TINY, f"hydra.run.dir={run}", "+env.sim={obs_distance:300}", "resume=true",
        "train.total_timesteps=700",
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    assert f"took over the stale lock of process {dead.pid}" in res.stdout + res.stderr
    assert not (run / "run.lock").exists()
    # One event file per training process: the resume added one, not an empty extra.
    assert len(list((run / "tb").glob("events.out.tfevents.*"))) == 2


def test_train_run_refuses_a_directory_locked_elsewhere(tmp_path) -> None:
    (tmp_path / "run.lock").write_text(json.dumps({"host": "other", "pid": 1, "since": "now"}))
    with pytest.raises(RunRefused, match="locked by process 1 on host other"):
        train_run(tiny_cfg(), tmp_path)


# --------------------------------------------------------------------------- item 5


def test_ctrl_c_saves_a_checkpoint_and_prints_the_resume_command(tmp_path) -> None:
    run = tmp_path / "run"
    args = [*TINY, "train.total_timesteps=100000", f"hydra.run.dir={run}"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "truck_lanes.run", *args],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (run / "checkpoint.json").exists():
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 130, out[-2000:]
    assert "Traceback" not in out
    record = json.loads((run / "run.json").read_text())
    assert record["status"] == "interrupted"
    n = record["done_timesteps"]
    assert (run / f"model_{n}.zip").is_file()
    assert json.loads((run / "checkpoint.json").read_text())["timesteps"] == n
    (command,) = [
        ln.split("continue with: ")[1] for ln in out.splitlines() if "continue with" in ln
    ]
    assert command.endswith("resume=true") and f"hydra.run.dir={run}" in command
    # The printed command continues the run (to a nearby end, for the test's time).
    words = command.split()[3:]
    total = f"train.total_timesteps={n + 50}"
    res = cli("run", *[w for w in words if not w.startswith("train.total_timesteps")], total)
    assert res.returncode == 0, res.stderr[-2000:]
    assert f"resuming from model_{n}.zip" in res.stdout + res.stderr


def test_sigterm_checkpoints_like_ctrl_c(tmp_path) -> None:
    run = tmp_path / "run"
    args = [*TINY, "train.total_timesteps=100000", f"hydra.run.dir={run}"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "truck_lanes.run", *args],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (run / "checkpoint.json").exists():
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)  # what timeout(1) and SLURM's pre-emption send
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 130, out[-2000:]
    assert "Traceback" not in out
    record = json.loads((run / "run.json").read_text())
    assert record["status"] == "interrupted"
    n = record["done_timesteps"]
    assert (run / f"model_{n}.zip").is_file()
    assert json.loads((run / "checkpoint.json").read_text())["timesteps"] == n
    (line,) = [ln for ln in out.splitlines() if "continue with" in ln]
    assert f"interrupted (SIGTERM) at step {n:,}" in line
    assert line.endswith("resume=true") and f"hydra.run.dir={run}" in line


@pytest.mark.parametrize(
    ("module", "args", "needles"),
    [
        ("run", ["hydra.run.dir=EXISTING"], ["already holds a run", "resume=true"]),
        ("evaluate", ["policy=/nonexistent/model.zip"], ["/nonexistent/model.zip"]),
        ("evaluate", ["polcy=stay"], ["polcy"]),
        ("evaluate", ["policy=stay", "out_dir=/proc/nope"], ["out_dir='/proc/nope'"]),
        ("run", ["seed=abc"], ["seed"]),
        ("run", ["+env.sim={decision_interval:0}"], ["sim.decision_interval=0"]),
        ("render", ["out=/proc/x.gif"], ["out='/proc/x.gif'", "cannot write"]),
        ("render", ["fps=0"], ["fps=0"]),
        ("render", ["max_steps=0"], ["max_steps=0"]),
        ("render", ["out=x.png"], [".gif, .mp4"]),
    ],
)
def test_user_errors_are_one_line_with_status_2(module, args, needles, cli_run, tmp_path) -> None:
    args = [a.replace("EXISTING", str(cli_run)) for a in args]
    if module == "run":
        where = (
            []
            if any(a.startswith("hydra.run.dir") for a in args)
            else [f"hydra.run.dir={tmp_path}"]
        )
        args = [*TINY, *where, *args]
    one_line_error(cli(module, *args), *needles)


def test_debug_and_hydra_full_error_show_the_trace() -> None:
    for res in (
        cli("render", "fps=0", "--debug"),
        cli("render", "fps=0", env={"HYDRA_FULL_ERROR": "1"}),
    ):
        assert res.returncode != 0 and "Traceback" in res.stderr and "fps=0" in res.stderr


def test_render_checks_before_simulating_and_creates_no_folder(tmp_path) -> None:
    out = tmp_path / "missing" / "dir" / "x.gif"
    res = cli("render", f"out={out}")
    one_line_error(res, "does not exist", "create it first")
    assert not (tmp_path / "missing").exists()


def test_evaluate_never_overwrites_an_earlier_result(tmp_path) -> None:
    for _ in range(2):
        res = cli("evaluate", "policy=stay", "n_episodes=2", f"out_dir={tmp_path}")
        assert res.returncode == 0, res.stderr[-2000:]
    names = sorted(p.name for p in tmp_path.glob("*.csv"))
    assert names == [
        "eval_stay_highway-2.csv",
        "eval_stay_highway-2_episodes.csv",
        "eval_stay_highway.csv",
        "eval_stay_highway_episodes.csv",
    ]
    one_line_error(
        cli("evaluate", "policy=stay", "n_episodes=2", f"out={tmp_path}/eval_stay_highway.csv"),
        "exists",
    )


def test_first_numba_compile_is_announced(tmp_path, monkeypatch, capsys) -> None:
    from truck_lanes.cli_common import announce_compile

    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    announce_compile()
    assert "compiling the simulator, once" in capsys.readouterr().out
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "core.advance-157.py311.nbi").write_bytes(b"")
    announce_compile()
    assert capsys.readouterr().out == ""


# --------------------------------------------------------------------------- item 6


def test_help_describes_groups_and_fields_without_internal_ones() -> None:
    res = cli("run", "--help")
    assert res.returncode == 0
    assert "agent_net:" not in res.stdout and "  agent: agent1, agent2" in res.stdout
    experiment_line = next(ln for ln in res.stdout.splitlines() if "experiment:" in ln)
    for name in ("paper_highway", "paper_overtake", "smoke"):
        assert name in experiment_line
    assert "train.learning_rate=0.00025  RMSProp learning rate" in res.stdout
    ev = cli("evaluate", "--help")
    assert ev.returncode == 0 and "force=False" in ev.stdout and "out=None" in ev.stdout
