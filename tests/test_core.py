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
    EntityType,
    World,
    boundary_positions,
    scripted_force,
)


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


def test_scripted_force_norm_capped_at_one():
    f = scripted_force(np.array([[3.0, 4.0], [0.3, 0.4], [0.0, 0.0]]))
    np.testing.assert_allclose(np.linalg.norm(f, axis=1), [1.0, 0.5, 0.0])


def test_boundary_positions_on_the_square():
    p = boundary_positions(2.0, 4000, np.random.default_rng(0))
    on_edge = np.isclose(np.abs(p), 2.0).any(axis=1)
    assert on_edge.all() and (np.abs(p) <= 2.0 + 1e-12).all()
    edges = np.stack([np.isclose(p[:, 1], 2), np.isclose(p[:, 0], 2), np.isclose(p[:, 1], -2), np.isclose(p[:, 0], -2)])
    assert (edges.mean(axis=1) > 0.2).all()  # all four edges used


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
