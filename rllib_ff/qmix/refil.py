"""REFIL's random entity groups (Iqbal et al., ICML 2021), framework-free (numpy).

REFIL (Randomized Entity-wise Factorization for Imagined Learning) adds an auxiliary
("imagined") objective to QMIX-Attention: per training batch, the entities of every episode are
split at random into two groups A and B; each agent's Q-value is also computed with attention
restricted to the entities of its own group (in-group) and to those of the other group
(out-group), the mixer combines those ``2N`` imagined Q-values into an imagined ``Q_tot``, and the
loss is ``(1 - lambda) * TD + lambda * imagined TD``, both against the same (non-imagined) target.

Groups (:func:`draw_groups`): per episode of the batch, ``p ~ U(0, 1)``, then every state slot
(an entity's identity for the whole episode: the contract's fixed slots, :mod:`rllib_ff.contract`)
is in group A with probability ``p``, independently; the split is fixed over the episode's steps
(the paper, and the reference code's once-per-episode draw). As in the reference code
(``ImagineEntityAttentionRNNAgent``), an entity absent at the episode's first step belongs to
neither group (:func:`slot_groups`: ``-1``): every view that compares groups treats it as in no
agent's group.

Agents observe agent-relative rows (own row first, present entities packed, FlickerFusion's kept
rows packed): :func:`match_rows` finds each observed row's state slot by its features, which are
exact copies of the slot's state row (``entities`` and ``state`` are built from the same feature
array). A present row with no match (an env whose observations are not copies of its state)
counts as in the agent's own group when the agent has one: it is never hidden from the in-group
view.

Outputs (:func:`refil_inputs`) for a replay batch (``rllib_ff.qmix.episodes`` layout):
``in_group [B, T+1, N, E]`` (row ``j`` of agent ``i``'s observation and agent ``i`` are in the same
group; False wherever either is in neither), ``agent_group [B, T+1, N]`` (agent ``i`` is in group A)
and ``group [B, E]`` int8 (:func:`slot_groups`), from which the torch learner builds the imagined
views (:func:`rllib_ff.modules.imagined_masks`: the in-group view attends the present rows with
``in_group``, the out-group view the other present rows, so the own row only in the in-group view
of an agent that has a group) and the mixer's group masks.
"""

from __future__ import annotations

import numpy as np

from rllib_ff.qmix.episodes import EpisodeCols as C

#: Batch keys :func:`refil_inputs` adds.
IN_GROUP = "refil_in_group"
AGENT_GROUP = "refil_agent_group"
GROUP = "refil_group"
#: :func:`slot_groups` values: group A, group B, neither (absent at the episode's first step).
GROUP_A, GROUP_B, NO_GROUP = 0, 1, -1
#: Odd 64-bit multipliers of the row fingerprints (fixed: the same rows always get the same keys).
_HASH_SEED = 0x5EF11
_HASH_MULTIPLIERS = np.random.default_rng(_HASH_SEED).integers(1, 2**63, 64, dtype=np.uint64) | np.uint64(1)
#: Allowed range of ``QMIXConfig.refil_lambda`` (None: REFIL off).
LAMBDA_RANGE = (0.0, 1.0)


def draw_groups(rng: np.random.Generator, n_episodes: int, n_slots: int) -> np.ndarray:
    """``[n_episodes, n_slots]`` bool, True = group A: per episode ``p ~ U(0, 1)``, per slot Bernoulli(p)."""
    p = rng.random((n_episodes, 1))
    return rng.random((n_episodes, n_slots)) < p


def _row_keys(rows: np.ndarray) -> np.ndarray:
    """``[..., F]`` float rows -> ``[...]`` uint64 fingerprints (wrapping multiply-add of the float32 bits)."""
    bits = np.ascontiguousarray(rows, dtype=np.float32).view(np.uint32).astype(np.uint64)
    mult = _HASH_MULTIPLIERS[: bits.shape[-1]] if bits.shape[-1] <= len(_HASH_MULTIPLIERS) else None
    if mult is None:
        mult = np.random.default_rng(_HASH_SEED).integers(1, 2**63, bits.shape[-1], dtype=np.uint64) | 1
    return (bits * mult).sum(-1, dtype=np.uint64)


def match_rows(rows: np.ndarray, rows_mask: np.ndarray, ref: np.ndarray, ref_mask: np.ndarray) -> np.ndarray:
    """Index of the present ``ref`` row equal to each present row, ``-1`` where none (or absent).

    ``rows [..., E, F]`` / ``rows_mask [..., E]`` and ``ref [..., E2, F]`` / ``ref_mask [..., E2]``
    with broadcastable leading axes; returns int64 ``[..., E]`` (the first match). Rows are compared
    by a 64-bit fingerprint of their float32 bit patterns (exact copies match; a false match needs
    a fingerprint collision), which is ~100x cheaper than comparing every feature of every pair.
    """
    eq = _row_keys(rows)[..., :, None] == _row_keys(ref)[..., None, :]
    eq &= (rows_mask != 0)[..., :, None] & (ref_mask != 0)[..., None, :]
    return np.where(eq.any(-1), eq.argmax(-1), -1)


def slot_groups(group_a: np.ndarray, present_at_start: np.ndarray) -> np.ndarray:
    """int8 ``[B, E]`` group of every state slot: :data:`GROUP_A` / :data:`GROUP_B` from the draw
    ``group_a [B, E]``, :data:`NO_GROUP` where the slot is absent at the episode's first step
    (``present_at_start [B, E]``, the first step's ``state_mask``), as in the reference code."""
    group = np.where(group_a, GROUP_A, GROUP_B).astype(np.int8)
    return np.where(present_at_start != 0, group, NO_GROUP).astype(np.int8)


def refil_inputs(batch: dict[str, np.ndarray], group_a: np.ndarray) -> dict[str, np.ndarray]:
    """``{IN_GROUP, AGENT_GROUP, GROUP}`` for a replay batch and its draw ``group_a [B, E]``."""
    ent = batch[C.OBS_ENTITIES]  # [B, T+1, N, E, F]
    mask = batch[C.OBS_ENTITY_MASK]
    group = slot_groups(group_a, batch[C.STATE_MASK][:, 0])
    slot = match_rows(ent, mask, batch[C.STATE][:, :, None], batch[C.STATE_MASK][:, :, None])
    bsz = ent.shape[0]
    row_group = group[np.arange(bsz)[:, None, None, None], np.maximum(slot, 0)]  # [B, T+1, N, E]
    own = np.where(slot[..., 0] >= 0, row_group[..., 0], GROUP_A)  # an unmatched own row: group A
    has_group = (own != NO_GROUP)[..., None]
    in_group = np.where(slot >= 0, row_group == own[..., None], True) & has_group
    return {IN_GROUP: in_group, AGENT_GROUP: own == GROUP_A, GROUP: group}


def combine_losses(td_loss: float, imagined_loss: float, lam: float) -> float:
    """``(1 - lam) * td_loss + lam * imagined_loss`` (REFIL's objective; works on tensors too)."""
    return (1.0 - lam) * td_loss + lam * imagined_loss
