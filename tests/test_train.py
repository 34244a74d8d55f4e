"""``scripts/train.py`` and ``rllib_ff.experiment.run``: bad input, periodic checkpoints, resume.

Fast tests check every refusal before Ray starts (each error names the flag, field or folder).
Slow ones: SIGTERM mid-run then ``--resume`` (the run ends at the requested step count, every
test interval has exactly one ``eval.csv`` row), a refused resume with another configuration, and
a full disk at a periodic save that leaves the previous checkpoint intact.
"""

from __future__ import annotations

import errno
import json
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import ModuleType

import pandas as pd
import pytest
from conftest import load_script

from rllib_ff.configs import parse_set_items
from rllib_ff.experiment import build_config, run
from rllib_ff.run_folder import CHECKPOINT_DIR, EVAL_CSV, RUN_STATE, check_writable_dir, is_finished, read_run_state

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "train.py"
#: A few-second run: tiny mixer, 2 envs per runner, updates from the second iteration on.
TINY_SETS = [
    "mixing_embed_dim=8",
    "hypernet_embed_dim=16",
    "num_envs_per_env_runner=2",
    "train_batch_size=2",
    "replay_buffer_config={capacity: 50}",
    "target_network_update_freq=2",
    "epsilon=[[0, 1.0], [2000, 0.05]]",
]
TINY = parse_set_items(TINY_SETS)


@pytest.fixture(scope="module")
def train() -> ModuleType:
    return load_script("train")


def refused(train: ModuleType, capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    with pytest.raises(SystemExit) as info:
        train.main(["--steps", "1", *argv])  # should the refusal fail, it trains one iteration, not the default 3M
    assert info.value.code == 2
    return capsys.readouterr().err


BASE = ["--env", "spread", "--method", "qmix_mlp"]


@pytest.mark.parametrize(
    ("flag", "value"), [("--steps", "0"), ("--test-interval", "0"), ("--seed", "-1"), ("--num-env-runners", "-1")]
)
def test_bad_counts_are_refused(
    train: ModuleType, capsys: pytest.CaptureFixture[str], tmp_path: Path, flag: str, value: str
) -> None:
    err = refused(train, capsys, [*BASE, "--out", str(tmp_path / "o"), flag, value])
    assert flag in err and value in err


def test_set_values_are_yaml_with_numbers() -> None:
    got = parse_set_items(["lr=1e-3", "grad_clip=5E1", "epsilon=[[0, 1.0], [1e4, 0.05]]", "mixer=qmix"])
    assert got == {"lr": 0.001, "grad_clip": 50.0, "epsilon": [[0, 1.0], [10000.0, 0.05]], "mixer": "qmix"}
    # YAML 1.2 booleans: only true/false; "no" stays a string (and QMIXConfig then refuses it).
    assert parse_set_items(["double_q=no", "a=false", "b=True"]) == {"double_q": "no", "a": False, "b": True}
    assert isinstance(got["lr"], float)
    for bad, words in (("lr", "key=value"), ("=3", "key=value"), ("lr=[1, 2", "lr")):
        with pytest.raises(ValueError, match=words):
            parse_set_items([bad])


def test_partial_flicker_fusion_override_merges_into_the_method() -> None:
    cfg = build_config("spread", "ff_mlp", overrides={"flicker_fusion": {"n_train": {"agent": 3}}})
    ff = cfg.flicker_fusion_config
    assert ff["enabled"] is True and ff["mode"] == "domain_aware" and ff["n_train"] == {"agent": 3}


@pytest.mark.parametrize(
    ("method", "overrides", "field"),
    [
        ("qmix_mlp", {"backbone": "attention"}, "backbone"),
        ("ff_attention", {"backbone": "mlp"}, "backbone"),
        ("qmix_mlp", {"flicker_fusion": {"enabled": True}}, "flicker_fusion.enabled"),
        ("ff_mlp", {"flicker_fusion": {"mode": "uniform"}}, "flicker_fusion.mode"),
        ("ff_mlp", {"flicker_fusion": {"enabled": False}}, "flicker_fusion.enabled"),
        ("qmix_attention", {"refil_lambda": 0.5}, "refil_lambda"),
        ("refil", {"refil_lambda": None}, "refil_lambda"),
    ],
)
def test_override_contradicting_the_method_is_refused(method: str, overrides: dict, field: str) -> None:
    with pytest.raises(ValueError, match=rf"{field}=.*contradicts method '{method}'"):
        build_config("spread", method, overrides=overrides)
    with pytest.raises(ValueError, match="must be a mapping"):
        build_config("spread", "ff_mlp", overrides={"flicker_fusion": "on"})


@pytest.mark.parametrize(
    ("overrides", "words"),
    [
        ({"lrr": 1e-3}, ["override 'lrr'", "did you mean 'lr'", "allowed: [", "'rnn_hidden_dim'"]),
        ({"seed": 3}, ["override 'seed'", "set by the run's seed (scripts: --seed)", "allowed: ["]),
        ({"evaluation_duration": 5}, ["override 'evaluation_duration'", "budget.test_episodes", "allowed: ["]),
        ({"relative_features": -1}, ["override 'relative_features'", "allowed: ["]),
        ({"flicker_fusion": {"bogus": 1}}, ["flicker_fusion: unknown key(s) ['bogus']", "'train_draw'", "'n_train'"]),
    ],
)
def test_unknown_override_key_is_named_with_the_allowed_keys(overrides: dict, words: list[str]) -> None:
    # These used to end in a raw TypeError from QMIXConfig.training() naming no allowed key.
    with pytest.raises(ValueError) as info:
        build_config("spread", "ff_mlp", overrides=overrides)
    assert all(w in str(info.value) for w in words), str(info.value)


def test_flicker_fusion_override_on_a_method_without_it_is_refused() -> None:
    # qmix_mlp has no FlickerFusion: the setting would be accepted and ignored.
    with pytest.raises(ValueError) as info:
        build_config("spread", "qmix_mlp", overrides={"flicker_fusion": {"train_draw": "step"}})
    msg = str(info.value)
    assert "sets ['train_draw']" in msg and "method 'qmix_mlp' has no FlickerFusion" in msg and "'ff_mlp'" in msg
    assert build_config("spread", "qmix_mlp", overrides={"flicker_fusion": {"enabled": False}}).ff_layout() is None


def test_unknown_or_ignored_set_fails_before_ray(
    train: ModuleType, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    err = refused(train, capsys, [*BASE, "--out", str(tmp_path / "o"), "--set", "lrr=1e-3"])
    assert "override 'lrr'" in err and "allowed:" in err
    err = refused(train, capsys, [*BASE, "--out", str(tmp_path / "o"), "--set", "rnn_hidden_dim=100000"])
    assert "QMIXConfig.rnn_hidden_dim=100000" in err and "[1, 4096]" in err
    err = refused(train, capsys, [*BASE, "--set", "flicker_fusion={train_draw: step}", "--out", str(tmp_path / "o")])
    assert "has no FlickerFusion" in err
    assert not (tmp_path / "o").exists()


def test_empty_out_is_refused(train: ModuleType, capsys: pytest.CaptureFixture[str]) -> None:
    err = refused(train, capsys, [*BASE, "--out", ""])  # used to train into the current folder
    assert "--out" in err and "expected a path, got ''" in err


class _RestoresWithPickle:
    """Stands for the algorithm on resume: restores as RLlib does, by unpickling the learner's state file."""

    def restore_from_path(self, path: str) -> None:
        with open(Path(path) / "learner_group" / "learner" / "state.pkl", "rb") as f:
            pickle.load(f)


def test_resume_from_a_truncated_state_file_names_the_file(tmp_path: Path) -> None:
    ckpt = tmp_path / CHECKPOINT_DIR
    state = ckpt / "learner_group" / "learner" / "state.pkl"
    state.parent.mkdir(parents=True)
    state.write_bytes(pickle.dumps({"weights": list(range(1000))})[:100])  # truncated, as by a full disk
    (ckpt / "metadata.json").write_text("{}")
    run_state = {"total_env_steps": 400, "test_interval": 200, "eval_domains": ["in_domain"], "spec": None}
    run_state |= {"rows": [], "env_steps": 200, "next_test": 400, "finished": False, "wall_s": 1.0}
    (ckpt / RUN_STATE).write_text(json.dumps(run_state))
    config = build_config("spread", "qmix_mlp")
    with pytest.raises(ValueError) as info:  # RLlib's own error: UnpicklingError, naming no file
        run(config, total_env_steps=400, test_interval=200, out_dir=tmp_path, resume=True, algo=_RestoresWithPickle())
    msg = str(info.value)
    assert f"cannot restore checkpoint {str(ckpt)!r}" in msg and f"{state} (UnpicklingError" in msg, msg
    assert "metadata.json" not in msg  # the readable files are not blamed


def test_refil_weight_may_be_varied_within_refil() -> None:
    assert build_config("spread", "ff_refil", overrides={"refil_lambda": 0.25}).refil_lambda == 0.25
    assert build_config("spread", "qmix_attention", overrides={"refil_lambda": None}).refil_lambda is None


def test_contradicting_set_fails_before_ray(train: ModuleType, capsys: pytest.CaptureFixture[str], tmp_path) -> None:
    err = refused(train, capsys, [*BASE, "--out", str(tmp_path / "o"), "--set", "backbone=attention"])
    assert "backbone" in err and "qmix_mlp" in err
    err = refused(train, capsys, [*BASE, "--out", str(tmp_path / "o"), "--set", "nonsense"])
    assert "key=value" in err
    for bad in ("lr=-1", "lr=nan", "double_q=no", "rmsprop_eps=-1"):  # -1: RLlib's copy would drop it silently
        err = refused(train, capsys, [*BASE, "--out", str(tmp_path / "o"), "--set", bad])
        assert f"QMIXConfig.{bad.split('=')[0]}" in err, err
    assert not (tmp_path / "o").exists()


def test_output_location_is_checked_before_ray(
    train: ModuleType, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    err = refused(train, capsys, [*BASE, "--out", str(blocker / "run")])
    assert str(blocker) in err and "not a writable directory" in err
    err = refused(train, capsys, [*BASE, "--out", str(blocker)])
    assert "not a directory" in err
    with pytest.raises(ValueError, match="not a directory"):
        check_writable_dir(blocker)


def test_existing_run_needs_resume_and_resume_needs_a_run(
    train: ModuleType, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    out = tmp_path / "run"
    err = refused(train, capsys, [*BASE, "--out", str(out), "--resume"])
    assert "nothing to continue" in err and CHECKPOINT_DIR in err
    out.mkdir()
    (out / EVAL_CSV).write_text("env_steps\n0\n")
    err = refused(train, capsys, [*BASE, "--out", str(out)])
    assert "already holds a run" in err and "--resume" in err


def test_unreadable_run_state_names_the_file(tmp_path: Path) -> None:
    (tmp_path / CHECKPOINT_DIR).mkdir()
    with pytest.raises(ValueError, match=RUN_STATE):
        read_run_state(tmp_path)
    (tmp_path / CHECKPOINT_DIR / RUN_STATE).write_text("{not json")
    with pytest.raises(ValueError, match=RUN_STATE):
        is_finished(tmp_path)
    assert read_run_state(tmp_path / "none") is None


def _train_cmd(out: Path, *extra: str) -> list[str]:
    sets = [a for s in TINY_SETS for a in ("--set", s)]
    return [sys.executable, str(SCRIPT), *BASE, "--seed", "3", "--out", str(out), *sets, *extra]


@pytest.mark.long
@pytest.mark.slow
@pytest.mark.parametrize(("sig", "code"), [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_signal_then_resume_finishes_with_every_interval_once(tmp_path: Path, sig: signal.Signals, code: int) -> None:
    out = tmp_path / "run"
    steps, interval = 4000, 400  # Spread: 200 env steps per iteration with 2 envs
    args = ["--steps", str(steps), "--test-interval", str(interval), "--num-env-runners", "0"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(_train_cmd(out, *args), stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    try:
        deadline = time.time() + 240
        while time.time() < deadline:  # wait for a periodic checkpoint past the first interval
            state = None
            try:
                state = read_run_state(out)
            except ValueError:
                pass  # mid-swap
            if state and state["env_steps"] >= interval:
                break
            assert proc.poll() is None, proc.stderr.read()
            time.sleep(0.2)
        else:
            pytest.fail("no periodic checkpoint within 240 s")
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == code, err
    assert sig.name in err and "continue with:" in err and "--resume" in err
    stopped = read_run_state(out)
    assert not stopped["finished"] and interval <= stopped["env_steps"] < steps
    if sig is signal.SIGINT:
        return  # the resume below does not depend on the signal: SIGTERM's case runs it (the suite's time)
    # Another configuration is refused, naming what differs.
    other = subprocess.run(_train_cmd(out, *args, "--set", "lr=1e-3", "--resume"), capture_output=True, text=True)
    assert other.returncode == 1 and "another configuration" in other.stderr and "lr" in other.stderr
    done = subprocess.run(_train_cmd(out, *args, "--resume"), capture_output=True, text=True, env=env, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    assert f"resumed {out / CHECKPOINT_DIR} at {stopped['env_steps']} env steps" in done.stderr
    assert is_finished(out)
    ev = pd.read_csv(out / EVAL_CSV)
    points = ev["env_steps"].tolist()
    assert points[0] == 0 and points[-1] >= steps
    assert points == sorted(set(points)), "every evaluation exactly once, in order"
    # One row per interval: row i is the first evaluation at or past i * interval.
    assert [p // interval for p in points] == list(range(steps // interval + 1))
    # The resumed run continued the counters: epsilon follows the lifetime env steps.
    assert ev["epsilon"].iloc[-1] == pytest.approx(0.05)
    assert json.loads((out / CHECKPOINT_DIR / RUN_STATE).read_text())["env_steps"] == points[-1]


@pytest.mark.slow
def test_full_disk_at_a_save_keeps_the_previous_checkpoint(ray_session: None, tmp_path: Path) -> None:
    config = build_config("spread", "qmix_mlp", seed=1, overrides=TINY, num_env_runners=0)
    algo = config.build_algo()
    real_save, calls = algo.save_to_path, []

    def save_to_path(path: str, *args, **kwargs):
        calls.append(path)
        if len(calls) == 2:  # the periodic save after the first interval: the disk fills up mid-write
            Path(path, "partial").write_bytes(b"x" * 10)
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_save(path, *args, **kwargs)

    algo.save_to_path = save_to_path
    out = tmp_path / "run"
    try:
        with pytest.raises(OSError, match="No space left"):
            run(config, algo=algo, total_env_steps=1000, test_interval=200, out_dir=out, log=lambda s: None)
    finally:
        algo.stop()
    state = read_run_state(out)  # the step-0 checkpoint, whole
    assert state["env_steps"] == 0 and len(state["rows"]) == 1 and not state["finished"]
    assert not (out / CHECKPOINT_DIR / "partial").exists()
    assert [p.name for p in out.iterdir() if p.name.startswith(".")] == [], "no temp folder left behind"
    assert len(pd.read_csv(out / EVAL_CSV)) == 1


def test_progress_line_shows_the_learner_metrics() -> None:
    """The per-iteration progress line carries the last update's learner metrics in a fixed order
    (REFIL's imagined loss when there is one), and nothing before the first update."""
    from ray.rllib.utils.metrics import ALL_MODULES, LEARNER_RESULTS

    from rllib_ff.experiment import _learner_summary
    from rllib_ff.qmix.constants import LOSS, Q_TOT_MEAN, REFIL_IM_LOSS, TARGET_MEAN, TD_LOSS

    learner = {TARGET_MEAN: 0.25, Q_TOT_MEAN: -0.5, TD_LOSS: 1.0, LOSS: 0.75, REFIL_IM_LOSS: 0.5}
    line = _learner_summary({LEARNER_RESULTS: {ALL_MODULES: learner}})
    assert line == "  loss 0.750  td_loss 1.000  refil_imagined_loss 0.500  q_tot_mean -0.500  target_mean 0.250"
    del learner[REFIL_IM_LOSS]
    assert "refil" not in _learner_summary({LEARNER_RESULTS: {ALL_MODULES: learner}})
    assert _learner_summary({}) == ""
