"""Per-env properties with a heuristic policy, and rewards recomputed from positions.

The reward formulas here are written out again with plain Python loops over the present
entities (SPEC.md section 2, paper A2-A7), independently of the scenario code.
"""

from __future__ import annotations

import math

import mpev2
import numpy as np
import pytest
from mpev2.heuristics import heuristic_actions


def d(w, i: int, j: int) -> float:
    return math.dist(w.pos[i], w.pos[j]) - w.radius[i] - w.radius[j]


def penalty(p, bound: float) -> float:
    x, y = abs(p[0]), abs(p[1])
    if x <= bound and y <= bound:
        return 0.0
    return max(-25.0, min(-(5 ** (x - 2)), -(5 ** (y - 2))))


def spec_reward(env: str, w, bound: float) -> float:
    s = [list(w.slots(l)) for l in range(w.n_types)]
    ag = s[0]
    if env == "spread":
        return -sum(min(d(w, a, t) for a in ag) for t in s[1])
    if env == "tag":
        return sum(penalty(w.pos[a], bound) - 2 * sum(d(w, a, v) < 0 for v in s[1]) for a in ag)
    if env == "adversary":
        return sum(-min(d(w, a, t) for a in ag) + min(d(w, v, t) for v in s[1]) for t in s[2])
    if env == "guard":
        k = math.ceil(len(ag) / len(s[1]))
        r = 0.0
        for t in s[1]:
            r -= sum(sorted(d(w, a, t) for a in ag)[:k])
            r -= 5 * sum(d(w, a, t) < 0 for a in ag)
        return r
    if env == "repel":
        return sum(penalty(w.pos[a], bound) for a in ag) + sum(min(d(w, a, v) for a in ag) for v in s[1])
    if env == "hunt":
        adv_side = np.mean([min(d(w, a, v) for a in ag) for v in s[1]])
        agent_side = np.mean([min(d(w, a, v) for v in s[1]) for a in ag])
        return -(adv_side + agent_side)
    raise AssertionError(env)


def rollout(env_name: str, domain: str, policy: str, seed: int, *, hook=None) -> list[float]:
    env = mpev2.parallel_env(env_name, domain)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    rewards = []
    while env.agents:
        if policy == "heuristic":
            actions = heuristic_actions(env_name, obs)
        elif policy == "noop":
            actions = dict.fromkeys(env.agents, 0)
        else:
            actions = {a: int(rng.integers(0, 5)) for a in env.agents}
        obs, rew, *_ = env.step(actions)
        rewards.append(next(iter(rew.values())))
        if hook is not None:
            hook(env, rewards[-1])
    return rewards


@pytest.mark.parametrize("domain", mpev2.DOMAINS)
@pytest.mark.parametrize("env_name", mpev2.ENVS)
def test_reward_equals_spec_formula(env_name, domain):
    checked = []

    def check(env, r):
        # The reward of step t is computed on the state after the physics of step t and before
        # the entities entering at t (they take part from the next step).
        w = env.sim.world
        if w.spawn_step[w.present].max(initial=-1) == w.t - 1:
            return
        checked.append(r)
        assert r == pytest.approx(spec_reward(env_name, w, env.scenario.bound), rel=1e-9, abs=1e-9)

    for seed in range(3):
        rollout(env_name, domain, "random", seed, hook=check)
        rollout(env_name, domain, "heuristic", seed, hook=check)
    assert len(checked) > 500


def mean_return(env_name: str, domain: str, policy: str, seeds=range(8)) -> float:
    return float(np.mean([sum(rollout(env_name, domain, policy, s)) for s in seeds]))


@pytest.mark.parametrize("env_name", mpev2.ENVS)
def test_heuristic_beats_random(env_name):
    heur, rand = mean_return(env_name, "in_domain", "heuristic"), mean_return(env_name, "in_domain", "random")
    assert heur > rand, (heur, rand)


def test_spread_moving_to_nearest_target_raises_reward():
    rewards = rollout("spread", mpev2.Domain("fixed", {"agent": 3, "target": 3}), "heuristic", seed=0)
    assert np.mean(rewards[-10:]) > np.mean(rewards[:3]) + 0.5
    noop = rollout("spread", mpev2.Domain("fixed", {"agent": 3, "target": 3}), "noop", seed=0)
    assert sum(rewards) > sum(noop)


def test_tag_adversaries_close_in_on_nearest_agent():
    env = mpev2.parallel_env("tag", mpev2.Domain("fixed", {"agent": 2, "adversary": 3}))
    env.reset(seed=4)
    w = env.sim.world

    def gap() -> np.ndarray:
        return w.distance(w.slots(1), w.slots(0)).min(axis=1)

    start = gap()
    for _ in range(15):  # agents stand still: every adversary's nearest-agent gap shrinks
        before = gap()
        env.step(dict.fromkeys(env.agents, 0))
        assert np.all(gap() <= before + 1e-12)
    assert np.all(gap() < start - 0.1)


def test_guard_targets_change_goal_every_50_steps():
    env = mpev2.parallel_env("guard", mpev2.Domain("fixed", {"agent": 1, "target": 2}))
    env.reset(seed=1)
    sc, w = env.scenario, env.sim.world
    goals = [sc.goal[w.slots(1)].copy()]
    for _ in range(199):
        env.step(dict.fromkeys(env.agents, 0))
        goals.append(sc.goal[w.slots(1)].copy())
    # goals[t] is the goal after t steps; a new one is drawn at the start of steps 50, 100, 150.
    changes = [t for t in range(1, 200) if not np.array_equal(goals[t], goals[t - 1])]
    assert changes == [51, 101, 151]
    for t in changes:  # new goal = position then + U(-0.75, 0.75)^2, inside the play area
        assert np.all(np.abs(goals[t]) <= 2.0)


def test_guard_contact_is_penalised():
    env = mpev2.parallel_env("guard", mpev2.Domain("fixed", {"agent": 1, "target": 1}))
    env.reset(seed=0)
    w = env.sim.world
    a, t = w.slots(0)[0], w.slots(1)[0]
    w.pos[a] = w.pos[t] + [0.09, 0.0]  # overlapping (radii 0.05 + 0.05)
    assert env.scenario.reward(w) == pytest.approx(-(0.09 - 0.1) - 5.0)


def test_hunt_adversaries_flee_close_agents():
    env = mpev2.parallel_env("hunt", mpev2.Domain("fixed", {"agent": 1, "adversary": 1}))
    env.reset(seed=0)
    w = env.sim.world
    a, v = w.slots(0)[0], w.slots(1)[0]
    w.pos[a], w.pos[v] = [0.0, 0.0], [0.3, 0.0]
    for _ in range(5):
        env.step(dict.fromkeys(env.agents, 0))
    assert w.pos[v][0] > 0.3 and w.vel[v][0] > 0


def test_adversaries_go_to_landmark_nearest_the_agents():
    env = mpev2.parallel_env("adversary", mpev2.Domain("fixed", {"agent": 2, "adversary": 1, "target": 1, "decoy": 1}))
    env.reset(seed=0)
    w = env.sim.world
    ag, adv, tar, dec = (w.slots(l) for l in range(4))
    w.pos[ag] = [[0.9, 0.9], [1.0, 0.8]]
    w.pos[tar], w.pos[dec], w.pos[adv] = [1.0, 1.0], [-1.0, -1.0], [0.0, 0.0]
    env.step(dict.fromkeys(env.agents, 0))
    env.step(dict.fromkeys(env.agents, 0))
    assert w.vel[adv][0, 0] > 0 and w.vel[adv][0, 1] > 0  # towards the target by the agents


def test_repel_penalty_keeps_literal_two():
    from mpev2.core import boundary_penalty

    pen = boundary_penalty(np.array([[2.6, 0.0], [2.4, 0.0], [30.0, 0.0]]), 2.5)
    assert pen[0] == pytest.approx(-(5**0.6)) and pen[1] == 0.0 and pen[2] == -25.0
