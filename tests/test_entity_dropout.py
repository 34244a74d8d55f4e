"""FlickerFusion entity dropout: the numpy core and the env-to-module connector (rules: its module docstring)."""

from __future__ import annotations

import numpy as np
import pytest

from rllib_ff.connectors import EntityDropout, drop_entities, entity_dropout_obs_transform

CAPS = (7, 7)  # spread: agent, target
N_TRAIN = (4, 4)
F = 4  # test feature width


def make_obs(counts: list[tuple[int, int]], caps=CAPS) -> tuple[np.ndarray, np.ndarray]:
    """A batch of packed observations; ``counts[b]`` = present rows per type of row ``b``.

    Every present row gets a distinct id in feature 0 (``1 + global row index``) so rows can be tracked.
    """
    b, e = len(counts), sum(caps)
    ent = np.zeros((b, e, F), dtype=np.float32)
    mask = np.zeros((b, e), dtype=np.int8)
    for i, per_type in enumerate(counts):
        start = 0
        for cap, n in zip(caps, per_type):
            rows = np.arange(start, start + n)
            mask[i, rows] = 1
            ent[i, rows, 0] = rows + 1
            ent[i, rows, 1:] = rng_feats(i, rows)
            start += cap
    return ent, mask


def rng_feats(i: int, rows: np.ndarray) -> np.ndarray:
    return np.random.default_rng(100 + i).normal(size=(len(rows), F - 1)).astype(np.float32)


def blocks(caps=CAPS):
    start = 0
    for cap in caps:
        yield slice(start, start + cap)
        start += cap


def kept_ids(ent: np.ndarray, mask: np.ndarray, block: slice) -> list[list[int]]:
    return [[int(x) for x in ent[i, block, 0][mask[i, block] != 0]] for i in range(ent.shape[0])]


def run(ent, mask, *, explore, mode="domain_aware", seed=0, caps=CAPS, n_train=N_TRAIN):
    rng = np.random.default_rng(seed)
    return drop_entities(ent, mask, type_caps=caps, n_train=n_train, mode=mode, explore=explore, rng=rng)


def test_domain_aware_drops_exact_count_and_packs():
    counts = [(7, 7), (5, 6), (4, 4), (2, 7), (7, 1)]
    ent, mask = make_obs(counts)
    ent0, mask0 = ent.copy(), mask.copy()
    rng = np.random.default_rng(0)
    for _ in range(50):
        out_e, out_m = drop_entities(ent, mask, type_caps=CAPS, n_train=N_TRAIN, explore=False, rng=rng)
        assert out_e.shape == ent.shape and out_e.dtype == ent.dtype and out_m.dtype == mask.dtype
        for l, block in enumerate(blocks()):
            for i, per_type in enumerate(counts):
                n = per_type[l]
                n_kept = int(out_m[i, block].sum())
                assert n_kept == min(n, N_TRAIN[l])
                # Packed: kept rows first (in original order), zero rows after.
                assert np.all(out_m[i, block][:n_kept] == 1) and np.all(out_m[i, block][n_kept:] == 0)
                assert np.all(out_e[i, block][n_kept:] == 0)
                ids = out_e[i, block][:n_kept, 0]
                assert np.all(np.diff(ids) > 0)
                # Every kept row is an original row, features intact.
                orig = {float(r[0]): r for r in ent[i, block][mask[i, block] != 0]}
                for row in out_e[i, block][:n_kept]:
                    np.testing.assert_array_equal(row, orig[float(row[0])])
    np.testing.assert_array_equal(ent, ent0)  # inputs untouched
    np.testing.assert_array_equal(mask, mask0)


def test_in_domain_evaluation_drops_nothing():
    counts = [(4, 4), (1, 1), (3, 2), (4, 0)]
    ent, mask = make_obs(counts)
    for seed in range(5):
        out_e, out_m = run(ent, mask, explore=False, seed=seed)
        np.testing.assert_array_equal(out_e, ent)
        np.testing.assert_array_equal(out_m, mask)


@pytest.mark.parametrize("mode,explore", [("domain_aware", False), ("domain_aware", True), ("uniform", False)])
def test_agent_never_drops_itself(mode, explore):
    counts = [(7, 7), (5, 3), (2, 6), (1, 7)] * 4
    ent, mask = make_obs(counts)
    rng = np.random.default_rng(1)
    for _ in range(200):
        out_e, out_m = drop_entities(ent, mask, type_caps=CAPS, n_train=N_TRAIN, mode=mode, explore=explore, rng=rng)
        assert np.all(out_m[:, 0] == 1)
        np.testing.assert_array_equal(out_e[:, 0], ent[:, 0])


def test_agents_draw_independently_and_every_entity_is_seen():
    n_agents = 6
    ent, mask = make_obs([(7, 7)] * n_agents)  # identical observations
    rng = np.random.default_rng(2)
    seen = np.zeros(mask.shape, dtype=bool)  # by original row id
    differs = False
    for _ in range(100):
        out_e, out_m = drop_entities(ent, mask, type_caps=CAPS, n_train=N_TRAIN, explore=False, rng=rng)
        for block in blocks():
            ids = kept_ids(out_e, out_m, block)
            differs |= any(ids[i] != ids[0] for i in range(1, n_agents))
            for i in range(n_agents):
                seen[i, np.asarray(ids[i], dtype=int) - 1] = True
    assert differs
    assert np.all(seen[mask != 0]), "every present entity is kept at least once by every agent over 100 steps"


def test_fresh_draw_every_step():
    ent, mask = make_obs([(7, 7)])
    rng = np.random.default_rng(3)
    views = set()
    for _ in range(10):
        out_e, _ = drop_entities(ent, mask, type_caps=CAPS, n_train=N_TRAIN, explore=False, rng=rng)
        views.add(tuple(out_e[0, :, 0]))
    assert len(views) > 1


def test_mlp_input_and_attention_mask_match_kept_set():
    counts = [(7, 7), (6, 5), (3, 7)]
    ent, mask = make_obs(counts)
    for mode, explore in [("domain_aware", False), ("uniform", False), ("domain_aware", True)]:
        out_e, out_m = run(ent, mask, explore=explore, mode=mode, seed=4)
        for l, block in enumerate(blocks()):
            kept = kept_ids(out_e, out_m, block)
            mlp_view = out_e[:, block][:, : N_TRAIN[l]]  # what the MLP backbone reads
            for i in range(len(counts)):
                k = len(kept[i])
                if mode == "domain_aware" and not explore:
                    assert k <= N_TRAIN[l]
                # kept entities, original order (outside domain-aware evaluation more than N_train may be
                # kept; the MLP then reads the first N_train of them)
                assert [int(x) for x in mlp_view[i, :k, 0]] == kept[i][: N_TRAIN[l]]
                assert np.all(mlp_view[i, k:] == 0)
                assert np.all(out_e[i, block][k:] == 0)
                # attention mask: 1 exactly on the rows holding a kept entity
                np.testing.assert_array_equal(out_m[i, block], (np.arange(CAPS[l]) < k).astype(np.int8))


def count_distribution(counts, *, mode, explore, steps=400, seed=5):
    ent, mask = make_obs(counts)
    rng = np.random.default_rng(seed)
    dropped = [[set() for _ in CAPS] for _ in counts]
    for _ in range(steps):
        _, out_m = drop_entities(ent, mask, type_caps=CAPS, n_train=N_TRAIN, mode=mode, explore=explore, rng=rng)
        for l, block in enumerate(blocks()):
            d = mask[:, block].sum(axis=1) - out_m[:, block].sum(axis=1)
            for i in range(len(counts)):
                dropped[i][l].add(int(d[i]))
    return dropped


def test_uniform_mode_counts_range_over_zero_to_n():
    counts = [(7, 7), (5, 2), (1, 0)]
    dropped = count_distribution(counts, mode="uniform", explore=False)
    for i, (n_agent, n_target) in enumerate(counts):
        assert dropped[i][0] == set(range(n_agent))  # 0..n-1 other agents: never itself
        assert dropped[i][1] == set(range(n_target + 1))  # 0..n targets


@pytest.mark.parametrize("mode", ["domain_aware", "uniform"])
def test_training_mode_keeps_at_least_one_own_type_entity(mode):
    counts = [(4, 4), (2, 3), (1, 1), (3, 0)]  # in-domain compositions, as in training
    dropped = count_distribution(counts, mode=mode, explore=True)
    for i, (n_agent, n_target) in enumerate(counts):
        assert dropped[i][0] == set(range(n_agent))  # Delta_own in 0..n-1: itself always remains
        assert dropped[i][1] == set(range(n_target + 1))  # Delta in 0..n, can drop every target


@pytest.mark.parametrize(("mode", "explore"), [("domain_aware", True), ("uniform", False)])
def test_training_draw_is_uniform_count_then_uniform_subset(mode, explore):
    """Algorithm 1's draw, in distribution: Delta ~ Uniform(0..n) droppable rows, then a uniform subset."""
    n_draws = 24_000
    ent, mask = make_obs([(4, 3)] * n_draws)  # 3 droppable rows of each type
    out_e, out_m = run(ent, mask, explore=explore, mode=mode, seed=7)
    for block in blocks():
        kept = out_m[:, block].astype(bool)
        counts = np.bincount(3 - kept.sum(axis=1) + (block.start == 0), minlength=4)[:4]
        expected = n_draws / 4  # own type: 4 present, itself kept, 3 droppable; other type: 3
        assert np.all(np.abs(counts - expected) < 5 * np.sqrt(expected)), counts
        # Given one kept droppable row, each of the 3 is that row equally often (ids in column 0).
        ids = out_e[:, block, 0]
        first_kept = ids[:, 1] if block.start == 0 else ids[:, 0]
        one = kept.sum(axis=1) == (2 if block.start == 0 else 1)
        _, freq = np.unique(first_kept[one], return_counts=True)
        assert len(freq) == 3 and np.all(np.abs(freq - one.sum() / 3) < 5 * np.sqrt(one.sum() / 3)), freq


def test_argument_validation():
    ent, mask = make_obs([(3, 3)])
    rng = np.random.default_rng(0)
    kw = dict(type_caps=CAPS, n_train=N_TRAIN, explore=False, rng=rng)
    with pytest.raises(ValueError, match="mode must be one of"):
        drop_entities(ent, mask, **{**kw, "mode": "random"})
    with pytest.raises(ValueError, match="sum\\(type_caps\\)"):
        drop_entities(ent, mask, **{**kw, "type_caps": (7, 6), "n_train": (4, 4)})
    with pytest.raises(ValueError, match="n_train must satisfy"):
        drop_entities(ent, mask, **{**kw, "n_train": (8, 4)})
    with pytest.raises(ValueError, match="n_train must have one entry per type"):
        drop_entities(ent, mask, **{**kw, "n_train": (4,)})
    with pytest.raises(ValueError, match="entities must have shape"):
        drop_entities(ent[0], mask, **kw)
    with pytest.raises(ValueError, match="entity_mask must have shape"):
        drop_entities(ent, mask[:, :-1], **kw)
    with pytest.raises(ValueError, match="rng must be"):
        drop_entities(ent, mask, **{**kw, "rng": 0})
    with pytest.raises(ValueError, match="mode must be one of"):
        EntityDropout(type_caps=CAPS, n_train=N_TRAIN, mode="da")


def test_obs_transform_leaves_other_keys():
    ent, mask = make_obs([(7, 7), (5, 5)])
    state = np.random.default_rng(0).normal(size=ent.shape).astype(np.float32)
    obs = {"entities": ent, "entity_mask": mask, "state": state, "state_mask": mask.copy()}
    out = entity_dropout_obs_transform(CAPS, N_TRAIN)(obs, np.random.default_rng(0))
    assert out["state"] is state and out["state_mask"] is obs["state_mask"]
    assert np.all(out["entity_mask"].reshape(2, 2, 7).sum(-1) == 4)


def test_connector_on_mpev2_episode_holds_dropped_view():
    import mpev2
    from ray.rllib.env.multi_agent_episode import MultiAgentEpisode

    n_train = mpev2.n_train("spread")
    env = mpev2.MPEv2Env({"env": "spread", "domain": "ood1", "evaluation": True})
    obs, infos = env.reset(seed=0)
    original = {a: {k: np.array(v, copy=True) for k, v in o.items()} for a, o in obs.items()}
    present = {a: o["entity_mask"].reshape(2, 7).sum(-1) for a, o in obs.items()}
    assert any(np.any(p > (n_train["agent"], n_train["target"])) for p in present.values()), "ood1 must exceed N_train"

    episode = MultiAgentEpisode()
    episode.add_env_reset(observations=obs, infos=infos)
    connector = EntityDropout(type_caps=CAPS, n_train=(n_train["agent"], n_train["target"]), seed=0)
    out = connector(rl_module=None, batch={}, episodes=[episode], explore=False, shared_data={})
    assert out == {}

    stored = episode.get_observations(-1)
    assert set(stored) == set(obs)
    for a, o in stored.items():
        per_type = o["entity_mask"].reshape(2, 7).sum(-1)
        assert per_type[0] == min(present[a][0], n_train["agent"])
        assert per_type[1] == min(present[a][1], n_train["target"])
        np.testing.assert_array_equal(o["entities"][0], original[a]["entities"][0])  # itself kept
        for key in ("state", "state_mask", "entity_type", "last_action"):
            np.testing.assert_array_equal(o[key], original[a][key])


def test_connector_drops_each_new_observation_once_with_entering_and_leaving_agents():
    """Over a real episode with agents entering and leaving: at every call the piece rewrites exactly
    the agents with a new observation (those that just stepped, including one that just left),
    never an observation it already dropped, so a left agent's final view is dropped once."""
    import mpev2
    from ray.rllib.env.multi_agent_episode import MultiAgentEpisode

    dom = mpev2.Domain("churn", init={"agent": 4, "target": 4}, intra={"agent": 2}, leave={"agent": 2})
    env = mpev2.MPEv2Env({"env": "spread", "domain": dom, "evaluation": True})
    connector = EntityDropout(type_caps=CAPS, n_train=N_TRAIN, seed=0)
    entered = left = 0
    for seed in range(3):
        obs, infos = env.reset(seed=seed)
        episode = MultiAgentEpisode()
        episode.add_env_reset(observations=obs, infos=infos)
        while True:
            stepped = set(obs)
            before = {a: id(sa.get_observations(-1)) for a, sa in episode.agent_episodes.items()}
            connector(rl_module=None, batch={}, episodes=[episode], explore=True, shared_data={})
            after = {a: sa.get_observations(-1) for a, sa in episode.agent_episodes.items()}
            assert {a for a in after if id(after[a]) != before[a]} == stepped
            for a in stepped:  # what the episode holds is a dropout of what the env gave
                assert after[a]["entity_mask"].sum() <= obs[a]["entity_mask"].sum()
                assert after[a]["entity_mask"][0] == 1
            # A second call without a new env step changes nothing.
            connector(rl_module=None, batch={}, episodes=[episode], explore=True, shared_data={})
            assert all(sa.get_observations(-1) is after[a] for a, sa in episode.agent_episodes.items())
            if episode.is_done:
                break
            actions = {a: 1 for a in episode.get_agents_to_act()}
            obs, rewards, terms, truncs, infos = env.step(actions)
            entered += len(set(obs) - set(episode.agent_episodes))
            left += sum(bool(v) for k, v in terms.items() if k != "__all__" and not truncs.get(k))
            episode.add_env_step(
                observations=obs, actions=actions, rewards=rewards, infos=infos, terminateds=terms, truncateds=truncs
            )
    assert entered > 0 and left > 0
