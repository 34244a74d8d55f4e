"""Rendering: frames show entities coloured by type, entering entities ringed; GIF output."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import mpev2
import numpy as np
import pytest
from conftest import load_script
from mpev2.render import LEGEND_HEIGHT, PALETTE, render_world, write_animation
from PIL import Image

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def colour_pixels(frame: np.ndarray, colour: np.ndarray) -> int:
    return int((frame == colour).all(axis=-1).sum())


@pytest.mark.parametrize("env_name", mpev2.ENVS)
def test_frames_show_every_type_and_entering_entities(env_name):
    env = mpev2.parallel_env(env_name, "ood2", evaluation=True, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (400 + LEGEND_HEIGHT, 400, 3) and frame.dtype == np.uint8
    first, key = frame[:400], frame[400:]  # the play view; the legend strip below it
    types = mpev2.ENTITY_TYPES[env_name]
    for l in range(len(types)):
        assert colour_pixels(first, PALETTE[l]) > 0, l  # every type is on the field...
        assert colour_pixels(key, PALETTE[l]) > 0, l  # ...and in the colour key
    for l in range(len(types), len(PALETTE)):
        assert colour_pixels(key, PALETTE[l]) == 0, "the key shows the env's types only"
    black_before = colour_pixels(first, np.zeros(3, np.uint8))
    while env.agents:
        env.step(dict.fromkeys(env.agents, 0))
    last = env.render()
    # ood2 adds non-agent entities: they are drawn with a black ring (the legend is never black).
    assert colour_pixels(last[:400], np.zeros(3, np.uint8)) > black_before
    assert colour_pixels(last[400:], np.zeros(3, np.uint8)) == 0
    assert not np.array_equal(last[400:], key), "the step counter moved"
    bare = render_world(env.sim.world, env.scenario, legend=False)
    assert bare.shape == (400, 400, 3) and np.array_equal(bare, last[:400])


def test_render_mode_none_returns_none():
    env = mpev2.parallel_env("spread")
    env.reset(seed=0)
    assert env.render() is None


def test_write_animation_gif_and_bad_suffix(tmp_path):
    frames = [np.full((20, 20, 3), i * 40, np.uint8) for i in range(5)]
    out = write_animation(frames, tmp_path / "a.gif")
    with Image.open(out) as im:
        assert im.n_frames == 5
    with pytest.raises(ValueError, match=r"\.gif or \.mp4"):
        write_animation(frames, tmp_path / "a.png")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.gif"]  # no temp file left behind


def test_render_script_writes_gif(tmp_path, capsys):
    out = tmp_path / "tag.gif"
    assert load_script("render").main(["--env", "tag", "--domain", "ood2", "--out", str(out)]) == 0
    with Image.open(out) as im:
        assert im.n_frames == 201  # reset frame + t_max steps
    assert "wrote" in capsys.readouterr().out


@pytest.mark.parametrize("env_name", ["spread", "guard"])
def test_scenario_module_runs_on_its_own(tmp_path, env_name):
    out = tmp_path / f"{env_name}.gif"
    cmd = [
        sys.executable,
        "-W",
        "error",
        "-m",
        f"mpev2.scenarios.{env_name}",
        "--out",
        str(out),
        "--policy",
        "heuristic",
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert out.exists() and "wrote" in done.stdout
