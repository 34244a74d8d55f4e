"""MPEv2's RLlib ``MultiAgentEnv``: RLlib's own pre-check on all 18 (env, domain) pairs, config
validation, ``"__all__"`` truncation at ``t_max``, agents entering mid-episode, leaving agents.

Fast (plain env stepping, no ``ray.init``).
"""

from __future__ import annotations

from collections import Counter
from typing import Any

import mpev2
import numpy as np
import pytest
from mpev2.core import Keys
from mpev2.pettingzoo_env import TEAM_RETURN
from mpev2.rllib_env import ALL, CONFIG_KEYS
from ray.rllib.utils.pre_checks.env import check_multiagent_environments

ENV = "env"
DOMAIN = "domain"
IN_DOMAIN = "in_domain"
SPREAD = "spread"
OOD1 = "ood1"
AGENT = "agent"
TARGET = "target"
RESET = "reset"
STEP = "step"
PAIRS = [(env, domain) for env in mpev2.ENVS for domain in mpev2.DOMAINS]
#: Spread's evaluation entry window of added entities (event steps ``[10, t_max - 10)``).
EVAL_ENTRY_LO, EVAL_ENTRY_HI = 10, 90
LEAVE_DOMAIN = mpev2.Domain("leave", init={AGENT: 3, TARGET: 2}, leave={AGENT: 1})
LEAVE_EPISODES = 5


def _make(env: str, domain: Any = IN_DOMAIN, **cfg: Any) -> mpev2.MPEv2Env:
    return mpev2.MPEv2Env({ENV: env, DOMAIN: domain, **cfg})


def _random_actions(env: mpev2.MPEv2Env, agents: list[str], rng: np.random.Generator) -> dict[str, int]:
    return {a: int(rng.integers(env.action_spaces[a].n)) for a in agents}


def _last_action(obs: dict) -> int | None:
    """Index of the one-hot ``last_action`` (None at an agent's first step)."""
    la = obs[Keys.LAST_ACTION]
    return int(np.argmax(la)) if la.any() else None


# ---------------------------------------------------------------------------- RLlib pre-check
@pytest.mark.parametrize(("env_name", "domain"), PAIRS)
def test_rllib_pre_check_passes(env_name: str, domain: str) -> None:
    env = _make(env_name, domain)
    calls: Counter[str] = Counter()
    reset, step = env.reset, env.step

    def counting_reset(*args: Any, **kwargs: Any) -> Any:
        calls[RESET] += 1
        return reset(*args, **kwargs)

    def counting_step(*args: Any, **kwargs: Any) -> Any:
        calls[STEP] += 1
        return step(*args, **kwargs)

    env.reset, env.step = counting_reset, counting_step
    check_multiagent_environments(env)
    # The check silently returns early (only a log warning) when base-class attributes are
    # missing: make sure it really reset and stepped the env.
    assert calls == {RESET: 1, STEP: 1}
    # RLlib's check does not test space membership; do it for the observations of a reset.
    obs, _ = env.reset(seed=0)
    assert obs
    for aid, o in obs.items():
        assert env.get_observation_space(aid).contains(o), aid


# ---------------------------------------------------------------------------- config validation
def test_unknown_config_key_names_the_key() -> None:
    bogus = "not_a_config_key"
    assert bogus not in CONFIG_KEYS
    with pytest.raises(ValueError, match=bogus):
        mpev2.MPEv2Env({ENV: SPREAD, bogus: 1})


def test_missing_env_key() -> None:
    with pytest.raises(ValueError, match=f"'{ENV}'"):
        mpev2.MPEv2Env({DOMAIN: OOD1})
    with pytest.raises(ValueError, match=f"'{ENV}'"):
        mpev2.MPEv2Env()


# ---------------------------------------------------------------------------- truncation
@pytest.mark.parametrize("env_name", mpev2.ENVS)
def test_all_truncated_at_t_max(env_name: str) -> None:
    env = _make(env_name, seed=3)
    rng = np.random.default_rng(0)
    t_max = env.sim.t_max
    obs, infos = env.reset()
    assert set(infos) == set(obs) and env.agents == list(obs)
    for t in range(1, t_max + 1):
        obs, rewards, terms, truncs, infos = env.step(_random_actions(env, list(obs), rng))
        assert set(rewards) == set(infos) == set(obs)
        assert set(terms) == set(truncs) == {*obs, ALL}
        assert env.agents == list(obs)
        assert not terms[ALL]
        for aid, o in obs.items():
            assert env.get_observation_space(aid).contains(o), (t, aid)
        if t < t_max:
            assert not truncs[ALL] and not any(truncs[a] for a in obs), t
    assert truncs[ALL]
    assert all(truncs[a] for a in obs) and not any(terms[a] for a in obs)
    # One shared team return, not a per-agent sum.
    assert len({infos[a][TEAM_RETURN] for a in obs}) == 1
    assert np.isfinite(infos[next(iter(obs))][TEAM_RETURN])
    with pytest.raises(RuntimeError):
        env.step({})


# ---------------------------------------------------------------------------- entering agents
def test_agent_entering_mid_episode_then_acts() -> None:
    env = _make(SPREAD, OOD1, evaluation=True, seed=0)
    rng = np.random.default_rng(1)
    obs, _ = env.reset()
    seen = set(obs)
    first_seen: dict[str, int] = {}  # entered agent -> steps taken when it first appeared
    first_action: dict[str, int] = {}  # entered agent -> the first action it was given
    t = 0
    while True:
        not_yet = [a for a in env.possible_agents if a not in seen]
        if not_yet:  # an agent that has not entered yet cannot be given an action
            with pytest.raises(ValueError, match=not_yet[0]):
                env.step({not_yet[0]: 0})
            assert env.sim.world.t == t  # the rejected step changed nothing
        actions = _random_actions(env, list(obs), rng)
        acting_first_time = {a: actions[a] for a in first_seen if a not in first_action}
        first_action.update(acting_first_time)
        obs, _, terms, truncs, _ = env.step(actions)
        t += 1
        for aid, action in acting_first_time.items():
            assert _last_action(obs[aid]) == action, aid  # its action was applied
        for aid in set(obs) - seen:
            first_seen[aid] = t
            assert aid in env.agents and aid in env.par_env.agents
            assert _last_action(obs[aid]) is None  # no previous action
            assert not terms[aid]
        seen |= set(obs)
        if truncs[ALL] or terms[ALL]:
            break
    assert t == env.sim.t_max
    assert 1 <= len(first_seen) <= 2  # spread ood1 adds 1 or 2 agents
    for aid, k in first_seen.items():
        # Event step k - 1 (index of the step just taken) lies in the evaluation window.
        assert EVAL_ENTRY_LO <= k - 1 < EVAL_ENTRY_HI, (aid, k)
    assert set(first_action) == set(first_seen)


# ---------------------------------------------------------------------------- leaving agents
def test_leaving_agent_terminated_once_then_never_again() -> None:
    env = _make(SPREAD, LEAVE_DOMAIN, seed=0)
    rng = np.random.default_rng(2)
    for _ in range(LEAVE_EPISODES):
        obs, _ = env.reset()
        assert len(obs) == 3
        terminated: list[tuple[int, str]] = []
        gone: set[str] = set()
        t = 0
        while True:
            live = [a for a in obs if a not in gone]
            obs, rewards, terms, truncs, _ = env.step(_random_actions(env, live, rng))
            t += 1
            assert not gone & (set(obs) | set(rewards) | set(terms) | set(truncs))
            assert not terms[ALL]
            for aid in obs:
                if terms[aid]:
                    terminated.append((t, aid))
                    gone.add(aid)
                    # Still listed by the RLlib env in its last step, no longer acting.
                    assert aid in env.agents and aid not in env.par_env.agents
            if truncs[ALL]:
                break
            for aid in gone & set(obs):  # just left: it must not be given an action any more
                with pytest.raises(ValueError, match=aid):
                    env.step({aid: 0})
        assert t == env.sim.t_max
        assert len(terminated) == 1, terminated
        # Two agents stay; the leaving one is in the final observations only if it left then.
        assert len(obs) == 2 + (terminated[0][0] == t)
