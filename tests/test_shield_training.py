"""Shielded training: the layer's interventions counted in training, and
experiments/run_comparison.py (curves and final models of two run roots) on synthetic roots."""

from __future__ import annotations

import json
import math
from collections import Counter
from pathlib import Path

import pandas as pd
import pytest

from experiments import collect_run
from experiments import run_comparison as rc

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
STEPS = [250_000 * k for k in range(1, 9)]
CF_OFF = [0.2, 0.9, 1.0, 0.95, 0.97, 1.0, 0.98, 0.96]
PI_OFF = [0.5, 0.9, 1.05, 1.10, 1.12, 1.15, 1.16, 1.17]
CF_ON = [0.6, 1.0, 1.0, 1.0, 1.0, 1.0, 0.99, 1.0]
PI_ON = [0.8, 0.98, 1.02, 1.12, 1.15, 1.18, 1.19, 1.20]


# --------------------------------------------------------------------------- training counts


def tiny_shielded_cfg(total: int):
    from truck_lanes.agents.config import RunConfig

    cfg = RunConfig(safety="on")
    t = cfg.train
    t.total_timesteps, t.learning_starts, t.buffer_size = total, 100, 5000
    t.exploration_steps, t.target_update_interval, t.compile_update = 300, 200, False
    cfg.eval.freq, cfg.eval.n_episodes = 300, 2
    return cfg


@pytest.fixture
def tally(monkeypatch) -> Counter:
    """Every step of a SafetyWrapper, counted apart from the training's own counter."""
    from truck_lanes.envs.safety import SafetyWrapper

    seen: Counter = Counter()
    real_step = SafetyWrapper.step

    def step(self, action):
        out = real_step(self, action)
        seen["decisions"] += 1
        seen[out[4]["safety"]["intervention"]] += 1
        seen["episodes"] += bool(out[2] or out[3])
        return out

    monkeypatch.setattr(SafetyWrapper, "step", step)
    return seen


def test_shielded_training_counts_the_interventions_across_a_resume(tmp_path, tally) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from truck_lanes.agents.training import train_run

    train_run(tiny_shielded_cfg(300), tmp_path)
    first = json.loads((tmp_path / "run.json").read_text())["safety_interventions"]
    assert first == {
        "from_step": 0,
        "decisions": 300,
        "episodes": tally["episodes"],
        "replaced": tally["replaced"],
        "no_safe": tally["no_safe"],
    }
    assert tally["replaced"] > 0  # random exploration asks for unsafe actions
    cfg = tiny_shielded_cfg(600)
    cfg.resume = True
    train_run(cfg, tmp_path)
    counts = json.loads((tmp_path / "run.json").read_text())["safety_interventions"]
    # The resumed process adds to the checkpoint's counts: the whole run, once each step.
    assert counts["from_step"] == 0 and counts["decisions"] == 600 == tally["decisions"]
    assert (counts["replaced"], counts["no_safe"]) == (tally["replaced"], tally["no_safe"])
    acc = EventAccumulator(str(tmp_path / "tb"))
    acc.Reload()
    assert {"safety/replaced_rate", "safety/no_safe_rate", "safety/replaced"} <= set(
        acc.Tags()["scalars"]
    )
    assert all(0.0 <= e.value <= 1.0 for e in acc.Scalars("safety/replaced_rate"))


def test_a_resume_without_counts_of_its_checkpoint_counts_from_there(tmp_path, tally) -> None:
    from truck_lanes.agents.training import train_run

    train_run(tiny_shielded_cfg(300), tmp_path)
    record = json.loads((tmp_path / "run.json").read_text())
    del record["safety_interventions"]  # as a run made before training counted them
    (tmp_path / "run.json").write_text(json.dumps(record))
    cfg = tiny_shielded_cfg(600)
    cfg.resume = True
    train_run(cfg, tmp_path)
    counts = json.loads((tmp_path / "run.json").read_text())["safety_interventions"]
    assert (counts["from_step"], counts["decisions"]) == (300, 300)


# --------------------------------------------------------------------------- synthetic roots


def write_run(root: Path, seed: int, cf, pi, *, safety=None, counts=None, model=b"") -> Path:
    run = root / "overtake" / "agent2-cnn" / f"seed{seed}"
    run.mkdir(parents=True)
    pd.DataFrame({"timesteps": STEPS, "collision_free": cf, "performance_index": pi}).to_csv(
        run / "evaluations.csv", index=False
    )
    record = {
        "format": 1,
        "scenario": "overtake",
        "env_kwargs": {"agent": "agent2", "sim": {}, "reward": {}},
        "agent": "agent2",
        "net": "cnn",
        "seed": seed,
    }
    if safety is not None:
        record["safety"] = safety
    if counts is not None:
        record["safety_interventions"] = counts
    (run / "run.json").write_text(json.dumps(record))
    if model:
        (run / "final_model.zip").write_bytes(model)
    return run


COUNTS = {"from_step": 0, "decisions": 2000, "episodes": 40, "replaced": 30, "no_safe": 2}


@pytest.fixture
def roots(tmp_path):
    a, b = tmp_path / "runs", tmp_path / "runs_shield"
    write_run(a, 0, CF_OFF, PI_OFF, model=b"A0")  # no safety key: the paper's, off
    write_run(a, 1, CF_OFF, [p + 0.01 for p in PI_OFF], safety="off", model=b"A1")
    write_run(b, 0, CF_ON, PI_ON, safety="on", counts=COUNTS, model=b"B0")
    write_run(b, 1, CF_ON, PI_ON, safety="off")  # an unshielded run in the shield root
    return a, b


class FakeEvaluator:
    """Stands in for the harness: figures from the model's bytes and the mode; records calls."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, str, int, int]] = []

    def __call__(self, model, env, sim, mode, seed_base, episodes):
        self.calls.append((model.read_bytes().decode(), mode, seed_base, episodes))
        on = mode == "on"
        return {
            "collision_free": 1.0 if on else 0.9,
            "pi": 1.2 if on else 1.1,
            "interventions": 0.5 if on else 0.0,
            "no_safe": 0.01 if on else math.nan,
        }


def shield_cmp(seeds=(0, 1)) -> rc.Comparison:
    return rc.comparison_for("safety", None, None, ["overtake"], list(seeds))


def test_curves_training_counts_and_pending_rows(roots, tmp_path) -> None:
    a, b = roots
    out = tmp_path / "out"
    fake = FakeEvaluator()
    with pytest.warns(UserWarning, match="safety 'off', expected 'on'"):
        table = rc.compare(a, b, shield_cmp(), out, episodes=7, evaluate=fake, figures=True)
    t = table.set_index(["training", "seed"])
    off0, on0 = t.loc[("unshielded", 0)], t.loc[("shielded", 0)]
    assert off0["first_step_collision_free_100"] == 750_000  # the 3rd evaluation
    assert on0["first_step_collision_free_100"] == 500_000
    assert on0["first_step_pi_ge_1"] == 750_000
    assert on0["last5_pi"] == pytest.approx(sum(PI_ON[-5:]) / 5)
    assert on0["n_late_at_100"] == 4 and on0["late_worst_collision_free"] == pytest.approx(0.99)
    assert math.isnan(t.loc[("shielded", 1)]["final_step"])  # the stray off run: pending
    assert on0["train_interventions"] == 32 and on0["train_interventions_per_episode"] == 0.8
    assert off0["train_safety"] == "off" and math.isnan(off0["train_decisions"])
    # 3 models x 2 sets x 2 modes, on the named seed bases.
    assert len(fake.calls) == 12
    assert {c[2] for c in fake.calls} == {1_000_000_000, 3_000_000_000}
    assert {c[3] for c in fake.calls} == {7}
    assert on0["heldout_on_pi"] == 1.2 and on0["eval_off_collision_free"] == 0.9
    assert math.isnan(t.loc[("shielded", 1)]["eval_on_pi"])
    md = (out / "comparison.md").read_text()
    assert "| shielded | 1 | pending | pending |" in md
    assert "32 interventions in 2,000 decisions (1.60 %; 0.80 per episode" in md
    assert "unshielded, seed 0: trained without a layer" in md
    assert "| unshielded | 0 | 90.0 % | 1.100 | 100.0 % | 1.200 | 0.500 | 0.010 |" in md
    assert "heldout episodes (seeds 3,000,000,000 + i)" in md
    assert (out / "curves.png").read_bytes()[:8] == PNG_MAGIC
    saved = pd.read_csv(out / "comparison.csv")
    assert len(saved) == 4 and saved["model"].notna().sum() == 3


def test_keep_existing_evaluates_only_changed_models(roots, tmp_path) -> None:
    a, b = roots
    out = tmp_path / "out"
    with pytest.warns(UserWarning):
        rc.compare(a, b, shield_cmp(), out, episodes=7, evaluate=FakeEvaluator(), figures=False)
    (b / "overtake" / "agent2-cnn" / "seed0" / "final_model.zip").write_bytes(b"B0, retrained")
    again = FakeEvaluator()
    with pytest.warns(UserWarning):
        table = rc.compare(
            a, b, shield_cmp(), out, episodes=7, evaluate=again, keep_existing=True, figures=False
        )
    assert {c[0] for c in again.calls} == {"B0, retrained"} and len(again.calls) == 4
    assert table["eval_on_pi"].notna().sum() == 3
    other = FakeEvaluator()  # other episodes: nothing kept
    with pytest.warns(UserWarning):
        rc.compare(
            a, b, shield_cmp(), out, episodes=8, evaluate=other, keep_existing=True, figures=False
        )
    assert len(other.calls) == 12


def test_nothing_there_yet_is_all_pending_and_draws(tmp_path) -> None:
    out = tmp_path / "out"
    table = rc.compare(tmp_path / "none", tmp_path / "none2", shield_cmp(), out)
    assert table["final_step"].isna().all() and table["model"].isna().all()
    md = (out / "comparison.md").read_text()
    assert md.count("| **shielded** mean | n = 0 |") == 1
    assert (out / "curves.png").read_bytes()[:8] == PNG_MAGIC


def test_cli_without_models_and_its_errors(roots, tmp_path, capsys) -> None:
    a, b = roots
    out = tmp_path / "out"
    argv = ["--a", str(a), "--b", str(b), "--key", "safety", "--out", str(out)]
    with pytest.warns(UserWarning):
        assert rc.main([*argv, "--no-models", "--no-figures"]) == 0
    captured = capsys.readouterr()
    assert "3 of 4 runs found, 3 final models" in captured.err
    md = (out / "comparison.md").read_text()
    assert "Made by `python -m experiments.run_comparison --a" in md
    assert "| unshielded | 0 | – | – |" in md  # a model that was not evaluated
    with pytest.raises(SystemExit, match="--values: needed for --key 'algo'"):
        rc.comparison_for("algo", None, None, ["overtake"], [0])
    with pytest.raises(SystemExit, match=r"--values: \['shield'\] not allowed for safety"):
        rc.comparison_for("safety", ["off", "shield"], None, ["overtake"], [0])


def test_run_json_decides_the_arm_and_older_runs_read_as_off(tmp_path) -> None:
    from experiments.run_dirs import read_run_info

    old = write_run(tmp_path, 0, CF_OFF, PI_OFF)
    assert rc.key_value(read_run_info(old), "safety") == "off"
    legacy = write_run(tmp_path / "l", 0, CF_OFF, PI_OFF, safety=True)
    assert rc.key_value(read_run_info(legacy), "safety") == "rules"
    new = write_run(tmp_path / "n", 0, CF_ON, PI_ON, safety="on")
    assert rc.key_value(read_run_info(new), "safety") == "on"


def test_collect_run_takes_a_shield_folder_and_keeps_safety_on(tmp_path) -> None:
    src = tmp_path / "outputs" / "overtake" / "agent2-cnn-shield" / "seed0"
    write_run(tmp_path / "tmp", 0, CF_ON, PI_ON, safety="on", counts=COUNTS, model=b"M")
    src.parent.mkdir(parents=True)
    (tmp_path / "tmp" / "overtake" / "agent2-cnn" / "seed0").rename(src)
    (src / "tb").mkdir()
    (src / "tb" / "events.out.tfevents.1").write_bytes(b"tb")
    dest = collect_run.collect_run(src, tmp_path / "runs_shield")
    assert dest == tmp_path / "runs_shield" / "overtake" / "agent2-cnn" / "seed0"
    record = json.loads((dest / "run.json").read_text())
    assert record["safety"] == "on" and record["safety_interventions"] == COUNTS
    assert (dest / "final_model.zip").read_bytes() == b"M" and not (dest / "tb").exists()


def test_checkpoints_are_evaluated_under_the_layer_and_drawn(roots, tmp_path) -> None:
    a, b = roots
    run = b / "overtake" / "agent2-cnn" / "seed0"
    for step in (250_000, 500_000, 750_000):
        (run / f"model_{step}.zip").write_bytes(f"ckpt {step}".encode())
    out = tmp_path / "out"
    fake = FakeEvaluator()
    with pytest.warns(UserWarning):
        rc.compare(a, b, shield_cmp(), out, sets=["eval"], modes=["off"], episodes=7,
                   evaluate=fake, checkpoint_every=500_000, checkpoint_episodes=3)  # fmt: skip
    ckpt = pd.read_csv(out / "checkpoints.csv")
    # seed 0 of b: the 500k checkpoint and the final model; a's runs: their final models.
    assert list(ckpt.loc[ckpt["arm"] == "shielded", "timesteps"]) == [500_000, 2_000_000]
    assert set(ckpt["mode"]) == {"on"} and set(ckpt["episodes"]) == {3}
    assert ckpt["pi"].eq(1.2).all() and len(ckpt) == 4
    assert ("ckpt 500000", "on", 1_000_000_000, 3) in fake.calls
    md = (out / "comparison.md").read_text()
    assert "| shielded | 0 | 500k | on | 3 | 100.0 % | 1.200 | 0.50 |" in md
    assert (out / "curves.png").read_bytes()[:8] == PNG_MAGIC
    again = FakeEvaluator()
    with pytest.warns(UserWarning):
        rc.compare(a, b, shield_cmp(), out, sets=["eval"], modes=["off"], episodes=7,
                   evaluate=again, keep_existing=True, checkpoint_every=500_000,
                   checkpoint_episodes=3)  # fmt: skip
    assert again.calls == []
