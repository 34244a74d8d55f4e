"""API, seeding and shape tests over all 18 (env, domain) pairs, and bad-input errors."""

from __future__ import annotations

import warnings

import mpev2
import numpy as np
import pytest
from conftest import PAIRS, pair_id, random_episode
from mpev2 import Keys
from pettingzoo.test import parallel_api_test, parallel_seed_test


@pytest.mark.parametrize("pair", PAIRS, ids=pair_id)
def test_pettingzoo_api_and_seed(pair):
    env_name, domain = pair
    with warnings.catch_warnings():
        # Not every possible agent appears in an episode; PettingZoo warns about that.
        warnings.filterwarnings("ignore", message="No agents present but not all possible_agents")
        parallel_api_test(mpev2.parallel_env(env_name, domain), num_cycles=1000)
        parallel_seed_test(lambda: mpev2.parallel_env(env_name, domain))
        parallel_seed_test(lambda: mpev2.parallel_env(env_name, domain, evaluation=True))


@pytest.mark.parametrize("pair", PAIRS, ids=pair_id)
def test_shapes_fixed_and_obs_in_space(pair):
    env_name, domain = pair
    env = mpev2.parallel_env(env_name, domain)
    space = env.observation_space(env.possible_agents[0])
    ref = mpev2.parallel_env(env_name, "in_domain").observation_space("agent_0")
    # Same shapes in every domain: one checkpoint can be evaluated everywhere.
    assert {k: s.shape for k, s in space.items()} == {k: s.shape for k, s in ref.items()}
    n_types = len(mpev2.ENTITY_TYPES[env_name])
    e, f = space[Keys.ENTITIES].shape
    assert f == n_types + 4
    rng = np.random.default_rng(0)
    for t, (obs, *_rest) in enumerate(random_episode(env, rng, seed=3)):
        for aid, o in obs.items():
            assert set(o) == set(Keys.ALL)
            if t % 17 == 0:
                assert space.contains(o), (aid, t)
            assert o[Keys.ENTITIES].shape == (e, f)
            # Own row first: an agent of type 0, the row is present.
            assert o[Keys.ENTITY_MASK][0] == 1 and o[Keys.ENTITY_TYPE][0] == 0
            np.testing.assert_array_equal(o[Keys.ENTITIES][0, :n_types], np.eye(n_types)[0])


def test_seed_reproducible_and_different():
    a = [o for o, *_ in random_episode(mpev2.parallel_env("tag", "ood2"), np.random.default_rng(1), seed=5)]
    b = [o for o, *_ in random_episode(mpev2.parallel_env("tag", "ood2"), np.random.default_rng(1), seed=5)]
    c = [o for o, *_ in random_episode(mpev2.parallel_env("tag", "ood2"), np.random.default_rng(1), seed=6)]
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.keys() == y.keys()
        for k in x:
            np.testing.assert_array_equal(x[k][Keys.STATE], y[k][Keys.STATE])
    first = next(iter(a[0].values()))[Keys.STATE]
    assert not np.array_equal(first, next(iter(c[0].values()))[Keys.STATE])


def test_info_has_team_return_and_counts():
    env = mpev2.parallel_env("spread", "ood1")
    rng = np.random.default_rng(0)
    total = 0.0
    for obs, rew, _, _, infos in random_episode(env, rng, seed=0):
        info = next(iter(infos.values()))
        counts = info["entity_counts"]
        assert set(counts) == {"agent", "target"}
        assert counts["agent"] == len(obs)
        if rew is not None:
            (r,) = set(rew.values())  # one team reward shared by all agents
            total += r
        assert info["team_return"] == pytest.approx(total)


@pytest.mark.parametrize(
    ("call", "words"),
    [
        (lambda: mpev2.parallel_env("spred"), ["'spred'", "spread", "hunt"]),
        (lambda: mpev2.parallel_env("spread", "ood3"), ["'ood3'", "in_domain", "ood2"]),
        (lambda: mpev2.parallel_env("spread", color="red"), ["'color'", "evaluation", "max_entities"]),
        (lambda: mpev2.parallel_env("spread", render_mode="human"), ["'human'", "rgb_array"]),
        (lambda: mpev2.parallel_env("spread", max_entities=3), ["max_entities", "agent", ">= 4"]),
        (lambda: mpev2.parallel_env("spread", max_entities={"ghost": 3}), ["ghost", "target"]),
        (lambda: mpev2.n_train("nope"), ["'nope'", "guard"]),
        (lambda: mpev2.parallel_env("spread", mpev2.Domain("d", {"agent": 1})), ["init", "target"]),
        (lambda: mpev2.parallel_env("spread", mpev2.Domain("d", {"agent": 1, "dog": 1})), ["dog", "allowed"]),
        (
            lambda: mpev2.parallel_env("spread", mpev2.Domain("d", {"agent": 2, "target": 1}, leave={"agent": 2})),
            ["leave", "agent"],
        ),
    ],
)
def test_bad_input_names_field_and_allowed(call, words):
    with pytest.raises(ValueError) as err:
        call()
    for w in words:
        assert w in str(err.value), (w, str(err.value))


def test_bad_actions():
    env = mpev2.parallel_env("spread", mpev2.Domain("two", {"agent": 2, "target": 1}))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"agent_5.*not present.*agent_0"):
        env.step({"agent_5": 0})
    with pytest.raises(ValueError, match=r"agent_0.*\[0, 5\).*7"):
        env.step({"agent_0": 7})
    with pytest.raises(ValueError, match=r"agent_1.*\[0, 5\)"):
        env.step({"agent_1": 1.5})
    env.step({"agent_0": np.int64(2)})  # numpy ints are fine; agent_1 defaults to no_action


def test_step_after_end_raises():
    env = mpev2.parallel_env("spread")
    for _ in random_episode(env, np.random.default_rng(0), seed=0):
        pass
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


def test_registries_match_files_on_disk():
    from pathlib import Path

    from mpev2.scenarios import SCENARIOS

    files = {p.stem for p in (Path(mpev2.__file__).parent / "scenarios").glob("*.py")} - {"__init__"}
    assert files == set(SCENARIOS) == set(mpev2.ENVS)
    for name, cls in SCENARIOS.items():
        assert tuple(t.name for t in cls.types) == mpev2.ENTITY_TYPES[name]


def test_n_train_values():
    assert mpev2.n_train("spread") == {"agent": 4, "target": 4}
    assert mpev2.n_train("guard") == {"agent": 4, "target": 3}
    assert mpev2.n_train("adversary") == {"agent": 4, "adversary": 4, "target": 3, "decoy": 3}
