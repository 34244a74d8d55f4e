"""Per-env properties with a heuristic policy, and rewards recomputed from positions.

The reward formulas here are written out again with plain Python loops over the present
entities (paper appendix A2-A7), independently of the scenario code.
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
        # A step's reward is computed on the state after its physics and before the entities
        # entering after it (spawn_step == world.t; they take part from the next step).
        w = env.sim.world
        if w.spawn_step[w.present].max(initial=-1) == w.t:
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


def guard_goal_trace(domain, seed: int, *, events=None):
    """Per step of a no-op Guard episode: (steps taken, target slots, their positions, the goals
    the step's physics steers them to, spawn steps). ``events``: (step, type, +1) entries that
    replace the drawn schedule."""
    env = mpev2.parallel_env("guard", domain)
    env.reset(seed=seed)
    sc, sim = env.scenario, env.sim
    if events is not None:
        sim.events = sorted((s, i, l, k) for i, (s, l, k) in enumerate(events))
    trace = []
    original = sc.scripted_goals

    def spy(world, rng):
        goals = original(world, rng)
        tar = world.slots(1)
        trace.append((world.t, tar.copy(), world.pos[tar].copy(), goals[tar].copy(), world.spawn_step[tar].copy()))
        return goals

    sc.scripted_goals = spy
    while env.agents:
        env.step(dict.fromkeys(env.agents, 0))
    return trace


GUARD_DRAWS = [1, 52, 103, 154]  # steps taken when the reference draws new goals


def test_guard_goal_schedule_matches_the_reference():
    # The reference (simple_guard.py): targets stand still at step 1 (goal = own position), new
    # goals right after step 1 and then every 51 steps.
    trace = guard_goal_trace(mpev2.Domain("fixed", {"agent": 1, "target": 3}), seed=1)
    assert [t for t, *_ in trace] == list(range(200))
    np.testing.assert_array_equal(trace[0][3], trace[0][2])  # step 1: goal = own position (at rest)
    drawn = [t for t, _, _, goal, _ in trace[1:] if not np.array_equal(goal, trace[t - 1][3])]
    assert drawn == GUARD_DRAWS
    for t in drawn:
        _, _, pos, goal, _ = trace[t]
        assert ((np.abs(goal - pos) <= 0.75 + 1e-12) | np.isclose(np.abs(goal), 1.95)).all()
        assert (np.abs(goal) <= 2.0 - 0.05 + 1e-12).all()
        gaps = np.sqrt(((goal[:, None] - goal[None]) ** 2).sum(-1))[np.triu_indices(len(goal), 1)]
        assert (gaps >= 0.2).all()


def test_guard_goals_are_offsets_clipped_inside_the_bound_and_spaced():
    from mpev2.scenarios.guard import Guard

    sc, rng = Guard(), np.random.default_rng(0)
    pos = np.array([[1.9, -1.99], [0.0, 0.0], [0.05, 0.0], [-1.96, 1.5]])
    draws = np.stack([sc.new_goals(pos, rng) for _ in range(3000)])  # (draw, target, axis)
    assert (np.abs(draws) <= 1.95 + 1e-12).all()
    assert (draws[:, 0, 0] == 1.95).mean() > 0.4 and (draws[:, 0, 1] == -1.95).mean() > 0.4  # clipped
    off = draws[:, 1] - pos[1]
    assert (np.abs(off) <= 0.75).all() and off.min() < -0.74 and off.max() > 0.74  # U(-0.75, 0.75)^2
    gaps = np.sqrt(((draws[:, :, None] - draws[:, None]) ** 2).sum(-1))
    assert (gaps[:, ~np.eye(4, dtype=bool)] >= 0.2).all()


def test_guard_entering_target_keeps_its_own_position_until_the_next_draw():
    # Target 2 enters at step 30 (drawn for at 52), target 3 at 52, a draw step: the reference
    # draws before it adds the entrant, so target 3 holds its own position until step 103.
    trace = guard_goal_trace(
        mpev2.Domain("fixed", {"agent": 1, "target": 2}, {"target": 2}), seed=3, events=[(30, 1, 1), (52, 1, 1)]
    )
    first_draw = {30: 52, 52: 103}
    for t, _, pos, goal, spawn in trace:
        for k in np.flatnonzero(spawn >= 0):
            if t < first_draw[int(spawn[k])]:
                np.testing.assert_array_equal(goal[k], pos[k])  # follows it: brakes, no pull back
            else:
                assert not np.array_equal(goal[k], pos[k])
    assert [len(tar) for _, tar, *_ in trace][29:32] == [2, 3, 3] and len(trace[52][1]) == 4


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


def hunt_world(agent_pos, adv_pos, adv_vel=None):
    """A Hunt world with the given agents and adversaries (positions set by hand, after reset)."""
    agent_pos, adv_pos = np.asarray(agent_pos, float), np.asarray(adv_pos, float)
    env = mpev2.parallel_env("hunt", mpev2.Domain("fixed", {"agent": len(agent_pos), "adversary": len(adv_pos)}))
    env.reset(seed=0)
    w = env.sim.world
    w.pos[w.slots(0)], w.pos[w.slots(1)] = agent_pos, adv_pos
    w.vel[w.slots(1)] = 0.0 if adv_vel is None else adv_vel
    return env, w


def hunt_offsets(env, w, rng) -> np.ndarray:
    """Hunt's goal vectors ``d`` (goal point - position) of the adversaries."""
    adv = w.slots(1)
    return env.scenario.scripted_goals(w, rng)[adv] - w.pos[adv]


def test_hunt_flees_the_nearest_agent_within_half_the_bound():
    # Adversary 0: nearest agent (0, 0) at centre distance 0.5 < B/2 = 1 -> d = p - p_agent.
    # Adversary 1: nearest agent (1.5, 1.5) at 0.99 < 1 -> d = (0.7, 0.7) (the other agent is farther).
    env, w = hunt_world([[0.0, 0.0], [1.5, 1.5]], [[0.3, 0.4], [1.5 - 0.7, 1.5 - 0.7]])
    d = hunt_offsets(env, w, np.random.default_rng(0))
    np.testing.assert_allclose(d, [[0.3, 0.4], [-0.7, -0.7]], atol=1e-12)
    env.step({"agent_0": 0, "agent_1": 0})  # the controller then pushes straight away (at rest: u = d / dt, capped)
    np.testing.assert_allclose(w.vel[w.slots(1)], np.array([[0.6, 0.8], [-(0.5**0.5)] * 2]) / 2 * 0.1, atol=1e-12)


def test_hunt_moves_at_random_when_no_agent_is_within_half_the_bound():
    env, w = hunt_world([[0.0, 0.0]], [[1.01, 0.0], [0.0, -1.2]])  # centre distances 1.01 and 1.2 >= 1
    rng = np.random.default_rng(0)
    d = np.stack([hunt_offsets(env, w, rng) for _ in range(4000)])  # (draws, adversary, axis)
    assert (np.abs(d) <= 1.0).all()
    assert (d.min(axis=0) < -0.99).all() and (d.max(axis=0) > 0.99).all()  # the whole square U(-1, 1)^2
    assert np.abs(d.mean(axis=0)).max() < 0.05 and np.abs(d.std(axis=0) - 1 / 3**0.5).max() < 0.02
    assert len(np.unique(d[:, 0, 0])) == len(d)  # a fresh draw every step, no heading kept
    assert abs(np.corrcoef(d[:, 0, 0], d[:, 1, 0])[0, 1]) < 0.05  # independent per adversary


def test_hunt_clamps_an_axis_that_would_leave_the_area():
    # Adversary 0 drifts out at x (1.95 + 1.0 dt = 2.05 > 2): d_x = 2 - 1.95, y random.
    # Adversary 1 flees the agent at (-1.5, -1.6) but would cross y = -2 (-1.95 - 0.6 dt): d_y = -2 + 1.95,
    # its x stays the flee value (-1.8 + 1.5 = -0.3).
    env, w = hunt_world([[-1.5, -1.6]], [[1.95, 0.0], [-1.8, -1.95]], adv_vel=[[1.0, 0.0], [0.0, -0.6]])
    rng = np.random.default_rng(0)
    for _ in range(50):
        d = hunt_offsets(env, w, rng)
        assert d[0, 0] == pytest.approx(2.0 - 1.95) and abs(d[0, 1]) <= 1.0
        np.testing.assert_allclose(d[1], [-0.3, -2.0 + 1.95], atol=1e-12)
    # Inside the area (next position in bounds) nothing is clamped, even right at the edge.
    env, w = hunt_world([[0.0, 0.0]], [[1.99, 0.0]], adv_vel=[[0.05, 0.0]])
    assert np.all(np.abs(hunt_offsets(env, w, rng)) <= 1.0)


def test_hunt_adversaries_stay_in_the_area():
    # The clamp acts on the next step's velocity, so an adversary overshoots the edge by about one
    # step's travel (max speed 1.0 x dt) at most, plus what a contact with an agent pushes; fleeing
    # adversaries pinned at the edge hover there. Without the clamp they would run away for good.
    worst = []

    def check(env, r):
        w = env.sim.world
        worst.extend(np.abs(w.pos[w.slots(1)]).max(axis=1).tolist())

    for seed in range(4):
        rollout("hunt", "ood2", "heuristic", seed, hook=check)
        rollout("hunt", "ood2", "random", seed, hook=check)
    worst = np.array(worst)
    assert worst.max() < 2.0 + 0.3 and (worst > 2.0 + 0.1).mean() < 0.02, (worst.max(), (worst > 2.1).mean())


@pytest.mark.parametrize(
    ("env_name", "groups"),
    [
        ("tag", [(0, 1)]),
        ("spread", [(0,), (1,)]),
        ("guard", [(0, 1)]),
        ("repel", [(0, 1)]),
        ("hunt", [(0, 1)]),
    ],
)
def test_reset_positions_do_not_overlap(env_name, groups):
    # OOD (5 + 5 entities) and in-domain; Repel's 5 adversaries in a 0.4 x 0.4 square overlap often
    # without re-drawing. The distribution stays init_positions' (e.g. Tag's adversaries in the corner).
    for domain in ("in_domain", "ood1"):
        env = mpev2.parallel_env(env_name, domain)
        for seed in range(150):
            env.reset(seed=seed)
            w = env.sim.world
            for group in groups:
                slots = np.concatenate([w.slots(l) for l in group])
                d = w.distance(slots, slots)
                assert (d[~np.eye(len(slots), dtype=bool)] > 0).all(), (env_name, domain, seed)
            if env_name == "tag":
                adv = w.pos[w.slots(1)]
                assert (adv[:, 0] <= -1.2).all() and (adv[:, 1] >= 1.2).all()
