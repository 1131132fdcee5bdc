"""Rendering: the top-down frames, the "human" error without a display, the render CLI."""

from __future__ import annotations

import dataclasses
import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from truck_lanes.envs import ENV_IDS
from truck_lanes.envs import rendering as R
from truck_lanes.sim.core import Scene
from truck_lanes.sim.validation import UserError

REPO = Path(__file__).resolve().parents[1]


def make_scene(boxes=(), kinds=(), velocities=(), **kw: Any) -> Scene:
    fields: dict[str, Any] = dict(
        n_lanes=3,
        lane_width=3.5,
        setpoint_y=3.5,
        ego_x=500.0,
        oncoming_lanes=(),
        time=0.0,
        distance=0.0,
    )
    fields.update(kw)
    return Scene(
        boxes=np.array(boxes, dtype=float).reshape(-1, 5),
        kinds=tuple(kinds),
        velocities=np.array(velocities, dtype=float).reshape(-1, 2),
        **fields,
    )


def mask(frame: np.ndarray, color: tuple[int, int, int]) -> np.ndarray:
    return np.all(frame == np.array(color, dtype=np.uint8), axis=-1)


@pytest.fixture(scope="module")
def highway_frame() -> tuple[np.ndarray, Scene]:
    env = gym.make(ENV_IDS["highway"], agent="agent1", render_mode="rgb_array")
    env.reset(seed=7)
    frame = env.render()
    scene = env.unwrapped.sim.scene(0)  # type: ignore[attr-defined]
    env.close()
    assert isinstance(frame, np.ndarray)
    return frame, scene


def test_frame_has_shape_dtype_and_content(highway_frame):
    frame, _ = highway_frame
    assert frame.shape == (R.HEIGHT, R.WIDTH, 3)
    assert frame.dtype == np.uint8
    colors = np.unique(frame.reshape(-1, 3), axis=0)
    assert len(colors) > 8  # road, edges, markings, setpoint band, bodies, arrows, text
    assert mask(frame, R.ROAD).mean() > 0.2
    assert mask(frame, R.BODY_COLORS["car"]).sum() > 8 * 100  # 8 cars of ~26x15 px


def test_ego_is_drawn_green_and_black_in_its_lane_at_the_centre(highway_frame):
    frame, scene = highway_frame
    green = mask(frame, R.BODY_COLORS["tractor"])
    black = mask(frame, R.BODY_COLORS["trailer"])
    assert green.sum() > 50 and black.sum() > 200
    rows, cols = np.nonzero(green | black)
    # The camera follows the ego: its bodies straddle the frame centre, tractor in front.
    assert cols.min() < R.WIDTH / 2 < cols.max()
    assert np.nonzero(green)[1].mean() > np.nonzero(black)[1].mean()
    # The ego starts in the middle lane: between the road edges, in their middle third.
    edge_rows = np.nonzero(mask(frame[:, 3:4], R.EDGE)[:, 0])[0]
    top, bottom = edge_rows.min(), edge_rows.max()
    third = (bottom - top) / 3
    assert top + third - 1 <= rows.min() and rows.max() <= bottom - third + 1
    # And the mapping the renderer exposes agrees with the pixels.
    col, row = R.Renderer.world_to_pixel(scene, scene.boxes[0, 0], scene.boxes[0, 1])
    assert green[round(float(row)), round(float(col))]


def band_rows(frame: np.ndarray, col: int = 2) -> np.ndarray:
    """Rows whose pixel in ``col`` has the setpoint band's green tint."""
    px = frame[:, col].astype(int)
    return np.nonzero(px[:, 1] - px[:, 0] > 40)[0]


def test_setpoint_band_follows_the_setpoint_lane():
    renderer = R.Renderer(human=False, fps=10)
    scene = make_scene(setpoint_y=0.0)
    low = band_rows(renderer.draw(scene))
    high = band_rows(renderer.draw(dataclasses.replace(scene, setpoint_y=7.0)))
    assert len(low) > 5 and len(high) == len(low)
    lane_px = 3.5 * R.Renderer.lateral_scale(scene)
    # Lane 0 is the rightmost, drawn lowest; two lanes up moves the band by two lane widths.
    assert low.mean() - high.mean() == pytest.approx(2 * lane_px, abs=1.5)
    _, row0 = R.Renderer.world_to_pixel(scene, 0.0, 0.0)
    assert low.mean() == pytest.approx(float(row0), abs=1.5)


def test_speed_arrows_scale_with_speed_and_oncoming_cars_differ():
    renderer = R.Renderer(human=False, fps=10)
    car = (480.0, 0.0, 0.0, 2.4, 0.9)

    def arrow_pixels(speed: float) -> int:
        frame = renderer.draw(make_scene([car], ["car"], [(speed, 0.0)]))
        col, _ = R.Renderer.world_to_pixel(make_scene(), 480.0 + 2.4, 0.0)
        return int(mask(frame[R.TEXT_BAND :, round(float(col)) + 2 :], R.ARROW).sum())

    slow, fast = arrow_pixels(10.0), arrow_pixels(20.0)
    assert slow > 0
    assert fast / slow == pytest.approx(2.0, rel=0.25)
    oncoming = make_scene(
        [(520.0, 3.5, 0.0, 2.4, 0.9)],
        ["oncoming"],
        [(-20.0, 0.0)],
        n_lanes=2,
        oncoming_lanes=(1,),
        setpoint_y=0.0,
    )
    frame = renderer.draw(oncoming)
    col, row = R.Renderer.world_to_pixel(oncoming, 520.0, 3.5)
    assert tuple(frame[round(float(row)), round(float(col))]) == R.BODY_COLORS["oncoming"]
    assert R.BODY_COLORS["oncoming"] != R.BODY_COLORS["car"]
    # The oncoming lane is tinted; the arrow points against the ego's direction (left).
    _, lane1 = R.Renderer.world_to_pixel(oncoming, 0.0, 3.5 + 1.0)
    _, lane0 = R.Renderer.world_to_pixel(oncoming, 0.0, -1.0)
    assert tuple(frame[round(float(lane1)), 2]) == R.ONCOMING_ROAD
    assert tuple(frame[round(float(lane0)), 2]) == R.ROAD
    rear, _ = R.Renderer.world_to_pixel(oncoming, 520.0 - 2.4, 3.5)
    front, _ = R.Renderer.world_to_pixel(oncoming, 520.0 + 2.4, 3.5)
    arrow_cols = np.nonzero(mask(frame[R.TEXT_BAND :], R.ARROW))[1]  # arrow and outline
    assert arrow_cols.min() < rear - 30 and arrow_cols.max() < front + 2


def test_text_overlay_changes_with_time(highway_frame):
    _, scene = highway_frame
    renderer = R.Renderer(human=False, fps=10)
    a = renderer.draw(scene)[: R.TEXT_BAND]
    b = renderer.draw(dataclasses.replace(scene, time=12.0, distance=300.0))[: R.TEXT_BAND]
    assert mask(a, R.TEXT).sum() > 50
    assert (a != b).any()


def test_human_mode_without_display_says_so(monkeypatch):
    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(RuntimeError, match=r"display.*rgb_array"):
        R.Renderer(human=True, fps=10)
    env = gym.make(ENV_IDS["overtake"], render_mode="human")
    with pytest.raises(RuntimeError, match="display"):
        env.reset(seed=0)  # the first human frame is drawn on reset
    env.close()


class FirstAction:
    """A scripted test policy: always action 0 (stay / keep speed)."""

    def __init__(self, agent: str) -> None:
        self.agent = agent
        self.name = f"first-{agent}"

    def act(self, obs, sim, rows):
        return np.zeros(len(rows), dtype=np.int64)


def test_record_episode_and_gif_have_one_frame_per_decision(tmp_path):
    import imageio.v3 as iio

    from truck_lanes.render import record_episode, write_video

    frames, summary = record_episode("highway", FirstAction("agent1"), seed=1, max_steps=12)
    assert 1 <= summary.steps <= 12
    assert len(frames) == summary.steps + 1
    assert summary.distance > 0
    path = write_video(frames, tmp_path / "sub" / "ep.gif", fps=4)
    read = iio.imread(path, index=None)
    assert read.shape[:3] == (summary.steps + 1, R.HEIGHT, R.WIDTH)


def test_bad_outputs_fail_before_the_episode(monkeypatch):
    from truck_lanes import render as cli

    with pytest.raises(ValueError, match=r"\.gif"):
        cli.check_out("ep.avi")
    real_find_spec = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util,
        "find_spec",
        lambda name, *a: None if name == "imageio_ffmpeg" else real_find_spec(name, *a),
    )
    # A user error (one line, status 2) naming the extra, not an ImportError's traceback.
    with pytest.raises(UserError, match=r'pip install "truck_lanes\[video\]".*\.gif'):
        cli.check_out("ep.mp4")


def test_config_typos_fail_at_compose_time():
    from hydra import compose, initialize
    from hydra.errors import ConfigCompositionException

    import truck_lanes.render  # noqa: F401  (stores the schema)

    with initialize(version_base="1.3", config_path=None):
        cfg = compose("render", overrides=["seed=7", "max_steps=3"])
        assert (cfg.env, cfg.policy, cfg.seed, cfg.max_steps) == (None, "reference", 7, 3)
        with pytest.raises(ConfigCompositionException):
            compose("render", overrides=["sed=7"])
        with pytest.raises(ConfigCompositionException):
            compose("render", overrides=["seed=seven"])


def test_cli_writes_gif_in_callers_folder(tmp_path):
    import imageio.v3 as iio

    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "truck_lanes.render",
            "env=highway",
            "policy=reference",
            "seed=7",
            "out=ep.gif",
            "max_steps=8",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    assert result.returncode == 0, result.stderr
    m = re.search(
        r"\((\d+) frames at 4 fps\): (\d+) steps, distance ([\d.]+) m, "
        r"mean speed ([\d.]+) m/s, collision (True|False)",
        result.stdout,
    )
    assert m, result.stdout
    n_frames, steps = int(m[1]), int(m[2])
    assert n_frames == steps + 1 and 1 <= steps <= 8
    assert str(tmp_path / "ep.gif") in result.stdout
    assert iio.imread(tmp_path / "ep.gif", index=None).shape[0] == n_frames
    # No Hydra run folder, .hydra/ or log file next to the output.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ep.gif"]


def test_a_shielded_episode_says_what_the_shield_did_at_each_decision():
    from collections import Counter

    from truck_lanes.envs.policies import make_policy
    from truck_lanes.envs.safety import SafetyLayer
    from truck_lanes.render import record_episode

    # Random Agent2 actions when overtaking: pull-outs into the oncoming lane that the
    # shield must refuse.
    policy = SafetyLayer(make_policy("random", "overtake", "agent2", seed=2), mode="on")
    _, summary = record_episode("overtake", policy, seed=5, max_steps=25)
    done = [info["safety"] for info in summary.infos]
    kinds = Counter(d["intervention"] for d in done if d["intervention"])
    assert kinds["replaced"] >= 1
    assert summary.interventions == {"replaced": kinds["replaced"], "no_safe": kinds["no_safe"]}
    assert done[-1]["counts"] == summary.interventions
    for d in done:
        if d["intervention"] == "":
            assert d["action"] == d["wanted"]
        elif d["intervention"] == "replaced":
            assert d["action"] != d["wanted"]


def test_render_refuses_a_bad_safety_value_before_simulating(tmp_path):
    from truck_lanes.render import RenderConfig, render
    from truck_lanes.sim.validation import ParamError

    out = tmp_path / "ep.gif"
    with pytest.raises(ParamError, match=r"safety='shield'.*off, rules, on"):
        render(RenderConfig(safety="shield", out=str(out)))
    with pytest.raises(UserError, match="safety=on is not available for env=crossing"):
        render(RenderConfig(env="crossing", policy="scripted", safety="on", out=str(out)))
    assert not out.exists()
