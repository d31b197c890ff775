"""Rendering of campus_delivery_v0: text frames, RGB images, episode files, and the README example."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from envs import encode_action, parallel_env, save_episode
from envs.campus_delivery.render import robot_colour
from multicas.campus import Campus
from multicas.errors import ConfigError


def test_ansi_shows_robots_doors_and_traffic(door_line: Campus, make_corridor) -> None:
    env = parallel_env(campus=door_line, n_robots=2, tasks=[("a", "b"), ("a", "b")], render_mode="ansi")
    env.reset(seed=0)
    first = env.render()
    assert first.splitlines()[0] == "*2. D|. b"  # two robots on office a, a closed door
    env.step({"robot_0": encode_action("east", 3), "robot_1": encode_action("wait", 3)})
    env.step({"robot_0": encode_action("east", 3), "robot_1": encode_action("wait", 3)})
    env.step({"robot_0": encode_action("open", 3), "robot_1": encode_action("wait", 3)})
    text = env.render()
    lines = text.splitlines()
    assert lines[0] == "R1. R0. b"  # robot_0 stands in the (open) door
    assert lines[1].startswith("step 3")
    assert lines[2] == "R0 robot_0: (0,2) east open -> goal (0,4)"
    assert lines[3] == "R1 robot_1: (0,0) -> goal (0,4)"
    env.step({"robot_0": encode_action("east", 3), "robot_1": encode_action("wait", 3)})
    assert env.render().splitlines()[0] == "R1. D/R0b"

    cross = make_corridor(
        "a . C . b",
        '[[obstacle]]\nat = [0, 2]\nregion = "r1"',
        "[dynamics]\ntraffic_entry = [0.0, 0.0, 1.0]\n"
        "traffic_matrix = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]",
    )
    env = parallel_env(campus=cross, n_robots=1, tasks=[("a", "b")], render_mode="ansi")
    env.reset(seed=0)
    assert env.render().splitlines()[0] == "R0. Cb. b"


def test_rgb_frame(tiny8_campus: Campus) -> None:
    env = parallel_env(
        campus=tiny8_campus, n_robots=3, tasks=[("a", "h"), ("c", "f"), ("g", "d")], render_mode="rgb_array", cell_px=10
    )
    env.reset(seed=0)
    img = env.render()
    assert img.shape == (6 * 10, 7 * 10, 3)
    assert img.dtype == np.uint8
    for robot, (r, c) in enumerate([(0, 0), (0, 6), (4, 6)]):
        centre_block = img[r * 10 + 2 : r * 10 + 8, c * 10 + 2 : c * 10 + 8].reshape(-1, 3)
        assert (centre_block == robot_colour(robot)).all(axis=1).any()
    goal_edge = img[5 * 10, 6 * 10 : (6 + 1) * 10]  # robot_0's goal h at (5, 6): outlined in its colour
    assert (goal_edge == robot_colour(0)).all(axis=1).any()
    env.step({a: encode_action("south", 3) for a in env.agents})
    assert not np.array_equal(img, env.render())


def test_human_mode_prints_at_reset_step_and_render(tiny8_campus: Campus, capsys: pytest.CaptureFixture[str]) -> None:
    env = parallel_env(campus=tiny8_campus, n_robots=1, tasks=[("a", "h")], render_mode="human")
    text = parallel_env(campus=tiny8_campus, n_robots=1, tasks=[("a", "h")], render_mode="ansi")
    env.reset(seed=0)
    text.reset(seed=0)
    assert capsys.readouterr().out == text.render() + "\n"  # reset() printed the frame
    env.step({"robot_0": encode_action("east", 3)})
    text.step({"robot_0": encode_action("east", 3)})
    frame = text.render()
    assert "step 1" in frame
    assert capsys.readouterr().out == frame + "\n"  # so did step()
    assert env.render() is None
    assert capsys.readouterr().out == frame + "\n"  # and render() still does
    env.step({"robot_0": encode_action("wait", 1)})
    assert "step 2" in capsys.readouterr().out


def test_other_modes_print_nothing(tiny8_campus: Campus, capsys: pytest.CaptureFixture[str]) -> None:
    for mode in ("ansi", "rgb_array", None):
        env = parallel_env(campus=tiny8_campus, n_robots=2, render_mode=mode)
        env.reset(seed=0)
        env.step({a: encode_action("wait", 3) for a in env.agents})
        assert capsys.readouterr().out == ""


def test_render_without_mode_does_nothing(tiny8_campus: Campus, caplog: pytest.LogCaptureFixture) -> None:
    env = parallel_env(campus=tiny8_campus, n_robots=1)
    env.reset(seed=0)
    assert env.render() is None
    assert "render_mode" in caplog.text


def _frames(campus: Campus, n: int) -> list[np.ndarray]:
    env = parallel_env(campus=campus, n_robots=2, render_mode="rgb_array", cell_px=8)
    env.reset(seed=1)
    frames = [env.render()]
    for _ in range(n - 1):
        env.step({a: encode_action("wait", 3) for a in env.agents})
        frames.append(env.render())
    return frames


def test_save_episode_png_strip_and_gif(tiny8_campus: Campus, tmp_path: Path) -> None:
    frames = _frames(tiny8_campus, 5)
    h, w, _ = frames[0].shape
    strip = save_episode(frames, tmp_path / "strip.png", columns=3, gap=2)
    with Image.open(strip) as img:
        assert img.size == (3 * w + 2 * 2, 2 * h + 2)
        assert np.array_equal(np.asarray(img.convert("RGB"))[:h, :w], frames[0])
    gif = save_episode(frames, tmp_path / "episode.gif", fps=5)
    with Image.open(gif) as img:
        assert img.size == (w, h)
        assert _gif_milliseconds(img) == 5 * 200  # Pillow merges identical frames, keeping the timing


def _gif_milliseconds(img: Image.Image) -> int:
    total = 0
    for k in range(img.n_frames):
        img.seek(k)
        total += img.info["duration"]
    return total


def test_save_episode_errors(tiny8_campus: Campus, tmp_path: Path) -> None:
    frames = _frames(tiny8_campus, 2)
    with pytest.raises(ConfigError, match="no frames"):
        save_episode([], tmp_path / "x.png")
    with pytest.raises(ConfigError, match="unknown image format"):
        save_episode(frames, tmp_path / "x.bmp")
    with pytest.raises(ConfigError, match="shape"):
        save_episode([frames[0], frames[1][:-1]], tmp_path / "x.png")
    with pytest.raises(ConfigError, match="uint8"):
        save_episode([frames[0].astype(np.float32)], tmp_path / "x.png")


README_EXAMPLE = """
import numpy as np
from envs import campus_delivery_v0, save_episode

env = campus_delivery_v0.parallel_env(campus="small", n_robots=3, max_cycles=60, render_mode="rgb_array")
obs, infos = env.reset(seed=0)
rng = np.random.default_rng(0)
frames = [env.render()]
while env.agents:  # random legal (action, level) pairs from each robot's action mask
    actions = {a: int(rng.choice(np.flatnonzero(obs[a]["action_mask"]))) for a in env.agents}
    obs, rewards, terminations, truncations, infos = env.step(actions)
    frames.append(env.render())
save_episode(frames[::6], "episode.png")  # a PNG strip of every 6th frame
save_episode(frames, "episode.gif")       # an animated GIF
print(infos["robot_0"]["action"], infos["robot_0"]["level"], infos["robot_0"]["cost"])
"""


def test_readme_example_runs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)
    exec(compile(README_EXAMPLE, "README example", "exec"), {})
    assert (tmp_path / "episode.png").stat().st_size > 0
    with Image.open(tmp_path / "episode.gif") as img:
        assert _gif_milliseconds(img) == 61 * 250
    assert "'domain': 1.0" in capsys.readouterr().out
