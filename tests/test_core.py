"""Unit tests of the shared core: physics, spawning, masks and the observation layout."""

from __future__ import annotations

import mpev2
import numpy as np
import pytest
from mpev2 import Keys
from mpev2.core import (
    CONTACT_FORCE,
    CONTACT_MARGIN,
    DAMPING,
    DT,
    MASS,
    PLACEMENT_TRIES,
    EntityType,
    Scenario,
    Simulation,
    World,
    boundary_positions,
    velocity_control,
)
from mpev2.domains import Domain
from mpev2.scenarios import SCENARIOS


def world(*types: EntityType, caps=None) -> World:
    return World(types, caps or {t.name: 4 for t in types})


def test_integration_order_and_speed_clip():
    w = world(EntityType("agent", max_speed=0.3))
    (s,) = w.spawn(0, np.array([[0.0, 0.0]]))
    w.vel[s] = [0.2, 0.0]
    f = np.zeros((w.n_slots, 2))
    f[s] = [1.0, 0.0]
    w.step(f)
    assert w.pos[s, 0] == pytest.approx(0.2 * DT)  # position first, with the old velocity
    assert w.vel[s, 0] == pytest.approx(0.2 * (1 - DAMPING) + 1.0 / MASS * DT)
    f[s] = [100.0, 0.0]
    w.step(f)
    assert np.linalg.norm(w.vel[s]) == pytest.approx(0.3)  # clipped to max_speed


def test_collision_force_equal_opposite_and_mpe_formula():
    w = world(EntityType("agent", collide=True, radius=0.05))
    a, b = w.spawn(0, np.array([[0.0, 0.0], [0.08, 0.0]]))
    w.step(np.zeros((w.n_slots, 2)))
    pen = np.logaddexp(0, -(0.08 - 0.1) / CONTACT_MARGIN) * CONTACT_MARGIN
    expected = CONTACT_FORCE * pen / MASS * DT
    assert w.vel[a, 0] == pytest.approx(-expected) and w.vel[b, 0] == pytest.approx(expected)
    assert w.vel[a, 1] == 0.0


def test_non_colliding_and_static_entities():
    w = world(EntityType("agent"), EntityType("landmark", movable=False, collide=True))
    (a,) = w.spawn(0, np.array([[0.0, 0.0]]))
    (lm,) = w.spawn(1, np.array([[0.01, 0.0]]))
    f = np.zeros((w.n_slots, 2))
    f[lm] = [5.0, 5.0]
    w.step(f)
    assert np.all(w.vel[a] == 0) and np.all(w.pos[lm] == [0.01, 0.0])


def test_coincident_centres_give_no_nan():
    w = world(EntityType("agent", collide=True))
    w.spawn(0, np.zeros((2, 2)))
    w.step(np.zeros((w.n_slots, 2)))
    assert np.isfinite(w.vel).all()


class _GoalBot(Scenario):
    """One static agent far away and scripted bots that head for fixed goal points."""

    name = "goal_bot"
    types = (EntityType("agent", movable=False), EntityType("bot", accel=3.0))  # accel must not matter
    scripted = ("bot",)

    def __init__(self, goals: np.ndarray) -> None:
        self.goals = goals

    def scripted_goals(self, world: World, rng: np.random.Generator) -> np.ndarray:
        out = np.zeros((world.n_slots, 2))
        out[world.slots(1)] = self.goals
        return out

    def reward(self, world: World) -> float:
        return 0.0


def old_rule(offset: np.ndarray) -> np.ndarray:
    """The previous scripted force: along the offset, norm capped at 1 (kept to show it differs)."""
    return offset / np.maximum(np.linalg.norm(offset, axis=1, keepdims=True), 1.0)


# (position, velocity, goal) -> force u, by hand: u = (d - v dt) / dt - v (1 - damping), d = goal - p,
# then u / |u| where |u| > 1.
HAND = [
    # at rest, 0.05 from the goal: u = 0.05 / 0.1 = 0.5 (the old rule pushed with 0.05)
    ((0.0, 0.0), (0.0, 0.0), (0.05, 0.0), (0.5, 0.0)),
    # at speed 0.8 towards a goal 0.03 ahead: u = (0.03 - 0.08) / 0.1 - 0.6 = -1.1 -> brakes with (-1, 0);
    # the old rule pushed on, (0.03, 0)
    ((0.0, 0.0), (0.8, 0.0), (0.03, 0.0), (-1.0, 0.0)),
    # at speed 1 along x, goal (0.5, 0.5) away: u = (0.4 / 0.1 - 0.75, 0.5 / 0.1) = (3.25, 5) -> / 5.9636
    ((0.0, 0.0), (1.0, 0.0), (0.5, 0.5), (3.25 / np.hypot(3.25, 5.0), 5.0 / np.hypot(3.25, 5.0))),
    # slow drift, goal 0.022 away: u = ((0.02 - 0.01) / 0.1 - 0.075, (-0.01 + 0.02) / 0.1 + 0.15) = (0.025, 0.25)
    ((1.0, 1.0), (0.1, -0.2), (1.02, 0.99), (0.025, 0.25)),
]


def test_velocity_control_matches_hand_computation_and_differs_from_old_rule():
    p, v, goal, expected = (np.array(col, dtype=np.float64) for col in zip(*HAND, strict=True))
    u = velocity_control(goal - p, v)
    np.testing.assert_allclose(u, expected, rtol=1e-12, atol=1e-12)
    assert np.linalg.norm(u, axis=1).max() <= 1.0 + 1e-12
    old = old_rule(goal - p)
    assert (np.abs(u - old).max(axis=1) > 0.05).all()  # every state: the old rule gives another force
    assert np.linalg.norm(u[0]) == pytest.approx(10 * np.linalg.norm(old[0]))  # within 0.1: 10x the push


def test_scripted_entities_move_by_the_controller_without_accel():
    p, v, goal, expected = (np.array(col, dtype=np.float64) for col in zip(*HAND, strict=True))
    sc = _GoalBot(goal)
    sim = Simulation(
        sc,
        Domain("d", {"agent": 1, "bot": len(HAND)}).validated(("agent", "bot")),
        {"agent": 1, "bot": 4},
        evaluation=False,
    )
    sim.reset(np.random.default_rng(0))
    w = sim.world
    bots = w.slots(1)
    w.pos[w.slots(0)] = [50.0, 50.0]
    w.pos[bots], w.vel[bots] = p, v
    sim.step(np.zeros(1, dtype=np.int64))
    np.testing.assert_allclose(w.pos[bots], p + v * DT, rtol=1e-12)  # position first, old velocity
    np.testing.assert_allclose(w.vel[bots], v * (1 - DAMPING) + expected / MASS * DT, rtol=1e-12, atol=1e-12)


def test_scenario_type_names_are_checked():
    class Bad(_GoalBot):
        scripted = ("agent",)

    dom = Domain("d", {"agent": 1, "bot": 1}).validated(("agent", "bot"))
    with pytest.raises(ValueError, match="scripted 'agent' is not one of"):
        Simulation(Bad(np.zeros((1, 2))), dom, {"agent": 1, "bot": 1}, evaluation=False)

    class Bad2(_GoalBot):
        overlap_free = (("agent", "nope"),)

    with pytest.raises(ValueError, match="overlap_free 'nope' is not one of"):
        Simulation(Bad2(np.zeros((1, 2))), dom, {"agent": 1, "bot": 1}, evaluation=False)


class _Crowded(_GoalBot):
    """Every reset position is drawn in a tiny square: the placement must re-draw (or give up)."""

    overlap_free = (("agent", "bot"),)
    half = 0.2

    def __init__(self) -> None:
        super().__init__(np.zeros((1, 2)))
        self.draws = 0

    def init_positions(self, type_name: str, n: int, rng: np.random.Generator) -> np.ndarray:
        self.draws += n
        return rng.uniform(-self.half, self.half, size=(n, 2))


def test_overlap_free_placement_redraws_until_clear():
    sc = _Crowded()
    dom = Domain("d", {"agent": 1, "bot": 4}).validated(("agent", "bot"))
    sim = Simulation(sc, dom, {"agent": 1, "bot": 4}, evaluation=False)
    for seed in range(200):
        sim.reset(np.random.default_rng(seed))
        w = sim.world
        d = w.distance(np.flatnonzero(w.present), np.flatnonzero(w.present))
        assert (d[~np.eye(len(d), dtype=bool)] > 0).all(), seed
    assert sc.draws > 200 * 5  # there were overlaps to re-draw


def test_overlap_free_placement_gives_up_after_the_last_try():
    sc = _Crowded()
    sc.half = 0.0  # every draw is the origin: no placement can succeed
    dom = Domain("d", {"agent": 1, "bot": 2}).validated(("agent", "bot"))
    sim = Simulation(sc, dom, {"agent": 1, "bot": 2}, evaluation=False)
    sim.reset(np.random.default_rng(0))
    # 3 drawn at spawn; the two bots each get PLACEMENT_TRIES - 1 more draws, then keep the last.
    assert sc.draws == 3 + 2 * (PLACEMENT_TRIES - 1)
    assert (sim.world.pos[sim.world.present] == 0).all()


def test_boundary_positions_on_the_square():
    p = boundary_positions(2.0, 4000, np.random.default_rng(0))
    on_edge = np.isclose(np.abs(p), 2.0).any(axis=1)
    assert on_edge.all() and (np.abs(p) <= 2.0 + 1e-12).all()
    edges = np.stack([np.isclose(p[:, 1], 2), np.isclose(p[:, 0], 2), np.isclose(p[:, 1], -2), np.isclose(p[:, 0], -2)])
    assert (edges.mean(axis=1) > 0.2).all()  # all four edges used


class _Short(_GoalBot):
    """Two steps per episode: entry steps are drawn from {0, 1} in training; bots stand still."""

    t_max = 2
    scripted = ()

    def scripted_goals(self, world: World, rng: np.random.Generator) -> None:
        return None


def test_entry_drawn_at_step_0_never_happens_and_at_s_shows_after_s_steps():
    # The reference implementation increments its step counter before it processes the entries
    # drawn for that count: an entry drawn at 0 never happens, one drawn at 1 shows after step 1.
    dom = Domain("d", {"agent": 1, "bot": 1}, {"bot": 1}).validated(("agent", "bot"))
    sim = Simulation(_Short(np.zeros((2, 2))), dom, {"agent": 1, "bot": 2}, evaluation=False)
    bots_after = []
    for seed in range(400):
        sim.reset(np.random.default_rng(seed))
        counts = []
        for _ in range(2):
            sim.step(np.zeros(1, dtype=np.int64))
            counts.append(len(sim.world.slots(1)))
        assert counts in ([1, 1], [2, 2]), counts
        if counts[0] == 2:
            assert sim.world.spawn_step[sim.world.slots(1)].tolist() == [-1, 1]
        bots_after.append(counts[0])
    share = np.mean(np.array(bots_after) == 2)  # drawn at 1 (half the episodes): entered
    assert 0.4 < share < 0.6, share


def test_entries_land_on_the_square_at_0_98_bound_except_adversary():
    # The reference implementation: set_pos_random(entity, boundary * 0.98) in Spread (agents),
    # Tag, Guard, Repel and Hunt; Adversary's agents and adversaries on the boundary itself.
    rng = np.random.default_rng(0)
    for name, types in mpev2.ENTITY_TYPES.items():
        sc = SCENARIOS[name]()
        for t in types:
            if (name, t) in {("spread", "target"), ("adversary", "target"), ("adversary", "decoy")}:
                continue  # placed inside the area (their own rules)
            p = sc.entry_positions(t, 2000, rng)
            scale = 1.0 if name == "adversary" else 0.98
            edge = scale * sc.bound
            assert np.isclose(np.abs(p).max(axis=1), edge).all(), (name, t)
            assert p.min() < -edge + 0.01 and p.max() > edge - 0.01, (name, t)
            sides = [np.isclose(p[:, 1], edge), np.isclose(p[:, 0], edge)]
            sides += [np.isclose(p[:, 1], -edge), np.isclose(p[:, 0], -edge)]
            assert all(0.2 < s.mean() < 0.3 for s in sides), (name, t)  # the four sides alike


def test_entering_entities_spawn_on_the_entry_square_in_an_episode():
    env = mpev2.parallel_env("tag", "ood2")
    seen = 0
    for seed in range(10):
        env.reset(seed=seed)
        w = env.sim.world
        while env.agents:
            env.step(dict.fromkeys(env.agents, 0))
            new = w.slots(1)[w.spawn_step[w.slots(1)] == w.t]
            seen += len(new)
            assert np.isclose(np.abs(w.pos[new]).max(axis=1), 0.98 * 2.0).all()
    assert seen >= 10


def test_capacity_exceeded_names_type():
    w = world(EntityType("agent"), caps={"agent": 2})
    w.spawn(0, np.zeros((2, 2)))
    with pytest.raises(ValueError, match=r"'agent'.*2 slots"):
        w.spawn(0, np.zeros((1, 2)))


def test_observation_layout_packed_by_type_own_row_first():
    w = world(EntityType("agent"), EntityType("target", movable=False), caps={"agent": 4, "target": 3})
    w.spawn(0, np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]))
    w.spawn(1, np.array([[0.0, 5.0], [0.0, 6.0]]))
    w.remove(np.array([1]))  # agent slot 1 leaves: the others are packed, no gap
    w.remove(np.array([4]))  # target slot 4 (the first target) leaves
    ents, mask, state, smask = w.observe()
    assert ents.shape == (2, 7, 6)
    np.testing.assert_array_equal(mask, [[1, 1, 0, 0, 1, 0, 0]] * 2)
    np.testing.assert_array_equal(ents[0, :2, 2], [0.0, 2.0])  # agent 0: itself, then agent 2
    np.testing.assert_array_equal(ents[1, :2, 2], [2.0, 0.0])  # agent 2: itself, then agent 0
    np.testing.assert_array_equal(ents[:, 4, 3], [6.0, 6.0])
    assert (ents[:, 2:4] == 0).all() and (ents[:, 5:] == 0).all()  # padding rows are zero
    np.testing.assert_array_equal(state[:2, 2], [0.0, 2.0])
    np.testing.assert_array_equal(smask, [1, 1, 0, 0, 1, 0, 0])
    np.testing.assert_array_equal(w.entity_type, [0, 0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(ents[0, 4, :2], [0, 1])  # type one-hot


def test_env_obs_state_is_never_agent_centred_and_last_action_one_hot():
    env = mpev2.parallel_env("spread", mpev2.Domain("fixed", {"agent": 3, "target": 2}))
    env.reset(seed=0)
    obs, *_ = env.step({"agent_0": 1, "agent_1": 4, "agent_2": 0})
    np.testing.assert_array_equal(obs["agent_0"][Keys.LAST_ACTION], [0, 1, 0, 0, 0])
    np.testing.assert_array_equal(obs["agent_1"][Keys.LAST_ACTION], [0, 0, 0, 0, 1])
    np.testing.assert_array_equal(obs["agent_0"][Keys.STATE], obs["agent_2"][Keys.STATE])
    own = [obs[a][Keys.ENTITIES][0, 2:4] for a in ("agent_0", "agent_1", "agent_2")]
    np.testing.assert_array_equal(np.stack(own), obs["agent_0"][Keys.STATE][:3, 2:4])


def test_new_agent_starts_with_zero_last_action():
    env = mpev2.parallel_env("spread", "ood1", evaluation=True)
    obs, _ = env.reset(seed=0)
    ids = set(obs)
    while env.agents:
        obs, *_ = env.step(dict.fromkeys(env.agents, 2))
        for new in set(obs) - ids:
            assert not obs[new][Keys.LAST_ACTION].any()
            assert obs[new][Keys.ENTITIES][0, 2:4].tolist() != [0.0, 0.0]
        ids = set(obs)
