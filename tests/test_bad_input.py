"""Bad input to the env and the scripts gets a clear error naming the field, before any work.

(The scripts' training-related refusals live in ``test_train.py`` and ``test_sweep.py``.)
"""

from __future__ import annotations

import json
from pathlib import Path

import mpev2
import numpy as np
import pandas as pd
import pytest
from conftest import load_script
from mpev2.render import write_animation


@pytest.mark.parametrize("count", [2.5, "3", True, (1, 2, 3), (2, 1), -1, None])
def test_domain_with_a_non_integer_count_names_the_field(count: object) -> None:
    dom = mpev2.Domain("bad", init={"agent": count, "target": 2})
    with pytest.raises(ValueError, match=r"bad\.init\['agent'\] must be an int >= 0 or a range"):
        mpev2.parallel_env("spread", dom)


def test_domain_accepts_numpy_ints_and_lists() -> None:
    dom = mpev2.Domain("ok", init={"agent": np.int64(2), "target": [1, 2]})
    env = mpev2.parallel_env("spread", dom)
    obs, _ = env.reset(seed=0)
    assert len(obs) == 2


@pytest.mark.parametrize("seed", [-1, 1.5, "0", True])
def test_reset_with_a_bad_seed_says_what_is_allowed(seed: object) -> None:
    env = mpev2.parallel_env("tag")
    with pytest.raises(ValueError, match=r"reset\(seed=\.\.\.\) must be None or an int >= 0"):
        env.reset(seed=seed)
    env.reset(seed=np.int64(3))  # numpy ints are fine


@pytest.mark.parametrize("fps", [0, -5, 2.5])
def test_write_animation_refuses_bad_fps(tmp_path: Path, fps: object) -> None:
    frames = [np.zeros((4, 4, 3), np.uint8)] * 2
    with pytest.raises(ValueError, match="fps must be an int >= 1"):
        write_animation(frames, tmp_path / "x.gif", fps=fps)
    assert not list(tmp_path.iterdir())


def test_gif_fps_above_100_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # A GIF's frame delay is a whole number of hundredths of a second: 100000 fps used to write delay 0.
    frames = [np.zeros((4, 4, 3), np.uint8)] * 2
    with pytest.raises(ValueError, match=r"fps must be an int in \[1, 100\] for a \.gif, got 101"):
        write_animation(frames, tmp_path / "x.gif", fps=101)
    assert write_animation(frames, tmp_path / "x.gif", fps=100).is_file()
    with pytest.raises(SystemExit) as info:
        load_script("render").main(["--env", "spread", "--out", str(tmp_path / "y.gif"), "--fps", "100000"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "--fps must be an int in [1, 100] for a .gif, got 100000" in err
    assert not (tmp_path / "y.gif").exists()


@pytest.mark.parametrize(("flag", "value"), [("--fps", "0"), ("--seed", "-1")])
def test_render_script_refuses_bad_counts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], flag: str, value: str
) -> None:
    render = load_script("render")
    with pytest.raises(SystemExit) as info:
        render.main(["--env", "spread", "--out", str(tmp_path / "x.gif"), flag, value])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert flag in err and value in err
    assert not (tmp_path / "x.gif").exists()


@pytest.mark.parametrize(("flag", "value"), [("--episodes", "0"), ("--steps", "0"), ("--seed", "-3")])
def test_quickstart_refuses_bad_counts_before_training(
    capsys: pytest.CaptureFixture[str], flag: str, value: str
) -> None:
    quickstart = load_script("quickstart")
    with pytest.raises(SystemExit) as info:
        quickstart.main([flag, value])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert flag in err and value in err


@pytest.mark.parametrize(("flag", "value"), [("--episodes", "0"), ("--seed", "-1")])
def test_evaluate_script_refuses_bad_counts(capsys: pytest.CaptureFixture[str], flag: str, value: str) -> None:
    evaluate = load_script("evaluate")
    with pytest.raises(SystemExit) as info:
        evaluate.main(["--checkpoint", "nowhere", "--env", "spread", flag, value])
    assert info.value.code == 2
    assert flag in capsys.readouterr().err


def test_evaluate_script_refuses_an_unwritable_out_before_any_episode(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # "nowhere" is no checkpoint: the --out error shows that --out is checked before anything is loaded or played.
    blocker = tmp_path / "file"
    blocker.write_text("x")
    for out, words in (
        (blocker / "r.json", [f"--out: output directory {blocker}", "not a directory"]),
        (tmp_path, ["--out:", "is a directory"]),
        ("", ["--out", "expected a path, got ''"]),
    ):
        with pytest.raises(SystemExit) as info:
            load_script("evaluate").main(["--checkpoint", "nowhere", "--env", "spread", "--out", str(out)])
        assert info.value.code == 2
        err = capsys.readouterr().err
        assert all(w in err for w in words) and "--checkpoint" not in err.splitlines()[-1], err


def _report_plan_and_run(tmp_path: Path):
    """A one-run benchmark plan and that run's folder with a valid final_eval.json and eval.csv."""
    import rllib_ff.benchmark as bm
    from rllib_ff.experiment import csv_fields
    from rllib_ff.run_folder import EVAL_CSV

    plan = bm.parse_plan(
        {
            "name": "t",
            "envs": ["spread"],
            "methods": ["qmix_mlp"],
            "seeds": [0],
            "budget": {"total_env_steps": 800, "test_interval": 400, "test_episodes": 2},
            "eval": {"episodes": 2, "seed": 50000},
        }
    )
    out = bm.run_dir(tmp_path, "spread", "qmix_mlp", 0)
    out.mkdir(parents=True)
    done = {"episodes": 2, "seed": 50000, "returns": {d: [-1.0, -2.0] for d in bm.EVAL_DOMAINS}}
    (out / bm.FINAL_EVAL).write_text(json.dumps(done))
    (out / bm.RUN_SPEC).write_text(json.dumps(plan.run_spec("spread", "qmix_mlp", 0)))  # as a real run's
    fields = csv_fields(tuple(bm.EVAL_DOMAINS))
    pd.DataFrame([dict.fromkeys(fields, 0.0), dict.fromkeys(fields, 400.0)]).to_csv(out / EVAL_CSV, index=False)
    return plan, out / bm.FINAL_EVAL, out / EVAL_CSV


def test_report_names_a_damaged_run_file(tmp_path: Path) -> None:
    """``benchmark.py --only-report`` (``collect``) on a truncated final_eval.json or a garbage eval.csv line."""
    from rllib_ff.benchmark.report import collect

    plan, final, csv = _report_plan_and_run(tmp_path)
    results, curves, missing = collect(plan, tmp_path)
    assert len(results) == 6 and len(curves) == 6 and not missing
    good_json, good_csv = final.read_text(), csv.read_text()
    final.write_text(good_json[: len(good_json) // 2])
    with pytest.raises(ValueError, match=rf"^{final}: not readable JSON \(JSONDecodeError"):
        collect(plan, tmp_path)
    final.write_text(json.dumps({"episodes": 2, "seed": 50000, "returns": {"in_domain": [1.0]}}))
    with pytest.raises(ValueError, match=rf"^{final}: returns.ood1 must be a non-empty list of numbers, got None"):
        collect(plan, tmp_path)
    final.write_text(good_json)
    csv.write_text(good_csv + "garbage\n")
    with pytest.raises(ValueError, match=rf"^{csv}: line 4: env_steps='garbage' is missing or not a number"):
        collect(plan, tmp_path)
    csv.write_text(good_csv + "1,2,3,4,5,6,7,8,9,10,11,12,13,14,15,16,17,18,19,20\n")
    with pytest.raises(ValueError, match=rf"^{csv}: not a readable CSV \(ParserError"):
        collect(plan, tmp_path)


def test_quickstart_refuses_an_unwritable_out_before_training(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(SystemExit) as info:
        load_script("quickstart").main(["--out", str(blocker / "q")])
    assert info.value.code == 2
    assert "--out" in capsys.readouterr().err
