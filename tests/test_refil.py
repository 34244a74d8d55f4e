"""REFIL's pieces on tiny fixtures: the random groups and their masks, the imagined Q-values of the
agent module, the imagined mixing, the combined loss, and the config knob.

Batches follow the replay layout with the spread env's shapes (``tests/test_qmix_learner.py``'s
fixtures), with every observed row a copy of a state row (as MPEv2 builds them), so that the
learner can find each row's entity and its group.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

from typing import Any

import numpy as np
import pytest
import torch
from conftest import batch_dims
from mpev2 import Keys
from test_qmix_learner import SPANS, T, make_config, make_episode, presence

from rllib_ff.modules import QF_PREDS, QF_PREDS_IN, QF_PREDS_OUT, imagined_masks
from rllib_ff.qmix import refil
from rllib_ff.qmix.constants import AGENT_MODULE, LOSS, MIXER_MODULE, REFIL_IM_LOSS, TD_LOSS
from rllib_ff.qmix.episodes import EpisodeCols as C
from rllib_ff.qmix.qmix import QMIXConfig
from rllib_ff.qmix.replay import stack_episodes

#: QMIX-Attention: its defaults are the reference's (the flex_qmix mixer with softmax weights).
ATTENTION = {"backbone": "attention"}


@pytest.fixture(scope="module")
def dims() -> dict[str, Any]:
    return batch_dims(make_config().env_info())


def copied_episode(dims: dict[str, Any], present: np.ndarray, *, seed: int, terminated: bool = False) -> dict:
    """``make_episode`` whose observed rows are copies of its state rows: agent ``i`` sees its own slot
    first, then a random subset of the other present slots (in random order)."""
    ep = make_episode(dims, present, seed=seed, terminated=terminated)
    rng = np.random.default_rng(seed + 100)
    t1, n = present.shape
    ep[C.STATE_MASK][:, :n] = present  # agent slot k is state row k
    ep[C.STATE_MASK][:, n] = 1  # at least one target
    ent = np.zeros_like(ep[C.OBS_ENTITIES])
    mask = np.zeros_like(ep[C.OBS_ENTITY_MASK])
    for t in range(t1):
        slots = np.flatnonzero(ep[C.STATE_MASK][t])
        for i in np.flatnonzero(present[t]):
            others = rng.permutation([s for s in slots if s != i])
            rows = [i, *others[: rng.integers(len(others) + 1)]]
            ent[t, i, : len(rows)] = ep[C.STATE][t, rows]
            mask[t, i, : len(rows)] = 1
    ep[C.OBS_ENTITIES], ep[C.OBS_ENTITY_MASK] = ent, mask
    return ep


def refil_batch(dims: dict[str, Any]) -> dict[str, np.ndarray]:
    return stack_episodes(
        [
            copied_episode(dims, presence(dims, T, SPANS), seed=1, terminated=True),
            copied_episode(dims, presence(dims, T, {0: (0, T), 1: (1, T), 4: (0, 2)}), seed=2),
        ]
    )


# ---------------------------------------------------------------------------- groups and masks
def test_draw_groups_per_episode() -> None:
    groups = refil.draw_groups(np.random.default_rng(0), 2000, 14)
    assert groups.shape == (2000, 14) and groups.dtype == bool
    # p ~ U(0, 1) per episode: the share of group A varies across episodes, 1/2 on average.
    share = groups.mean(1)
    assert abs(share.mean() - 0.5) < 0.03 and share.std() > 0.2


def test_group_masks_partition_the_present_entities(dims) -> None:
    """Every present row is in exactly one of the two views. As in the reference code, the own row
    is in the in-group view and not in the out-group view of an agent that has a group; an agent
    absent at the episode's first step has none (slot 1 of the second episode enters at step 1):
    it attends nothing in its in-group view and every present row, itself included, out of group."""
    batch = refil_batch(dims)
    out = refil.refil_inputs(batch, refil.draw_groups(np.random.default_rng(3), 2, dims["E"]))
    present = torch.as_tensor(batch[C.OBS_ENTITY_MASK]) != 0
    in_mask, out_mask = imagined_masks(present, torch.as_tensor(out[refil.IN_GROUP]))
    assert torch.equal(in_mask | out_mask, present)
    assert not bool((in_mask & out_mask).any())
    has_group = torch.as_tensor(out[refil.GROUP][:, None, :, None][:, :, : present.shape[2]] >= 0)
    has_group = has_group.squeeze(-1).expand(present.shape[:3])
    agent_present = present[..., 0]
    assert torch.equal(in_mask[..., 0], agent_present & has_group)  # own row: in group ...
    assert torch.equal(out_mask[..., 0], agent_present & ~has_group)  # ... never out of group, if it has one
    late = agent_present[1, :, 1]  # the agent that entered at step 1: no group
    assert bool(late.any()) and not bool(in_mask[1, :, 1].any())
    assert torch.equal(out_mask[1, :, 1][late], present[1, :, 1][late])
    assert bool(((in_mask | out_mask) & ~present).sum() == 0)
    rest = torch.zeros_like(present)
    rest[..., 1:] = True
    assert bool((in_mask & rest).any()) and bool((out_mask & rest).any()), "fixture must fill both groups"


def test_entities_absent_at_the_first_step_belong_to_no_group(dims) -> None:
    """slot_groups: the draw's group where the slot is present at the episode's first step, -1
    elsewhere; an observed row of such an entity is out of every agent's group (seen out of group)."""
    batch = refil_batch(dims)
    group_a = refil.draw_groups(np.random.default_rng(4), 2, dims["E"])
    out = refil.refil_inputs(batch, group_a)
    start = batch[C.STATE_MASK][:, 0] != 0
    want = np.where(start, np.where(group_a, refil.GROUP_A, refil.GROUP_B), refil.NO_GROUP)
    assert np.array_equal(out[refil.GROUP], want) and (~start).any()
    slot = refil.match_rows(
        batch[C.OBS_ENTITIES], batch[C.OBS_ENTITY_MASK], batch[C.STATE][:, :, None], batch[C.STATE_MASK][:, :, None]
    )
    b = np.arange(2)[:, None, None, None]
    of_no_group = (slot >= 0) & (out[refil.GROUP][b, np.maximum(slot, 0)] == refil.NO_GROUP)
    assert of_no_group.any() and not out[refil.IN_GROUP][of_no_group].any()


def test_rows_get_the_group_of_their_state_slot(dims) -> None:
    batch = refil_batch(dims)
    group_a = refil.draw_groups(np.random.default_rng(5), 2, dims["E"])
    out = refil.refil_inputs(batch, group_a)
    slot = refil.match_rows(
        batch[C.OBS_ENTITIES], batch[C.OBS_ENTITY_MASK], batch[C.STATE][:, :, None], batch[C.STATE_MASK][:, :, None]
    )
    b, t, i = np.nonzero(batch[C.PRESENT])
    assert (slot[b, t, i, 0] == i).all()  # the own row is the agent's own slot
    group = refil.slot_groups(group_a, batch[C.STATE_MASK][:, 0])
    assert (out[refil.AGENT_GROUP][b, t, i] == (group[b, i] == refil.GROUP_A)).all()
    present = batch[C.OBS_ENTITY_MASK] != 0
    assert (slot[present] >= 0).all() and (slot[~present] == -1).all()
    for bb, tt, ii, jj in zip(*np.nonzero(present), strict=True):
        g_row, g_own = group[bb, slot[bb, tt, ii, jj]], group[bb, ii]
        assert out[refil.IN_GROUP][bb, tt, ii, jj] == (g_row == g_own != refil.NO_GROUP)


def test_unmatched_rows_count_as_in_group(dims) -> None:
    batch = refil_batch(dims)
    batch[C.OBS_ENTITIES] = batch[C.OBS_ENTITIES] + 1.0  # no row equals a state row any more
    out = refil.refil_inputs(batch, refil.draw_groups(np.random.default_rng(0), 2, dims["E"]))
    assert out[refil.IN_GROUP].all() and out[refil.AGENT_GROUP].all()


# ---------------------------------------------------------------------------- agent module
def imagined_q(module: Any, obs: dict[str, torch.Tensor], in_group: torch.Tensor) -> dict[str, torch.Tensor]:
    with torch.no_grad():
        return module.compute_q_values_imagined_packed(obs, [obs[Keys.ENTITIES].shape[0]], in_group)


def test_imagined_q_respects_the_masks(dims) -> None:
    torch.manual_seed(0)
    module = make_config(**ATTENTION, refil_lambda=0.5).build_learner().module[AGENT_MODULE]
    g = torch.Generator().manual_seed(1)
    m, e, f = 6, dims["E"], dims["F"]
    mask = torch.ones(m, e, dtype=torch.int8)
    mask[:, -3:] = 0
    obs = {
        Keys.ENTITIES: torch.randn(m, e, f, generator=g) * mask.unsqueeze(-1),
        Keys.ENTITY_MASK: mask,
        Keys.ENTITY_LAST_ACTION: torch.randint(-1, dims["A"], (m, e), generator=g).to(torch.int8),
        Keys.LAST_ACTION: torch.eye(dims["A"])[torch.randint(0, dims["A"], (m,), generator=g)],
    }
    in_group = torch.ones(m, e, dtype=torch.bool)
    in_group[:, 2] = in_group[:, 5] = False  # rows 2 and 5 are in the other group
    in_group[-1] = False  # the last agent-step's agent has no group
    module.record_attention(True)
    base = imagined_q(module, obs, in_group)
    # Attention weights of the stacked views [3M, heads, E]: the own row gets weight in the in-group
    # view of an agent with a group and never in its out-group view; an agent of no group attends
    # nothing in group and every present row (itself included) out of group.
    w = module.attention_weights()
    w_in, w_out = w[m : 2 * m].sum(1), w[2 * m :].sum(1)  # [M, E], summed over heads
    assert (w_in[:-1, 0] > 0).all() and (w_out[:-1, 0] == 0).all()
    assert (w_out[:-1, 2] > 0).all() and (w_in[:-1, 2] == 0).all()
    assert (w_in[-1] == 0).all() and (w_out[-1][mask[-1] != 0] > 0).all()
    module.record_attention(False)
    full = module.compute_q_values_packed(obs, [m])[QF_PREDS].detach()
    torch.testing.assert_close(base[QF_PREDS], full, rtol=1e-6, atol=1e-6)  # the full view is the plain Q

    def changed(row: int) -> dict[str, torch.Tensor]:
        ent = obs[Keys.ENTITIES].clone()
        ent[:, row] += 3.0
        return imagined_q(module, {**obs, Keys.ENTITIES: ent}, in_group)

    out_changed, in_changed = changed(5), changed(3)
    assert torch.equal(out_changed[QF_PREDS_IN], base[QF_PREDS_IN])  # an out-of-group entity: in-group Q as is
    assert not torch.allclose(out_changed[QF_PREDS_OUT], base[QF_PREDS_OUT])
    # An in-group entity: out-group Q as is (but for the agent of no group, which sees it out of group).
    assert torch.equal(in_changed[QF_PREDS_OUT][:-1], base[QF_PREDS_OUT][:-1])
    assert not torch.allclose(in_changed[QF_PREDS_OUT][-1], base[QF_PREDS_OUT][-1])
    assert not torch.allclose(in_changed[QF_PREDS_IN], base[QF_PREDS_IN])


def test_imagined_q_needs_attention(dims) -> None:
    module = make_config().build_learner().module[AGENT_MODULE]
    with pytest.raises(ValueError, match="attention"):
        module.compute_q_values_imagined_packed({}, [1], torch.ones(1, dims["E"], dtype=torch.bool))


# ---------------------------------------------------------------------------- mixer
def test_imagined_mixing_reads_each_group_state(dims) -> None:
    """Agent ``i``'s in-group weight comes from its own group's state, its out-group weight from the
    other group's: with every agent in group A and out-group Qs of 0 (abs weights), group B's state
    cannot matter; an agent in group B makes it matter; relabelling the groups changes nothing."""
    torch.manual_seed(0)
    mixer = make_config(mixer="qmix", hypernet_activation="abs").build_learner().module[MIXER_MODULE]
    g = torch.Generator().manual_seed(2)
    n, s = 3, mixer.mixer.state_dim
    q_in, q_out = torch.randn(4, n, generator=g), torch.zeros(4, n)
    state, state_a, state_b = (torch.randn(4, s, generator=g) for _ in range(3))
    mask = torch.ones(4, n, dtype=torch.bool)

    def mix(states: tuple[torch.Tensor, torch.Tensor], agent_group: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return mixer.mix_imagined(q_in, q_out, state, mask, group_states=states, agent_group=agent_group)

    all_a = torch.ones(4, n, dtype=torch.bool)
    torch.testing.assert_close(mix((state_a, state_b), all_a), mix((state_a, state_b + 1.0), all_a))
    split = torch.tensor([True, True, False]).expand(4, n)
    assert not torch.allclose(mix((state_a, state_b), split), mix((state_a, state_b + 1.0), split))
    torch.testing.assert_close(mix((state_a, state_b), split), mix((state_b, state_a), ~split))


def test_flex_imagined_mixing_attends_each_group(dims) -> None:
    """The attention mixer's imagined w1 (the reference's imagine path): agent ``i``'s in-group row
    attends only its own group's entities, its out-group row only the other group's; an entity of
    neither group (absent at the episode's first step) changes neither row, while it still changes
    the full-state b1 (every present row). With ``mixer_entities="all"``: under the default
    ``"agents"`` (the reference's) no non-agent row reaches the mixer at all
    (tests/test_mixer_entities.py)."""
    from rllib_ff.modules import MixerState

    torch.manual_seed(0)
    mixer = make_config(**ATTENTION, mixer_entities="all").build_learner().module[MIXER_MODULE]
    assert mixer.kind == "flex_qmix"
    n_agents = mixer.mixer.n_agents
    e, d = dims["E"], dims["F"] + dims["A"]
    n = 3
    group = torch.full((1, e), -1, dtype=torch.int8)
    group[0, :n] = torch.tensor([0, 0, 1])  # agents 0, 1 in A, agent 2 in B
    other = n_agents  # the first non-agent slot: group A; the next: B; the one after: none
    group[0, other], group[0, other + 1] = 0, 1
    masks = mixer.imagined_groups(group, torch.ones(1, 1, n, dtype=torch.bool), None, None, n)["group_masks"]
    r = n + e - n_agents
    g = torch.Generator().manual_seed(3)
    rows = torch.randn(1, 1, r, d, generator=g)
    mask = torch.zeros(1, 1, r, dtype=torch.bool)
    mask[..., : n + 3] = True

    def weights(row: int) -> tuple[torch.Tensor, torch.Tensor]:
        changed = rows.clone()
        changed[..., row, :] += 2.0
        w1, b1, _, _ = mixer.mixer.mixing_weights(MixerState(changed, mask), n, group_masks=masks)
        return w1[0, 0], b1[0, 0]

    base_w1, base_b1 = weights(r - 1)  # an absent row: no change at all
    w_a, _ = weights(n)  # an entity of group A
    w_none, b_none = weights(n + 2)  # an entity of no group
    in_rows, out_rows = slice(0, n), slice(n, 2 * n)
    assert not torch.allclose(w_a[in_rows][:2], base_w1[in_rows][:2])  # A's agents see it in group
    torch.testing.assert_close(w_a[in_rows][2], base_w1[in_rows][2])  # B's agent: not in group ...
    assert not torch.allclose(w_a[out_rows][2], base_w1[out_rows][2])  # ... but out of group
    torch.testing.assert_close(w_a[out_rows][:2], base_w1[out_rows][:2])
    torch.testing.assert_close(w_none, base_w1)  # neither group: in no w1 row
    assert not torch.allclose(b_none, base_b1)  # the full-state hypernetworks still see it


# ---------------------------------------------------------------------------- loss
def loss_and_grads(learner: Any, batch: dict[str, np.ndarray]) -> tuple[dict[str, float], dict[str, torch.Tensor]]:
    loss, stats = learner._loss(learner.prepare_batch(batch))
    params = {
        f"{mid}.{k}": p
        for mid in (AGENT_MODULE, MIXER_MODULE)
        for k, p in learner.module[mid].named_parameters()
        if p.requires_grad  # not the frozen target copies
    }
    grads = torch.autograd.grad(loss, list(params.values()), allow_unused=True)
    return stats, {k: g for k, g in zip(params, grads, strict=True) if g is not None}


def test_lambda_zero_equals_qmix_attention(dims) -> None:
    batch = refil_batch(dims)
    torch.manual_seed(0)
    plain = make_config(**ATTENTION).build_learner()
    torch.manual_seed(0)
    refil_learner = make_config(**ATTENTION, refil_lambda=0.0).build_learner()
    for mid in (AGENT_MODULE, MIXER_MODULE):
        refil_learner.module[mid].load_state_dict(plain.module[mid].state_dict())
    stats, grads = loss_and_grads(plain, batch)
    r_stats, r_grads = loss_and_grads(refil_learner, batch)
    assert r_stats[REFIL_IM_LOSS] > 0.0  # the imagined loss is computed, and weighted 0
    assert r_stats[LOSS] == pytest.approx(stats[LOSS], rel=1e-6, abs=1e-6)
    assert r_stats[TD_LOSS] == pytest.approx(stats[TD_LOSS], rel=1e-6, abs=1e-6)
    assert grads.keys() == r_grads.keys()
    for k in grads:
        torch.testing.assert_close(r_grads[k], grads[k], rtol=1e-5, atol=1e-6)


def test_loss_combines_td_and_imagined_td(dims) -> None:
    torch.manual_seed(0)
    learner = make_config(**ATTENTION, refil_lambda=0.5).build_learner()
    stats, _ = loss_and_grads(learner, refil_batch(dims))
    assert stats[LOSS] == pytest.approx(0.5 * stats[TD_LOSS] + 0.5 * stats[REFIL_IM_LOSS], rel=1e-6)
    assert stats[REFIL_IM_LOSS] != pytest.approx(stats[TD_LOSS])
    assert refil.combine_losses(2.0, 4.0, 0.25) == pytest.approx(2.5)


def test_new_groups_every_batch(dims) -> None:
    learner = make_config(**ATTENTION, refil_lambda=0.5).build_learner()
    batch = refil_batch(dims)
    first, second = (learner.with_refil_groups(batch)[refil.GROUP] for _ in range(2))
    assert not np.array_equal(first, second)
    assert learner.with_refil_groups(batch) is not batch
    off = make_config(**ATTENTION).build_learner()
    assert off.prepare_batch(batch) is batch  # REFIL off: QMIX's learner adds nothing
    # REFIL's learner is its own class over QMIX's, chosen by the config.
    from rllib_ff.qmix.torch.qmix_torch_learner import QMIXTorchLearner
    from rllib_ff.qmix.torch.refil_torch_learner import REFILTorchLearner

    assert type(learner) is REFILTorchLearner and isinstance(learner, QMIXTorchLearner)
    assert type(off) is QMIXTorchLearner


# ---------------------------------------------------------------------------- config
@pytest.mark.parametrize(
    ("training", "words"),
    [
        ({"refil_lambda": 1.5}, ["refil_lambda", "1.5", "None", "[0.0, 1.0]"]),
        ({"refil_lambda": "half"}, ["refil_lambda", "'half'"]),
        ({"refil_lambda": True}, ["refil_lambda"]),
        ({"refil_lambda": 0.5, "backbone": "mlp"}, ["refil_lambda", "backbone='attention'", "'mlp'"]),
    ],
)
def test_bad_refil_lambda(training: dict[str, Any], words: list[str]) -> None:
    cfg = QMIXConfig().environment("mpev2/spread").training(**training)
    with pytest.raises(ValueError) as err:
        cfg.validate()
    for w in words:
        assert w in str(err.value)
