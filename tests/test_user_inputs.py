"""Inputs a new user types: each is refused at start in one line, or does what it says.

Every test drives the CLI as a user would (in-process, through its ``main``; see
``tests/test_reliable_runs.py``) or the API a user calls, and asserts the error text, the
exit status and the files left behind. Nothing here trains past the first check.
"""

from __future__ import annotations

import importlib.util
import re
import shlex
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize, initialize_config_dir
from omegaconf import OmegaConf

from tests.test_reliable_runs import REPO, TINY, cli, one_line_error
from truck_lanes.agents.config import RunConfig, TrainConfig
from truck_lanes.cli_common import fields_help, is_user_error
from truck_lanes.envs.truck_env import RewardParams, TruckEnv
from truck_lanes.evaluate import EvaluateConfig, output_paths, run
from truck_lanes.sim.validation import ParamError, UserError, check_choice, check_range

SHIPPED = REPO / "results/runs/highway/agent2-cnn/seed0/final_model.zip"


# --------------------------------------------------------------------------- the vocabulary


def test_check_choice_and_check_range_name_the_field_and_the_allowed_values() -> None:
    with pytest.raises(ParamError, match=r"^env='city' is not allowed: choose one of a, b$"):
        check_choice("env", "city", ("a", "b"))
    # True == 1 and 1.0 == 1, but neither is one of the integers.
    for wrong in (True, 1.0):
        with pytest.raises(ParamError, match="is not allowed"):
            check_choice("n", wrong, (0, 1))
    check_choice("n", 1, (0, 1))
    with pytest.raises(ParamError, match=r"^fps=0 is out of range: allowed >= 1$"):
        check_range(False, "fps", ">= 1", 0)
    assert issubclass(ParamError, UserError) and issubclass(UserError, ValueError)


def test_config_messages_use_the_vocabulary() -> None:
    with pytest.raises(ParamError, match=r"train\.gamma=1\.5 is out of range: allowed \[0, 1\]"):
        TrainConfig(gamma=1.5)
    with pytest.raises(ParamError, match=r"train\.precision='fp8' is not allowed: choose one"):
        TrainConfig(precision="fp8")


def test_user_errors_are_told_from_bugs_by_type(monkeypatch, tmp_path) -> None:
    from truck_lanes.agents import RunRefused

    assert is_user_error(ParamError("x")) and is_user_error(RunRefused("x"))
    assert not is_user_error(ValueError("a bug")) and not is_user_error(OSError("a bug"))
    # A bug inside the command keeps its traceback instead of becoming one line.
    import truck_lanes.evaluate as ev

    def boom(*args, **kwargs):
        raise ValueError("boom inside evaluate")

    monkeypatch.setattr(ev, "evaluate", boom)
    res = cli("evaluate", "policy=stay", "n_episodes=2", f"out_dir={tmp_path}")
    assert res.returncode != 2 and "Traceback" in res.stderr and "boom inside" in res.stderr


# --------------------------------------------------------------------------- evaluate outputs


@pytest.mark.parametrize("model", ["/model.zip", "/tmp/model.zip", "model.zip", "a b/m.zip"])
def test_default_output_name_is_a_file_in_out_dir_for_any_model_path(model, tmp_path) -> None:
    cfg = EvaluateConfig(policy=model, out_dir=str(tmp_path))
    summary, episodes = output_paths(cfg, "highway")
    assert summary.parent == episodes.parent == tmp_path
    assert summary.name.startswith("eval_") and summary.name.endswith("_highway.csv")
    assert " " not in summary.name and Path(model).stem in summary.name


def test_a_model_outside_a_run_folder_evaluates(tmp_path, monkeypatch) -> None:
    shutil.copy(SHIPPED, tmp_path / "model.zip")
    monkeypatch.chdir(tmp_path)
    run(EvaluateConfig(policy="model.zip", env="highway", n_episodes=2, progress=False))
    written = sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*.csv"))
    assert len(written) == 2 and all(p.startswith("outputs/evaluate/eval_") for p in written)


def test_evaluate_writes_under_an_ignored_folder_by_default(tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    run(EvaluateConfig(policy="stay", n_episodes=2, progress=False))
    assert (tmp_path / "outputs/evaluate/eval_stay_highway.csv").is_file()
    assert not list(tmp_path.glob("*.csv"))
    if shutil.which("git") is None:
        pytest.skip("git is not installed: cannot ask whether git ignores the folder")
    ignored = subprocess.run(
        ["git", "check-ignore", "-q", "outputs/evaluate/eval_stay_highway.csv"], cwd=REPO
    )
    assert ignored.returncode == 0, "outputs/evaluate/ is not ignored by .gitignore"


# --------------------------------------------------------------------------- policy=


def test_a_truncated_model_is_named_damaged_once(tmp_path) -> None:
    bad = tmp_path / "final_model.zip"
    bad.write_bytes(SHIPPED.read_bytes()[:20_000])
    res = cli("evaluate", f"policy={bad}", "n_episodes=2", f"out_dir={tmp_path}")
    line = one_line_error(res, f"{bad} is damaged (")
    assert line.count("damaged") == 1 and "note:" not in res.stdout
    assert not list(tmp_path.glob("*.csv"))


def test_a_folder_or_an_empty_policy_is_named(tmp_path) -> None:
    shutil.copy(SHIPPED, tmp_path / "best_model.zip")
    one_line_error(cli("evaluate", f"policy={tmp_path}"), "is a folder", "best_model.zip")
    one_line_error(cli("evaluate", "policy="), "policy='' is empty", "reference")


# --------------------------------------------------------------------------- values at start


@pytest.mark.parametrize(
    ("module", "args", "needle"),
    [
        ("run", ["eval.seed_base=-1"], "eval.seed_base=-1 is out of range"),
        ("run", ["train.buffer_size=10"], "train.buffer_size=10 is out of range"),
        ("evaluate", ["policy=stay", "seed_base=-1"], "seed_base=-1 is out of range"),
        ("render", ["seed=-1", "out=OUT/x.gif"], "seed=-1 is out of range"),
    ],
)
def test_bad_values_are_refused_at_start(module, args, needle, tmp_path) -> None:
    args = [a.replace("OUT", str(tmp_path)) for a in args]
    if module == "run":
        args = [*TINY, f"hydra.run.dir={tmp_path / 'run'}", *args]
    one_line_error(cli(module, *args), needle)
    assert not (tmp_path / "run" / "run.json").exists() and not list(tmp_path.glob("*.gif"))


def test_an_appended_key_is_named_whole_and_leaves_no_run_folder(tmp_path) -> None:
    where = tmp_path / "new" / "run"
    res = cli("run", *TINY, f"hydra.run.dir={where}", "+unknown.key=1")
    one_line_error(res, "unknown key unknown.key ", "+unknown.key=")
    assert not (tmp_path / "new").exists()


def test_a_config_error_leaves_no_folder_but_keeps_an_existing_one(tmp_path) -> None:
    res = cli("run", *TINY, f"hydra.run.dir={tmp_path / 'a' / 'b'}", "train.gamma=1.5")
    one_line_error(res, "train.gamma=1.5")
    assert not (tmp_path / "a").exists()
    old = tmp_path / "old"
    old.mkdir()
    one_line_error(cli("run", *TINY, f"hydra.run.dir={old}", "train.gamma=1.5"), "train.gamma")
    assert old.is_dir()
    # The default run folder lies under the current one: made new, it goes too.
    one_line_error(cli("run", *TINY, "seed=987654", "+unknown.key=1"), "unknown.key")
    assert not (REPO / "outputs/smoke/highway/agent2-cnn/seed987654").exists()


# --------------------------------------------------------------------------- render out=


def test_render_refuses_to_overwrite_unless_forced(tmp_path) -> None:
    out = tmp_path / "ep.gif"
    out.write_bytes(b"earlier work")
    one_line_error(cli("render", f"out={out}", "max_steps=1"), "exists", "force=true")
    assert out.read_bytes() == b"earlier work"
    res = cli("render", f"out={out}", "max_steps=1", "force=true")
    assert res.returncode == 0, res.stderr[-2000:]
    assert out.read_bytes()[:3] == b"GIF"


def test_mp4_without_the_extra_is_one_line_naming_it(tmp_path, monkeypatch) -> None:
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util,
        "find_spec",
        lambda name, *a: None if name == "imageio_ffmpeg" else real(name, *a),
    )
    res = cli("render", f"out={tmp_path / 'ep.mp4'}")
    one_line_error(res, 'pip install "truck_lanes[video]"')
    extras = (REPO / "pyproject.toml").read_text()
    assert 'video = ["imageio-ffmpeg' in extras
    assert "truck_lanes[video]" in (REPO / "README.md").read_text()


# --------------------------------------------------------------------------- sim={...}


def _command_lines() -> list[tuple[Path, list[str]]]:
    found = []
    for path in sorted((REPO / "results").rglob("COMMAND.txt")):
        for line in path.read_text().splitlines():
            words = shlex.split(line) if line.startswith("python -m truck_lanes.run") else []
            if words:
                found.append((path, words[3:]))
    return found


def test_every_committed_command_composes_and_validates() -> None:
    import truck_lanes.run  # noqa: F401  (registers the schema)

    commands = _command_lines()
    assert len(commands) >= 50 and any("env.sim=" in w for _, ws in commands for w in ws)
    # One command per shape: the seeds and run folders differ, the syntax does not.
    shapes = {tuple(re.sub(r"\d+", "N", w) for w in ws): (p, ws) for p, ws in commands}
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        for path, overrides in shapes.values():
            run_cfg = OmegaConf.to_object(compose("config", overrides=overrides))
            assert isinstance(run_cfg, RunConfig), path
            for word in overrides:
                if word.startswith("env.sim="):
                    assert run_cfg.env.sim, (path, word)


def test_the_mapping_form_that_help_shows_works_everywhere() -> None:
    import truck_lanes.evaluate
    import truck_lanes.render
    import truck_lanes.run

    assert "{idm: {T: 1.2}}" in fields_help(truck_lanes.evaluate.__doc__, EvaluateConfig)
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        for form in ("env.sim={idm: {T: 1.2}}", "env.sim.idm.T=1.2"):
            cfg = OmegaConf.to_object(compose("config", overrides=[form]))
            assert cfg.env.sim == {"idm": {"T": 1.2}}, form
        cfg = OmegaConf.to_object(compose("config", overrides=["env.reward={lane_change: -0.5}"]))
        assert cfg.env.reward == {"lane_change": -0.5}
        with pytest.raises(Exception, match="fooo"):
            compose("config", overrides=["env.fooo=1"])  # the dataclass still rejects typos
    with initialize(version_base="1.3", config_path=None):
        for name in ("evaluate_config", "render"):
            cfg = compose(name, overrides=["sim={idm: {T: 1.2}}"])
            assert OmegaConf.to_container(cfg.sim) == {"idm": {"T": 1.2}}, name


# --------------------------------------------------------------------------- the env


def test_a_penalty_of_the_wrong_sign_is_refused() -> None:
    for name in ("collision", "off_road", "near_collision", "lane_change"):
        with pytest.raises(
            ParamError, match=rf"reward\.{name}=100\.0 is out of range: allowed <= 0"
        ):
            RewardParams(**{name: 100.0})
    assert RewardParams(collision=0.0, lane_change=-0.5).lane_change == -0.5


def test_a_bool_or_a_float_action_is_refused() -> None:
    env = TruckEnv(agent="agent1")
    env.reset(seed=0)
    for action in (True, 1.0, np.float32(1.0), np.bool_(True), "1"):
        with pytest.raises(ParamError, match=r"allowed 0 \(stay\), 1 \(left\), 2 \(right\)"):
            env.step(action)  # type: ignore[arg-type]
    for action in (0, np.int64(0), np.array(0)):
        env.step(action)  # type: ignore[arg-type]


def test_the_safety_wrapper_refuses_them_too() -> None:
    from truck_lanes.envs.safety import SafetyWrapper

    env = SafetyWrapper(TruckEnv(agent="agent2"))
    env.reset(seed=0)
    with pytest.raises(ParamError, match="not in the action space"):
        env.step(True)  # type: ignore[arg-type]
    assert isinstance(UserError("x"), ValueError)
