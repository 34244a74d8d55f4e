"""``scripts/sweep.py`` end to end, as a user runs it (subprocesses, real Ray Tune, tiny budgets).

- A sweep whose driver is SIGKILLed mid-run (once Tune's saved state holds a finished trial and a
  running one with a checkpoint) and then resumed with ``--resume`` finishes with every trial
  terminated; the finished trial is kept as it was (its checkpoints untouched), the interrupted
  one continues from its checkpoint, and every trial reports each interval exactly once, each
  report with its gradient updates so far (growing) and a finite TD loss.
- On a two-node local ``ray.cluster_utils.Cluster`` (``RAY_ADDRESS``), two concurrent trials run
  on both nodes.
- A bad config is refused with a message naming the file and the field.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from conftest import two_node_cluster

from rllib_ff.qmix.constants import TD_LOSS
from rllib_ff.sweep import ENV_STEPS, NODE_ID, NUM_GRADIENT_UPDATES, SMOKE_FIXED

ROOT = Path(__file__).resolve().parents[1]
BUDGET = {"total_env_steps": 800, "test_interval": 400, "test_episodes": 2}
#: Five reports per trial: long enough for Tune to save its state while a trial runs.
LONG_BUDGET = {"total_env_steps": 2000, "test_interval": 400, "test_episodes": 2}


def write_config(path: Path, lrs: list[float], *, budget: dict = BUDGET) -> Path:
    cfg = {
        "env": "spread",
        "method": "qmix_mlp",
        "num_samples": 1,
        "metric": "eval_team_return_mean",
        "mode": "max",
        "budget": budget,
        "search_space": {"lr": {"grid": lrs}},
        "fixed": SMOKE_FIXED,
    }
    path.write_text(yaml.safe_dump(cfg))
    return path


def sweep_cmd(config: Path, storage: Path, *extra: str) -> list[str]:
    return [sys.executable, str(ROOT / "scripts" / "sweep.py"), str(config), "--storage", str(storage), *extra]


def sweep_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    return {**env, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1", **extra}


def reports(trial_dir: Path) -> list[dict]:
    f = trial_dir / "result.json"
    if not f.exists():
        return []
    return [json.loads(line) for line in f.read_text().splitlines() if line.strip()]


def trials(experiment: Path) -> dict[str, list[dict]]:
    if not experiment.exists():
        return {}
    return {p.name: reports(p) for p in sorted(experiment.iterdir()) if p.is_dir() and p.name.startswith("qmix_trial")}


def experiment_state(experiment: Path) -> dict[str, tuple[str, int]]:
    """Trial id -> (status, env steps of its last result) as Tune's latest saved experiment state says."""
    files = sorted(experiment.glob("experiment_state-*.json"))
    if not files:
        return {}
    try:
        data = json.loads(files[-1].read_text())
    except json.JSONDecodeError:  # being rewritten right now
        return {}
    out = {}
    for trial_json, meta_json in data["trial_data"]:
        trial, meta = json.loads(trial_json), json.loads(meta_json)
        out[trial["trial_id"]] = (trial["status"], (meta.get("last_result") or {}).get(ENV_STEPS, 0))
    return out


def checkpoints(trial_dir: Path) -> dict[str, float]:
    return {p.name: p.stat().st_mtime for p in trial_dir.glob("checkpoint_*")}


@pytest.mark.long
def test_sweep_killed_and_resumed_keeps_finished_trials(tmp_path: Path) -> None:
    # Two trials, one at a time: the first finishes, the second is killed with a checkpoint and resumed.
    config = write_config(tmp_path / "sweep.yaml", [3e-4, 5e-4], budget=LONG_BUDGET)
    storage, name = tmp_path / "storage", "killme"
    experiment = storage / name
    log = open(tmp_path / "first.log", "w")
    cmd = sweep_cmd(config, storage, "--name", name, "--num-cpus", "2", "--max-concurrent", "1")
    proc = subprocess.Popen(
        cmd, cwd=ROOT, env=sweep_env(), stdout=log, stderr=subprocess.STDOUT, start_new_session=True
    )
    deadline = time.time() + 400
    try:
        # Kill once Tune's saved state has a finished trial and a running one with a checkpoint.
        while True:
            state = experiment_state(experiment)
            done = [t for t, (status, _) in state.items() if status == "TERMINATED"]
            running = [t for t, (status, steps) in state.items() if status == "RUNNING" and steps > 0]
            if done and running:
                break
            assert proc.poll() is None, (tmp_path / "first.log").read_text()[-3000:]
            assert time.time() < deadline, "sweep did not get far enough in time"
            time.sleep(0.2)
        os.kill(proc.pid, signal.SIGKILL)  # the driver only ...
        proc.wait()
    finally:
        time.sleep(1.0)
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # ... then whatever Ray processes it left behind
        except ProcessLookupError:
            pass
    dirs = {t: next(experiment.glob(f"qmix_trial_{t}_*")) for t in state}
    finished_checkpoints = {t: checkpoints(dirs[t]) for t in done}

    out = subprocess.run(
        [*cmd, "--resume"], cwd=ROOT, env=sweep_env(), capture_output=True, text=True, timeout=400, check=False
    )
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    after = trials(experiment)
    assert len(after) == 2
    final = experiment_state(experiment)
    assert {status for status, _ in final.values()} == {"TERMINATED"}
    for t, rows in after.items():
        steps = [r[ENV_STEPS] for r in rows]
        assert steps[-1] >= LONG_BUDGET["total_env_steps"], (t, steps)
        # Every interval reported exactly once: the interrupted trial continued from its checkpoint
        # (from scratch, it would report the first intervals again) and nothing ran twice.
        assert steps == sorted(set(steps)), f"{t} repeated work: {steps}"
        # Each report says the trial learned (gradient updates growing, a finite TD loss), also
        # after the resume: the run state carries the count across it.
        updates = [r[NUM_GRADIENT_UPDATES] for r in rows]
        assert updates[0] > 0 and updates == sorted(updates) and len(set(updates)) == len(updates), (t, updates)
        assert all(math.isfinite(r[TD_LOSS]) for r in rows), (t, [r[TD_LOSS] for r in rows])
    for t, ckpts in finished_checkpoints.items():
        assert checkpoints(dirs[t]) == ckpts, f"finished trial {t} was run again"
    summary = json.loads((experiment / "summary.json").read_text())
    assert len(summary["trials"]) == 2 and not any(r["error"] for r in summary["trials"])
    for trial in after:  # Tune's CSV and TensorBoard logs per trial
        assert (experiment / trial / "progress.csv").exists()
        assert list((experiment / trial).glob("events.out.tfevents*"))


@pytest.mark.long
def test_two_node_cluster_places_trials_on_both_nodes(tmp_path: Path) -> None:
    with two_node_cluster() as (cluster, node_ids):
        config = write_config(tmp_path / "sweep.yaml", [3e-4, 5e-4])
        storage = tmp_path / "storage"
        out = subprocess.run(
            sweep_cmd(config, storage, "--name", "cluster"),  # 2 CPUs per trial: one trial fits a node
            cwd=ROOT,
            env=sweep_env(RAY_ADDRESS=cluster.address),
            capture_output=True,
            text=True,
            timeout=400,
            check=False,
        )
        assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
        placed = {rows[-1][NODE_ID] for rows in trials(storage / "cluster").values()}
        assert placed == node_ids


@pytest.mark.parametrize(("change", "field"), [({"num_samples": 0}, "num_samples"), ({"metric": "reward"}, "metric")])
def test_bad_config_is_refused_naming_file_and_field(tmp_path: Path, change: dict, field: str) -> None:
    config = write_config(tmp_path / "bad.yaml", [3e-4])
    config.write_text(yaml.safe_dump({**yaml.safe_load(config.read_text()), **change}))
    out = subprocess.run(sweep_cmd(config, tmp_path / "s"), cwd=ROOT, env=sweep_env(), capture_output=True, text=True)
    assert out.returncode != 0
    assert "bad.yaml" in out.stderr and field in out.stderr, out.stderr[-2000:]


def test_resume_and_overwrite_are_refused_with_the_reason(tmp_path: Path) -> None:
    """``--resume`` needs an existing sweep; without it an existing sweep is never overwritten."""
    config = write_config(tmp_path / "sweep.yaml", [3e-4])
    storage = tmp_path / "storage"
    out = subprocess.run(
        sweep_cmd(config, storage, "--name", "s", "--resume"), cwd=ROOT, env=sweep_env(), capture_output=True, text=True
    )
    assert out.returncode != 0 and "--resume given but" in out.stderr and "does not exist" in out.stderr
    (storage / "s").mkdir(parents=True)
    out = subprocess.run(
        sweep_cmd(config, storage, "--name", "s"), cwd=ROOT, env=sweep_env(), capture_output=True, text=True
    )
    assert out.returncode != 0 and "exists; pass --resume" in out.stderr, out.stderr[-2000:]
    assert list((storage / "s").iterdir()) == []  # nothing written there


@pytest.mark.long
def test_sweep_interrupted_by_sigint_exits_nonzero_and_names_unfinished_trials(tmp_path: Path) -> None:
    config = write_config(tmp_path / "sweep.yaml", [3e-4], budget=LONG_BUDGET)
    storage = tmp_path / "storage"
    cmd = sweep_cmd(config, storage, "--name", "stopme", "--num-cpus", "2")
    proc = subprocess.Popen(
        cmd,
        cwd=ROOT,
        env=sweep_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    try:
        deadline = time.time() + 300
        while not any(len(r) >= 2 for r in trials(storage / "stopme").values()):  # a trial is under way
            assert proc.poll() is None, proc.stdout.read()[-3000:]
            assert time.time() < deadline, "the trial did not report in time"
            time.sleep(0.2)
        os.kill(proc.pid, signal.SIGINT)  # Ctrl-C in the driver: Tune stops its trials and returns
        out, _ = proc.communicate(timeout=180)
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert proc.returncode == 1, out[-3000:]
    assert "1 of 1 trials did not finish their budget" in out and "unfinished" in out
    assert "--resume --name stopme" in out
    summary = json.loads((storage / "stopme" / "summary.json").read_text())
    assert [r["status"] for r in summary["trials"]] == ["unfinished"]


def test_sweep_whose_trials_cannot_be_placed_fails_with_what_they_need(tmp_path: Path) -> None:
    config = write_config(tmp_path / "sweep.yaml", [3e-4])
    cmd = sweep_cmd(config, tmp_path / "storage", "--num-cpus", "1", "--num-env-runners", "1")
    out = subprocess.run(cmd, cwd=ROOT, env=sweep_env(), capture_output=True, text=True, timeout=120, check=False)
    assert out.returncode == 1, out.stderr[-2000:]
    assert "each trial needs 2 CPUs" in out.stderr and "has 1" in out.stderr and "--num-cpus" in out.stderr
    for flag, value in (("--num-cpus", "0"), ("--num-env-runners", "-1"), ("--max-failures", "-2")):
        bad = subprocess.run([*cmd, flag, value], cwd=ROOT, capture_output=True, text=True, timeout=60, check=False)
        assert bad.returncode == 2 and flag in bad.stderr and value in bad.stderr
