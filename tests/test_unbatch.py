"""The module-to-env unbatching piece gives RLlib's UnBatchToIndividualItems' batch (rllib_ff.connectors.unbatch)."""

from __future__ import annotations

import copy
from types import SimpleNamespace

import numpy as np
import pytest
from ray.rllib.connectors.module_to_env.unbatch_to_individual_items import UnBatchToIndividualItems

from rllib_ff.connectors.unbatch import UnbatchToIndividualItems, split_items
from rllib_ff.experiment import build_config


def _assert_same(ours, theirs) -> None:
    """Equal nested dicts and lists (same types and key order), equal leaves."""
    assert type(ours) is type(theirs)
    if isinstance(ours, dict):
        assert list(ours) == list(theirs)
        for k in ours:
            _assert_same(ours[k], theirs[k])
    elif isinstance(ours, (list, tuple)):
        assert len(ours) == len(theirs)
        for a, b in zip(ours, theirs, strict=True):
            _assert_same(a, b)
    else:
        np.testing.assert_array_equal(ours, theirs)


@pytest.mark.parametrize("env, method", [("tag", "qmix_mlp"), ("spread", "ff_attention")])
def test_runner_batches_unbatch_as_rllibs(env: str, method: str) -> None:
    """Every module-to-env call of a sampling runner (agents entering, episodes ending and the vector
    env's resets) gives the batch RLlib's piece gives on a copy of the same input."""
    cfg = build_config(env, method, seed=5, num_env_runners=0, overrides={"num_envs_per_env_runner": 3})
    cfg.validate()
    runner = cfg.env_runner_cls(config=cfg)
    pieces = runner._module_to_env.connectors
    assert not any(type(c) is UnBatchToIndividualItems for c in pieces)  # RLlib's piece replaced
    index = next(i for i, c in enumerate(pieces) if isinstance(c, UnbatchToIndividualItems))
    rllib = UnBatchToIndividualItems()
    calls = 0

    class Both(UnbatchToIndividualItems):
        def __call__(self, **kwargs):
            nonlocal calls
            theirs = rllib(**{**kwargs, "batch": copy.deepcopy(kwargs["batch"])})
            got = super().__call__(**kwargs)
            _assert_same(got, theirs)
            calls += 1
            return got

    pieces[index] = Both()
    try:
        runner.module["agent"].epsilon = 0.5
        episodes = runner.sample(num_episodes=4)
    finally:
        runner.stop()
    assert calls > 50 and len(episodes) >= 4


def test_split_items_and_errors() -> None:
    a = np.arange(6).reshape(3, 2)
    assert [x.tolist() for x in split_items(a)] == [[0, 1], [2, 3], [4, 5]]
    items = split_items({"h": a, "c": a[:, 0]})
    assert [list(d) for d in items] == [["h", "c"]] * 3 and items[2]["c"] == 4
    nested = {"x": (a, a)}  # not a flat dict of arrays: RLlib's unbatch
    assert split_items(nested)[1]["x"][0].tolist() == [2, 3]

    piece = UnbatchToIndividualItems()
    done = SimpleNamespace(is_done=True)
    live_episode = SimpleNamespace(id_="e0", is_done=False, agent_episodes={"a0": done})
    shared = {"memorized_map_structure": {"m": [("e0", "a0")]}}
    with pytest.raises(ValueError, match="already done"):
        piece(rl_module=None, batch={"m": {"actions": np.zeros(1)}}, episodes=[live_episode], shared_data=shared)
    with pytest.raises(ValueError, match="No episode found"):
        piece(rl_module=None, batch={"m": {"actions": np.zeros(1)}}, episodes=[], shared_data=shared)
    with pytest.raises(KeyError, match="not found"):
        piece(rl_module=None, batch={"other": {"actions": np.zeros(1)}}, episodes=[live_episode], shared_data=shared)
