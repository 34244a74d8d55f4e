"""FlickerFusion entity dropout: the numpy core, the evaluation transform and the env-to-module
connector, each against its rule (the reference's per-episode training draw, the paper-text per-step
ablation, DAED, the "without DA" rule) and the connector's per-episode state."""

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


def run(ent, mask, *, explore, mode="domain_aware", seed=0, caps=CAPS, n_train=N_TRAIN, **kw):
    rng = np.random.default_rng(seed)
    return drop_entities(ent, mask, type_caps=caps, n_train=n_train, mode=mode, explore=explore, rng=rng, **kw)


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


@pytest.mark.parametrize(
    "mode,explore,train_draw",
    [
        ("domain_aware", False, "episode"),
        ("domain_aware", True, "episode"),
        ("domain_aware", True, "step"),
        ("uniform", False, "episode"),
    ],
)
def test_agent_never_drops_itself(mode, explore, train_draw):
    counts = [(7, 7), (5, 3), (2, 6), (1, 7), (3, 3), (2, 2)] * 4
    ent, mask = make_obs(counts)
    rng = np.random.default_rng(1)
    kw = dict(type_caps=CAPS, n_train=N_TRAIN, mode=mode, explore=explore, train_draw=train_draw, intra_max=(2, 2))
    for _ in range(200):
        out_e, out_m = drop_entities(ent, mask, rng=rng, **kw)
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


def count_distribution(counts, *, mode, explore, steps=400, seed=5, **kw):
    ent, mask = make_obs(counts)
    rng = np.random.default_rng(seed)
    dropped = [[set() for _ in CAPS] for _ in counts]
    for _ in range(steps):
        _, out_m = drop_entities(ent, mask, type_caps=CAPS, n_train=N_TRAIN, mode=mode, explore=explore, rng=rng, **kw)
        for l, block in enumerate(blocks()):
            d = mask[:, block].sum(axis=1) - out_m[:, block].sum(axis=1)
            for i in range(len(counts)):
                dropped[i][l].add(int(d[i]))
    return dropped


def test_without_da_count_ranges_over_zero_to_excess_of_n_max():
    """Each row is its own episode: w ~ U{0..max(0, n_reset + intra_max - n_train)}, clipped to the
    droppable rows."""
    counts = [(7, 7), (5, 2), (1, 1), (3, 3)]
    dropped = count_distribution(counts, mode="uniform", explore=False, intra_max=(2, 0))
    for i, (n_agent, n_target) in enumerate(counts):
        assert dropped[i][0] == set(range(min(max(0, n_agent + 2 - 4), n_agent - 1) + 1)), (i, dropped[i][0])
        assert dropped[i][1] == set(range(max(0, n_target - 4) + 1)), (i, dropped[i][1])
    # In-domain (n_max <= n_train): nothing is dropped.
    in_domain = count_distribution([(3, 3), (2, 1)], mode="uniform", explore=False, intra_max=(1, 1))
    assert all(d == {0} for row in in_domain for d in row)


@pytest.mark.parametrize("mode", ["domain_aware", "uniform"])
def test_step_draw_keeps_at_least_one_own_type_entity(mode):
    """The paper-text ablation: Delta ~ U{0..droppable} every step, whatever the evaluation mode."""
    counts = [(4, 4), (2, 3), (1, 1), (3, 0)]  # in-domain compositions, as in training
    dropped = count_distribution(counts, mode=mode, explore=True, train_draw="step")
    for i, (n_agent, n_target) in enumerate(counts):
        assert dropped[i][0] == set(range(n_agent))  # Delta_own in 0..n-1: itself always remains
        assert dropped[i][1] == set(range(n_target + 1))  # Delta in 0..n, can drop every target


def test_episode_draw_counts_follow_the_cap_table():
    """Each row is its own episode at its reset composition n_reset: the count is d0 ~ U{0..c_init}."""
    counts = [(1, 1), (2, 2), (3, 3), (3, 2), (2, 3)]
    dropped = count_distribution(counts, mode="domain_aware", explore=True)
    c_init_agent = {1: 0, 2: 0, 3: 1}
    c_init_other = {1: 0, 2: 1, 3: 2}
    for i, (n_agent, n_target) in enumerate(counts):
        assert dropped[i][0] == set(range(c_init_agent[n_agent] + 1)), (i, dropped[i][0])
        assert dropped[i][1] == set(range(c_init_other[n_target] + 1)), (i, dropped[i][1])
    # Outside the table (n_reset = 4): nothing.
    assert count_distribution([(4, 4)], mode="domain_aware", explore=True) == [[{0}, {0}]]


def test_never_dropped_types_stay_in_every_rule():
    caps, n_train = (3, 3, 3), (2, 2, 2)
    ent, mask = make_obs([(3, 3, 3)] * 200, caps=caps)
    count_caps = [{1: (0, 0), 2: (0, 1), 3: (1, 1)}, {1: (0, 0), 2: (1, 1), 3: (2, 1)}, None]
    for explore, mode, draw in [
        (True, "domain_aware", "episode"),
        (True, "domain_aware", "step"),
        (False, "domain_aware", "episode"),
        (False, "uniform", "episode"),
    ]:
        _, out_m = run(
            ent,
            mask,
            explore=explore,
            mode=mode,
            caps=caps,
            n_train=n_train,
            train_draw=draw,
            count_caps=count_caps,
            intra_max=(1, 1, 1),
        )
        assert np.all(out_m[:, 6:9] == 1), (explore, mode, draw)
        assert np.any(out_m[:, :6] == 0), "the other types are dropped"


def test_step_draw_is_uniform_count_then_uniform_subset():
    """Algorithm 1's draw, in distribution: Delta ~ Uniform(0..n) droppable rows, then a uniform subset."""
    n_draws = 24_000
    ent, mask = make_obs([(4, 3)] * n_draws)  # 3 droppable rows of each type
    out_e, out_m = run(ent, mask, explore=True, mode="domain_aware", seed=7, train_draw="step")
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
    with pytest.raises(ValueError, match=r"train_draw must be one of \('episode', 'step'\), got 'steps'"):
        drop_entities(ent, mask, **{**kw, "train_draw": "steps"})
    with pytest.raises(ValueError, match="train_draw must be one of"):
        EntityDropout(type_caps=CAPS, n_train=N_TRAIN, train_draw=None)
    with pytest.raises(ValueError, match="intra_max must be 2 ints >= 0"):
        drop_entities(ent, mask, **{**kw, "intra_max": (1,)})
    with pytest.raises(ValueError, match="intra_max"):
        drop_entities(ent, mask, **{**kw, "intra_max": (1, -1)})
    with pytest.raises(ValueError, match="count_caps must have one entry per type"):
        drop_entities(ent, mask, **{**kw, "count_caps": [None]})
    with pytest.raises(ValueError, match=r"count_caps\[1\] must be a mapping"):
        drop_entities(ent, mask, **{**kw, "count_caps": [None, (0, 1)]})
    with pytest.raises(ValueError, match=r"count_caps\[0\] needs entries"):
        drop_entities(ent, mask, **{**kw, "count_caps": [{0: (0, 0)}, None]})
    with pytest.raises(ValueError, match=r"count_caps\[0\]"):
        drop_entities(ent, mask, **{**kw, "count_caps": [{2: (0, -1)}, None]})


def test_obs_transform_leaves_other_keys():
    ent, mask = make_obs([(7, 7), (5, 5)])
    state = np.random.default_rng(0).normal(size=ent.shape).astype(np.float32)
    obs = {"entities": ent, "entity_mask": mask, "state": state, "state_mask": mask.copy()}
    out = entity_dropout_obs_transform(CAPS, N_TRAIN)(obs, np.random.default_rng(0))
    assert out["state"] is state and out["state_mask"] is obs["state_mask"]
    assert np.all(out["entity_mask"].reshape(2, 2, 7).sum(-1) == 4)


def test_row_last_actions_move_with_their_rows():
    """entity_last_action (the agents' previous actions per row) is packed with its rows, by the
    transform and by the connector alike, and is -1 on the rows left empty; state_last_action is
    never touched."""
    ent, mask = make_obs([(7, 7), (5, 5)])
    row_actions = np.where(mask != 0, (ent[..., 0].astype(np.int64) % 5), -1).astype(np.int8)  # from the row id
    obs = {"entities": ent, "entity_mask": mask, "entity_last_action": row_actions, "state_last_action": row_actions[0]}
    out = entity_dropout_obs_transform(CAPS, N_TRAIN)(obs, np.random.default_rng(0))
    kept = out["entity_mask"] != 0
    np.testing.assert_array_equal(out["entity_last_action"][kept], out["entities"][kept][:, 0].astype(np.int64) % 5)
    assert (out["entity_last_action"][~kept] == -1).all() and (~kept).any()
    assert out["state_last_action"] is obs["state_last_action"]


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
        for key in ("state", "state_mask", "state_last_action", "entity_type", "last_action"):
            np.testing.assert_array_equal(o[key], original[a][key])
        # Every kept row keeps its agent's last action: the rows are found by their features.
        for row in np.flatnonzero(o["entity_mask"]):
            (src,) = np.flatnonzero((original[a]["entities"] == o["entities"][row]).all(-1))[:1]
            assert o["entity_last_action"][row] == original[a]["entity_last_action"][src]
        assert (o["entity_last_action"][o["entity_mask"] == 0] == -1).all()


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


# ---------------------------------------------------------------------------- per-episode state
def block_counts(o: dict, key: str) -> np.ndarray:
    return np.asarray(o[key]).reshape(-1, 2, 7).sum(-1)  # [..., (agents, targets)]


def run_envs_like_rllib(connector, *, n_envs: int, n_episodes: int, explore: bool, domain="in_domain", seed=0):
    """``n_envs`` MPEv2 Spread envs stepped in lockstep with random actions, the connector called as
    RLlib 2.60's ``MultiAgentEnvRunner`` calls it: all ongoing episodes after every step, a separate
    call with the finished ones, and a finished env's new episode passed once EMPTY (its reset
    observation arrives with the next vector step); returns the finished episodes and the most
    episodes the piece tracked at once."""
    import mpev2
    from ray.rllib.env.multi_agent_episode import MultiAgentEpisode

    rng = np.random.default_rng(seed)
    envs = [
        mpev2.MPEv2Env({"env": "spread", "domain": domain, "composition_weights": "flicker_fusion"})
        for _ in range(n_envs)
    ]
    ongoing, done, most, pending = [], [], 0, {}
    for i, env in enumerate(envs):
        obs, infos = env.reset(seed=seed * 1000 + i)
        ongoing.append(MultiAgentEpisode())
        ongoing[-1].add_env_reset(observations=obs, infos=infos)
    connector(rl_module=None, batch={}, episodes=ongoing, explore=explore, shared_data={})
    while len(done) < n_episodes:
        finished = []
        for i, env in enumerate(envs):
            ep = ongoing[i]
            if i in pending:  # the vector env's autoreset: the reset observation comes one step later
                ep.add_env_reset(observations=pending[i][0], infos=pending[i][1])
                del pending[i]
                continue
            actions = {a: int(rng.integers(5)) for a in ep.get_agents_to_act()}
            obs, rewards, terms, truncs, infos = env.step(actions)
            ep.add_env_step(
                observations=obs, actions=actions, rewards=rewards, infos=infos, terminateds=terms, truncateds=truncs
            )
            if ep.is_done:
                finished.append(ep)
                pending[i] = env.reset()
                ongoing[i] = MultiAgentEpisode()
        if finished:
            connector(rl_module=None, batch={}, episodes=finished, explore=explore, shared_data={})
            done += finished
        connector(rl_module=None, batch={}, episodes=ongoing, explore=explore, shared_data={})
        most = max(most, connector.num_tracked_episodes)
    return done, most


def per_step_counts(episode) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """``(agent id, present [T, 2], visible [T, 2])`` of every agent of a finished episode."""
    out = []
    for aid, sa in episode.agent_episodes.items():
        obs = sa.get_observations(slice(None))
        ent_mask = np.stack([o["entity_mask"] for o in obs]) if isinstance(obs, list) else obs["entity_mask"]
        st_mask = np.stack([o["state_mask"] for o in obs]) if isinstance(obs, list) else obs["state_mask"]
        out.append((aid, block_counts({"m": st_mask}, "m"), block_counts({"m": ent_mask}, "m")))
    return out


@pytest.mark.parametrize("n_envs", [8, 32])
def test_connector_episode_draw_over_many_envs(n_envs):
    """The reference training draw on MPEv2 Spread (agents entering) with 8 or 32 envs whose episodes
    end and restart: per episode one count per type and composition, shared by every agent; never a
    view without targets or without other agents when one exists; the state of finished episodes is
    dropped."""
    from conftest import mpev2_count_caps

    connector = EntityDropout(type_caps=CAPS, n_train=N_TRAIN, count_caps=mpev2_count_caps("spread"), seed=1)
    episodes, most = run_envs_like_rllib(connector, n_envs=n_envs, n_episodes=n_envs + 4, explore=True)
    assert most <= n_envs + len(episodes), most
    assert connector.num_tracked_episodes <= n_envs  # the finished ones are gone
    changed_composition = 0
    for ep in episodes:
        by_composition: dict[tuple, set] = {}
        for _, present, visible in per_step_counts(ep):
            dropped = present - visible
            assert np.all(visible[:, 1] >= 1), "an agent-step without any target"
            assert np.all(visible[present[:, 0] >= 2, 0] >= 2), "an agent-step without other agents"
            for p, d in zip(map(tuple, present), map(tuple, dropped)):
                by_composition.setdefault(p, set()).add(d)
        assert all(len(v) == 1 for v in by_composition.values()), by_composition
        changed_composition += len(by_composition) > 1
    assert changed_composition > 0, "entries must have changed some compositions"
    # Every episode got its draws at its reset observation (not at the empty call before it).
    full_view = [np.all(p == v) for ep in episodes for aid, p, v in per_step_counts(ep) if aid == "agent_0"]
    assert np.mean(full_view) < 0.5, np.mean(full_view)


def test_connector_without_da_rule_per_episode():
    """Evaluation, mode="uniform": one count per episode and type, used at every composition,
    U{0..max(0, n_reset + intra_max - n_train)}; in-domain nothing is dropped."""
    from conftest import mpev2_count_caps, mpev2_intra_max

    for domain in ("in_domain", "ood1", "ood2"):
        intra = mpev2_intra_max("spread", domain)
        connector = EntityDropout(
            type_caps=CAPS,
            n_train=N_TRAIN,
            mode="uniform",
            count_caps=mpev2_count_caps("spread"),
            intra_max=intra,
            seed=2,
        )
        episodes, _ = run_envs_like_rllib(connector, n_envs=8, n_episodes=16, explore=False, domain=domain)
        seen = [set(), set()]
        for ep in episodes:
            per_episode = set()
            n_reset = None
            for _, present, visible in per_step_counts(ep):
                n_reset = present[0] if n_reset is None else n_reset
                per_episode |= set(map(tuple, present - visible))
            assert len(per_episode) == 1, (domain, per_episode)
            (w,) = per_episode
            for l in range(2):
                assert 0 <= w[l] <= max(0, n_reset[l] + intra[l] - N_TRAIN[l]), (domain, w, n_reset)
                seen[l].add(w[l])
        if domain == "in_domain":
            assert seen == [{0}, {0}]
        else:
            assert len(seen[0] | seen[1]) > 1, (domain, seen)


def test_mpev2_count_caps_pickle():
    """Connector arguments travel with checkpoints and to remote runners: the cap tables the
    contract reads from an MPEv2 env are plain (picklable) dicts."""
    import pickle

    from conftest import mpev2_count_caps

    caps = mpev2_count_caps("adversary")
    assert (
        pickle.loads(pickle.dumps(caps))
        == caps
        == [
            {1: (0, 0), 2: (0, 1), 3: (1, 1)},
            {1: (0, 0), 2: (1, 1), 3: (2, 1)},
            None,
            None,
        ]
    )
    connector = EntityDropout(type_caps=(8, 8, 3, 3), n_train=(4, 4, 3, 3), count_caps=caps)
    assert pickle.loads(pickle.dumps(connector.get_ctor_args_and_kwargs()))[1]["count_caps"] == caps


def test_transform_holds_one_episode_state():
    """EntityDropoutTransform: start_episode() re-draws; within an episode the "without DA" count
    stays, whatever the composition."""
    t = entity_dropout_obs_transform(CAPS, N_TRAIN, "uniform", intra_max=(2, 0))
    rng = np.random.default_rng(0)
    first_ent, first_mask = make_obs([(5, 5)] * 3)
    draws = set()
    for _ in range(40):
        t.start_episode()
        out = t({"entities": first_ent, "entity_mask": first_mask}, rng)
        k = tuple(int(x) for x in np.array([5, 5]) - block_counts({"m": out["entity_mask"][0]}, "m")[0])
        more_ent, more_mask = make_obs([(7, 5)] * 3)  # agents entered: the count stays
        later = t({"entities": more_ent, "entity_mask": more_mask}, rng)
        assert np.all(np.array([7, 5]) - block_counts({"m": later["entity_mask"]}, "m") == k)
        assert np.all(block_counts({"m": out["entity_mask"]}, "m") == block_counts({"m": out["entity_mask"][0]}, "m"))
        draws.add(k)
    assert {d[0] for d in draws} == {0, 1, 2, 3} and {d[1] for d in draws} == {0, 1}


def test_connector_state_is_not_checkpointed_and_restore_keeps_live_draws():
    import mpev2
    from ray.rllib.env.multi_agent_episode import MultiAgentEpisode

    connector = EntityDropout(type_caps=CAPS, n_train=N_TRAIN, mode="uniform", intra_max=(2, 0), seed=0)
    env = mpev2.MPEv2Env({"env": "spread", "domain": "ood1", "evaluation": True})
    obs, infos = env.reset(seed=3)
    episode = MultiAgentEpisode()
    episode.add_env_reset(observations=obs, infos=infos)
    connector(rl_module=None, batch={}, episodes=[episode], explore=False, shared_data={})
    before = {a: o["entity_mask"].sum() for a, o in episode.get_observations(-1).items()}
    assert connector.get_state() == {}
    connector.set_state({})  # as a restore does: the live episode keeps its draw
    for _ in range(5):
        actions = {a: 0 for a in episode.get_agents_to_act()}
        obs, rewards, terms, truncs, infos = env.step(actions)
        episode.add_env_step(
            observations=obs, actions=actions, rewards=rewards, infos=infos, terminateds=terms, truncateds=truncs
        )
        connector(rl_module=None, batch={}, episodes=[episode], explore=False, shared_data={})
        now = {a: o["entity_mask"].sum() for a, o in episode.get_observations(-1).items()}
        assert {a: now[a] for a in before} == before
