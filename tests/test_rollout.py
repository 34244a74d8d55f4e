"""The uniform-random team and the paired comparison of two evaluations (no training needed)."""

from __future__ import annotations

import gymnasium as gym
import mpev2
import numpy as np
import pytest

from rllib_ff.evaluation import EvalResult, paired_difference
from rllib_ff.rollout import UniformRandomPolicy, run_episodes


def test_uniform_random_policy_is_seeded_and_uses_each_agents_space() -> None:
    spaces = {"a": gym.spaces.Discrete(5), "b": gym.spaces.Discrete(2)}
    draws = [UniformRandomPolicy(spaces.__getitem__, seed=3) for _ in range(2)]
    seqs = [[p.act(["a", "b"], {}) for _ in range(200)] for p in draws]
    assert seqs[0] == seqs[1]  # same seed, same actions
    acts = np.array(seqs[0])
    assert set(acts[:, 0]) == set(range(5)) and set(acts[:, 1]) == {0, 1}
    assert [UniformRandomPolicy(spaces.__getitem__, seed=4).act(["a", "b"], {}) for _ in range(200)] != seqs[0]


def test_random_team_rollout_is_reproducible_and_differs_by_seed() -> None:
    env = mpev2.MPEv2Env({"env": "spread", "domain": "ood1"})
    try:

        def play(seed: int) -> list[float]:
            return run_episodes(UniformRandomPolicy(env.get_action_space, seed=seed), env, episodes=2, seed=seed)

        assert play(7) == play(7)
        assert play(7) != play(8)
    finally:
        env.close()


def test_paired_difference_by_hand() -> None:
    a = EvalResult("spread", "ood1", 5, [-10.0, -20.0, -5.0])
    b = EvalResult("spread", "ood1", 5, [-12.0, -19.0, -9.0])
    d = paired_difference(a, b)
    diffs = np.array([2.0, -1.0, 4.0])  # a - b per episode
    assert d.mean == pytest.approx(5.0 / 3.0)
    assert d.se == pytest.approx(np.sqrt(((diffs - 5.0 / 3.0) ** 2).sum() / 2) / np.sqrt(3))
    assert (d.wins, d.episodes) == (2, 3)


@pytest.mark.parametrize(
    "other",
    [
        EvalResult("spread", "ood2", 5, [0.0, 0.0, 0.0]),
        EvalResult("spread", "ood1", 6, [0.0, 0.0, 0.0]),
        EvalResult("spread", "ood1", 5, [0.0, 0.0]),
        EvalResult("tag", "ood1", 5, [0.0, 0.0, 0.0]),
    ],
)
def test_paired_difference_refuses_different_episodes(other: EvalResult) -> None:
    with pytest.raises(ValueError, match="same episodes"):
        paired_difference(EvalResult("spread", "ood1", 5, [1.0, 2.0, 3.0]), other)
