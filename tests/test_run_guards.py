"""``rllib_ff.experiment.run``'s guards, without Ray (a scripted stand-in for the algorithm).

- A run that ends without a gradient update warns (``ZeroUpdatesWarning`` and its log line) with
  the episodes collected, ``train_batch_size`` and what to change, and records
  ``num_gradient_updates`` in its run state; a run that updated does not warn.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import pytest

from rllib_ff.experiment import (
    CHECKPOINT_DIR,
    NUM_GRADIENT_UPDATES,
    RUN_STATE,
    ZeroUpdatesWarning,
    build_config,
    run,
)
from rllib_ff.qmix.constants import NUM_GRADIENT_UPDATES_LIFETIME, REPLAY_EPISODES, TEAM_RETURN_MEAN, TEAM_RETURN_STD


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
        return result

    def evaluate(self, **kwargs: Any) -> dict[str, Any]:
        return {"env_runners": {TEAM_RETURN_MEAN: -1.0, TEAM_RETURN_STD: 0.0}}

    def save_to_path(self, path: str) -> None:
        Path(path, "state.txt").write_text(str(self.iteration))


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
        run(
            config,
            algo=ScriptedAlgo(batch=2),
            total_env_steps=400,
            test_interval=200,
            out_dir=tmp_path,
            log=lambda s: None,
        )
    assert json.loads((tmp_path / CHECKPOINT_DIR / RUN_STATE).read_text())[NUM_GRADIENT_UPDATES] == 16
