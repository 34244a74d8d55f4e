"""Entity counts stay inside each domain's table; additions happen inside the entry window."""

from __future__ import annotations

import mpev2
import numpy as np
import pytest
from conftest import PAIRS, pair_id
from mpev2.core import EVAL_WINDOW_MARGIN
from mpev2.domains import DOMAIN_TABLE

# The paper's appendix A composition tables, written out again independently of mpev2.domains:
# (init, intra) per type.
PAPER_TABLE = {
    "two": {  # spread, tag, repel, hunt: (agent, other)
        "in_domain": {"agent": ((1, 3), (1, 1)), "other": ((1, 3), (1, 1))},
        "ood1": {"agent": ((5, 5), (1, 2)), "other": ((5, 5), (0, 0))},
        "ood2": {"agent": ((5, 5), (0, 0)), "other": ((5, 5), (1, 2))},
    },
    "guard": {
        "in_domain": {"agent": ((1, 3), (1, 1)), "target": ((1, 2), (1, 1))},
        "ood1": {"agent": ((5, 5), (1, 3)), "target": ((4, 4), (0, 0))},
        "ood2": {"agent": ((5, 5), (0, 0)), "target": ((4, 4), (1, 2))},
    },
    "adversary": {
        "in_domain": {
            "agent": ((1, 3), (1, 1)),
            "adversary": ((1, 3), (1, 1)),
            "target": ((1, 2), (1, 1)),
            "decoy": ((1, 2), (1, 1)),
        },
        "ood1": {
            "agent": ((5, 5), (1, 2)),
            "adversary": ((5, 5), (0, 0)),
            "target": ((1, 2), (1, 1)),
            "decoy": ((1, 2), (1, 1)),
        },
        "ood2": {
            "agent": ((5, 5), (0, 0)),
            "adversary": ((5, 5), (1, 2)),
            "target": ((1, 2), (1, 1)),
            "decoy": ((1, 2), (1, 1)),
        },
    },
}


def spec_row(env: str, domain: str) -> dict[str, tuple[tuple[int, int], tuple[int, int]]]:
    if env in PAPER_TABLE:
        return PAPER_TABLE[env][domain]
    other = mpev2.ENTITY_TYPES[env][1]
    row = PAPER_TABLE["two"][domain]
    return {"agent": row["agent"], other: row["other"]}


@pytest.mark.parametrize("pair", PAIRS, ids=pair_id)
def test_domain_table_matches_spec(pair):
    env, domain = pair
    dom = DOMAIN_TABLE[env][domain].validated(mpev2.ENTITY_TYPES[env])
    for t, (init, intra) in spec_row(env, domain).items():
        assert dom.init[t] == init and dom.intra[t] == intra, (env, domain, t)
        assert dom.leave[t] == (0, 0)


@pytest.mark.parametrize("evaluation", [False, True], ids=["train", "eval"])
@pytest.mark.parametrize("pair", PAIRS, ids=pair_id)
def test_counts_and_entry_windows(pair, evaluation):
    env_name, domain = pair
    env = mpev2.parallel_env(env_name, domain, evaluation=evaluation)
    types = mpev2.ENTITY_TYPES[env_name]
    row = spec_row(env_name, domain)
    t_max = env.scenario.t_max
    lo, hi = (EVAL_WINDOW_MARGIN, t_max - EVAL_WINDOW_MARGIN) if evaluation else (0, t_max)
    seen_init = {t: set() for t in types}
    seen_intra = {t: set() for t in types}
    entry_steps = []
    for seed in range(60):
        obs, infos = env.reset(seed=seed)
        init = dict(next(iter(infos.values()))["entity_counts"])
        prev = init
        prev_ids = set(obs)
        step = 0
        while env.agents:
            obs, _, _, _, infos = env.step(dict.fromkeys(env.agents, 0))
            counts = next(iter(infos.values()))["entity_counts"]
            for t in types:
                assert counts[t] >= prev[t]  # nothing leaves in the paper's domains
                if counts[t] > prev[t]:
                    entry_steps.append(step + 1)  # an entry drawn at s shows after s steps
            # A new agent appears in the observations of the step it entered at.
            new_ids = set(obs) - prev_ids
            assert len(new_ids) == counts["agent"] - prev["agent"]
            prev, prev_ids = dict(counts), set(obs)
            step += 1
        assert step == t_max
        for t in types:
            (ilo, ihi), (alo, ahi) = row[t]
            assert ilo <= init[t] <= ihi, (t, init[t])
            added = prev[t] - init[t]
            # In training an entry drawn at step 0 never happens: fewer than intra.lo is possible.
            assert (alo if evaluation else 0) <= added <= ahi, (t, added)
            seen_init[t].add(init[t])
            seen_intra[t].add(added)
    for t in types:  # the whole ranges get used, not just one value
        (ilo, ihi), (alo, ahi) = row[t]
        assert seen_init[t] == set(range(ilo, ihi + 1)), t
        assert set(range(alo, ahi + 1)) <= seen_intra[t] <= set(range(0 if evaluation else alo - 1, ahi + 1)), t
    if entry_steps:
        assert max(lo, 1) <= min(entry_steps) and max(entry_steps) < hi
        if evaluation:  # uniform over the window: both ends are reached over many entries
            assert min(entry_steps) < lo + 15 and max(entry_steps) >= hi - 15


def test_world_records_entry_step_inside_window():
    env = mpev2.parallel_env("hunt", "ood2", evaluation=True)
    steps = []
    for seed in range(100):
        env.reset(seed=seed)
        while env.agents:
            env.step(dict.fromkeys(env.agents, 0))
        w = env.sim.world
        steps.extend(w.spawn_step[w.present & (w.spawn_step >= 0)].tolist())
    assert min(steps) >= 10 and max(steps) < 190
    # Roughly uniform: the mean of U[10, 190) is 99.5.
    assert abs(np.mean(steps) - 99.5) < 10


def test_leaving_agent_terminated_once_and_never_back():
    dom = mpev2.Domain("leave", init={"agent": 3, "target": 2}, leave={"agent": 1, "target": 1})
    env = mpev2.parallel_env("spread", dom, evaluation=True)
    for seed in range(20):
        obs, _ = env.reset(seed=seed)
        gone: set[str] = set()
        n_target = []
        while env.agents:
            actions = dict.fromkeys(env.agents, 1)
            obs, rew, term, _, infos = env.step(actions)
            assert not (gone & set(obs)), "an agent came back"
            done = {a for a, d in term.items() if d}
            assert set(rew) == set(obs) and done <= set(obs)  # last observation and a reward
            gone |= done
            n_target.append(next(iter(infos.values()))["entity_counts"]["target"])
        assert len(gone) == 1
        assert n_target[0] == 2 and n_target[-1] == 1


def test_capacity_default_is_max_over_domains():
    env = mpev2.parallel_env("spread")
    assert env.capacity == {"agent": 7, "target": 7}
    env = mpev2.parallel_env("guard", max_entities={"target": 9})
    assert env.capacity == {"agent": 8, "target": 9}
    assert env.observation_space("agent_0")["entities"].shape == (17, 6)


# ---------------------------------------------------------------------------- composition weights
def test_ff_count_caps_table():
    caps = mpev2.domains.ff_count_caps("spread")
    assert caps == {"agent": {1: (0, 0), 2: (0, 1), 3: (1, 1)}, "target": {1: (0, 0), 2: (1, 1), 3: (2, 1)}}
    adv = mpev2.domains.ff_count_caps("adversary")
    assert adv["target"] is None and adv["decoy"] is None and adv["adversary"] == caps["target"]
    assert mpev2.domains.intra_max("spread", "ood1") == {"agent": 2, "target": 0}


@pytest.mark.parametrize(
    "env, weights",
    [
        ("spread", {"agent": (1.0, 2.0, 4.0), "target": (1.0, 4.0, 6.0)}),
        ("guard", {"agent": (1.0, 2.0, 4.0), "target": (1.0, 4.0)}),
        ("adversary", {"agent": (1.0, 2.0, 4.0), "adversary": (1.0, 4.0, 6.0)}),
    ],
)
def test_flicker_fusion_composition_weights(env, weights):
    dom = mpev2.parallel_env(env, composition_weights="flicker_fusion").domain
    assert dict(dom.init_weights) == weights
    assert not mpev2.parallel_env(env).domain.init_weights


def test_composition_weights_sample_reset_counts_within_sampling_error():
    """Reset compositions drawn with the weights (c_init+1)*(c_intra+1): agents 1:2:4, targets 1:4:6."""
    env = mpev2.parallel_env("spread", composition_weights="flicker_fusion")
    n = 4000
    counts = np.zeros((2, 4))
    for seed in range(n):
        env.reset(seed=seed)
        for l, c in enumerate(env.sim.world.counts):
            counts[l, c] += 1
    for l, w in enumerate(((1, 2, 4), (1, 4, 6))):
        p = np.asarray(w) / sum(w)
        se = np.sqrt(n * p * (1 - p))
        assert np.all(np.abs(counts[l, 1:] - n * p) < 4 * se), (counts[l], n * p)


def test_uniform_composition_keeps_the_rng_stream():
    """The default ("uniform") draws exactly what it drew before the option existed."""
    a, b = mpev2.parallel_env("spread"), mpev2.parallel_env("spread", composition_weights="uniform")
    for seed in range(20):
        oa, _ = a.reset(seed=seed)
        ob, _ = b.reset(seed=seed)
        assert oa.keys() == ob.keys()
        np.testing.assert_array_equal(oa["agent_0"]["state"], ob["agent_0"]["state"])


@pytest.mark.parametrize("value", ["ff", None, 1])
def test_bad_composition_weights(value):
    with pytest.raises(
        ValueError, match=r"composition_weights=.* is not allowed; allowed: \['uniform', 'flicker_fusion'\]"
    ):
        mpev2.parallel_env("spread", composition_weights=value)


def test_bad_init_weights():
    dom = mpev2.Domain("w", init={"agent": (1, 3), "target": 2}, init_weights={"agent": (1.0, 2.0)})
    with pytest.raises(ValueError, match=r"init_weights\['agent'\].*3 weights > 0"):
        mpev2.parallel_env("spread", dom)
    with pytest.raises(ValueError, match="unknown entity type"):
        mpev2.parallel_env("spread", mpev2.Domain("w", init={"agent": 1, "target": 1}, init_weights={"x": (1,)}))
