"""``rllib_ff.experiment.run``'s guards, without Ray (a scripted stand-in for the algorithm).

- A run that ends without a gradient update warns (``ZeroUpdatesWarning`` and its log line) with
  the episodes collected, ``train_batch_size`` and what to change, and records
  ``num_gradient_updates`` in its run state; a run that updated does not warn, and each of its
  evaluation rows carries the updates so far and the last TD loss (not written to ``eval.csv``).
- A run folder locked by another process (a real second process holding ``lock_out_dir``) makes
  ``run`` and ``scripts/train.py`` fail at once, naming the folder and the holder's pid; the lock
  is re-entrant within a process and free again once the holder ends.
- A crash between ``save_checkpoint``'s two renames, made by hand: ``.checkpoint.old`` alone is
  restored (and a resume continues from it), beside a ``checkpoint`` it is removed, each with a
  message.
"""

from __future__ import annotations

import json
import subprocess
import sys
import warnings
from pathlib import Path
from typing import Any

import pytest
from conftest import load_script
from ray.rllib.utils.metrics import ALL_MODULES, LEARNER_RESULTS

from rllib_ff.experiment import NUM_GRADIENT_UPDATES, ROW_ONLY_FIELDS, ZeroUpdatesWarning, build_config, csv_fields, run
from rllib_ff.metrics import ENV_STEPS
from rllib_ff.qmix.constants import (
    NUM_GRADIENT_UPDATES_LIFETIME,
    REPLAY_EPISODES,
    TD_LOSS,
    TEAM_RETURN_MEAN,
    TEAM_RETURN_STD,
)
from rllib_ff.run_folder import CHECKPOINT_DIR, RUN_STATE, OutDirLocked, lock_out_dir, old_checkpoint_path


class ScriptedAlgo:
    """Stands for a QMIX algorithm: each ``train()`` samples ``episodes_per_iter`` episodes of
    ``episode_len`` steps and, once the replay holds ``batch`` episodes, does ``updates_per_iter``
    gradient updates (as ``QMIX.training_step``)."""

    def __init__(self, *, batch: int, episodes_per_iter: int = 2, episode_len: int = 100, updates_per_iter: int = 8):
        self.batch, self.per_iter, self.len, self.k = batch, episodes_per_iter, episode_len, updates_per_iter
        self.iteration = self.episodes = self.updates = 0

    def train(self) -> dict[str, Any]:
        self.iteration += 1
        self.episodes += self.per_iter
        result: dict[str, Any] = {
            "training_iteration": self.iteration,
            "env_runners": {"num_env_steps_sampled_lifetime": self.episodes * self.len},
            REPLAY_EPISODES: self.episodes,
        }
        if self.episodes >= self.batch:
            self.updates += self.k
            result[NUM_GRADIENT_UPDATES_LIFETIME] = self.updates
            result[LEARNER_RESULTS] = {ALL_MODULES: {TD_LOSS: 1.0 / self.updates}}
        return result

    def evaluate(self, **kwargs: Any) -> dict[str, Any]:
        return {"env_runners": {TEAM_RETURN_MEAN: -1.0, TEAM_RETURN_STD: 0.0}}

    def save_to_path(self, path: str) -> None:
        Path(path, "state.txt").write_text(str(self.iteration))

    def restore_from_path(self, path: str) -> None:
        self.iteration = int(Path(path, "state.txt").read_text())


def test_a_run_without_a_gradient_update_warns_and_says_why(tmp_path: Path) -> None:
    config = build_config("spread", "qmix_mlp")  # train_batch_size 32 episodes
    lines: list[str] = []
    with pytest.warns(ZeroUpdatesWarning) as caught:
        run(
            config,
            algo=ScriptedAlgo(batch=32),
            total_env_steps=1600,
            test_interval=800,
            out_dir=tmp_path,
            log=lines.append,
        )
    msg = str(caught[0].message)
    for words in (
        "0 gradient updates",
        "16 whole episodes",
        "train_batch_size=32",
        "about 3201 env steps",
        str(tmp_path),
    ):
        assert words in msg, msg
    assert any(line.startswith("WARNING:") and "0 gradient updates" in line for line in lines), lines
    state = json.loads((tmp_path / CHECKPOINT_DIR / RUN_STATE).read_text())
    assert state[NUM_GRADIENT_UPDATES] == 0 and state["finished"]


def test_a_run_that_updates_does_not_warn(tmp_path: Path) -> None:
    config = build_config("spread", "qmix_mlp", overrides={"train_batch_size": 2})
    with warnings.catch_warnings():
        warnings.simplefilter("error", ZeroUpdatesWarning)
        lines: list[str] = []
        _, rows = run(
            config,
            algo=ScriptedAlgo(batch=2),
            total_env_steps=400,
            test_interval=200,
            out_dir=tmp_path,
            log=lines.append,
        )
    assert json.loads((tmp_path / CHECKPOINT_DIR / RUN_STATE).read_text())[NUM_GRADIENT_UPDATES] == 16
    # Each row says how far learning went (a sweep's summary shows it); eval.csv keeps its columns.
    assert [(r[ENV_STEPS], r[NUM_GRADIENT_UPDATES], r[TD_LOSS]) for r in rows] == [
        (0, 0, pytest.approx(float("nan"), nan_ok=True)),
        (200, 8, 1 / 8),
        (400, 16, 1 / 16),
    ]
    assert set(ROW_ONLY_FIELDS) == {NUM_GRADIENT_UPDATES, TD_LOSS}
    evals = [line for line in lines if line.startswith("[eval]")]
    assert "updates=8 td_loss=0.125" in evals[1] and "updates=16 td_loss=0.0625" in evals[2], evals
    header = (tmp_path / "eval.csv").read_text().splitlines()[0].split(",")
    assert header == list(csv_fields()) and not set(ROW_ONLY_FIELDS) & set(header)


HOLDER = """
import sys
from rllib_ff.experiment import lock_out_dir
with lock_out_dir(sys.argv[1]):
    print("locked", flush=True)
    sys.stdin.read()  # until the test closes stdin
"""


def test_a_locked_out_dir_is_refused_at_once_naming_the_holder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(out)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(OutDirLocked) as info:
            with lock_out_dir(out):
                pass
        assert str(out) in str(info.value) and f"pid {holder.pid} " in str(info.value), info.value
        algo = ScriptedAlgo(batch=2)
        with pytest.raises(OutDirLocked):
            run(build_config("spread", "qmix_mlp"), algo=algo, total_env_steps=400, test_interval=200, out_dir=out)
        assert algo.iteration == 0 and not (out / CHECKPOINT_DIR).exists(), "refused before training or writing"
        with pytest.raises(SystemExit) as code:
            load_script("train").main(["--env", "spread", "--method", "qmix_mlp", "--steps", "1", "--out", str(out)])
        err = capsys.readouterr().err
        assert code.value.code == 2 and str(out) in err and f"pid {holder.pid} " in err, err
    finally:
        holder.communicate("")
    with lock_out_dir(out), lock_out_dir(out):  # free again; re-entrant within a process
        pass


def _finished_state() -> dict[str, Any]:
    state = {"total_env_steps": 400, "test_interval": 200, "eval_domains": ["in_domain"], "spec": None}
    return state | {"rows": [], "env_steps": 400, "next_test": 600, "finished": True, "wall_s": 1.0}


def test_a_crash_between_the_checkpoint_renames_is_repaired(tmp_path: Path) -> None:
    config = build_config("spread", "qmix_mlp", overrides={"train_batch_size": 2})
    ckpt = tmp_path / CHECKPOINT_DIR
    old = old_checkpoint_path(ckpt)  # the state a crash after the first rename leaves: only .checkpoint.old
    old.mkdir()
    (old / RUN_STATE).write_text(json.dumps(_finished_state()))
    (old / "state.txt").write_text("7")
    lines: list[str] = []
    algo, _ = run(
        config,
        algo=ScriptedAlgo(batch=2),
        total_env_steps=400,
        test_interval=200,
        out_dir=tmp_path,
        resume=True,
        log=lines.append,
    )
    assert ckpt.is_dir() and not old.exists() and algo.iteration == 7, "resumed from the restored checkpoint"
    assert any(line.startswith(f"restored {ckpt} from {old}") for line in lines), lines
    old.mkdir()  # both: the crash came after the second rename, before the old copy was removed
    lines.clear()
    run(config, algo=ScriptedAlgo(batch=2), total_env_steps=400, test_interval=200, out_dir=tmp_path, log=lines.append)
    assert not old.exists() and any(line.startswith(f"removed {old}: a stale copy") for line in lines), lines
