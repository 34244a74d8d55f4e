"""The shared QMIX agent network as an RLlib (new API stack) ``TorchRLModule``.

One :class:`QMIXAgentModule` is shared by all agents (parameter sharing). It reads the
entity-observation dict of the env <-> algorithm contract (``rllib_ff.contract``: ``entities`` ``(E, F)``
rows grouped in fixed blocks of ``type_caps[l]`` rows per entity type, present entities first,
the agent's own row first, zero padding rows; ``entity_mask``; ``last_action``; the attention
backbone also ``entity_last_action``) and outputs one
Q-value per discrete action, through a GRU cell that carries the agent's memory.

``model_config`` keys
---------------------
- ``backbone``: ``"mlp"`` (default) or ``"attention"``.
- ``rnn_input_dim``: int > 0, width of the fc layer in front of the GRU (default 64).
- ``rnn_hidden_dim``: int > 0, width of the GRU state (default 64).
- ``attn_embed_dim``: int > 0, token and attention width (``"attention"`` only, default 128).
- ``hidden_dim``: legacy (checkpoints made before the widths were separate): when none of the
  three widths above is given, all three take this value.
- ``type_caps``: list[int], required: the number of rows of every entity-type block of
  ``entities`` (in type order); must sum to ``E``.
- ``mlp_rows``: list[int], one per type (``"mlp"``): the MLP reads the first ``mlp_rows[l]`` rows
  of block ``l`` (``0 <= mlp_rows[l] <= type_caps[l]``, ``mlp_rows[0] >= 1`` since the agent's own
  row is row 0). FlickerFusion gives ``n_train`` (its packed kept rows, the in-domain size); plain
  QMIX gives ``type_caps`` (every capacity slot, zero rows where absent). Default: ``n_train``.
- ``n_train``: list[int], one per type: the in-domain maximum per type, ``1 <= n_train[l] <=
  type_caps[l]`` (required for ``"mlp"`` when ``mlp_rows`` is not given). Ignored by ``"attention"``.
- ``flicker_fusion``: FlickerFusion's spec (``rllib_ff.flicker_fusion.FlickerFusionSpec.to_dict()``)
  or None. The network ignores it; it is stored here so that the checkpoint of the module says
  which dropout its inputs went through (evaluation rebuilds it from here).
- ``n_heads``: int > 0, attention heads (``"attention"`` only, default 4); ``attn_embed_dim`` must
  be divisible by it.
- ``relative_features``: removed (the old attention encoder's); a nonzero value is refused.

Unknown keys (e.g. RLlib's ``DefaultModelConfig`` fields merged in by an algorithm config)
are ignored.

Networks
--------
- ``mlp``: ``x = concat(first mlp_rows[l] rows of every block l (rows with entity_mask == 0
  zeroed), flattened, last_action) -> Linear(rnn_input_dim) -> ReLU -> GRUCell(rnn_hidden_dim) ->
  Linear(A)``.
- ``attention`` (the reference code's ``EntityAttentionRNNAgent``, ``flickerfusion305/FlickerFusion``
  ``src/modules/agents/entity_rnn_agent.py`` with ``src/modules/layers/attention.py``): per row,
  ``token = ReLU(fc1(row ++ one_hot(entity_last_action)))`` (``fc1: Linear(F + A, attn_embed_dim)``;
  an agent row carries that agent's previous action, every other row zeros, so an agent sees its
  teammates' last actions); one multi-head attention layer (``n_heads``) in which the own row's
  token (row 0) is the only query: ``[q; k; v] = in_trans(token)`` (one bias-free Linear to
  ``3 attn_embed_dim``), per head ``softmax(q . k / sqrt(d))`` over the attended rows (rows with
  ``entity_mask == 0`` get no weight; row 0 always counts), ``out_trans`` (Linear with bias) of the
  heads' weighted values; then ``ReLU(fc2(attention output)) -> GRUCell(rnn_hidden_dim) ->
  Linear(A)`` (``fc2: Linear(attn_embed_dim, rnn_input_dim)``; ``last_action`` is not read: the own
  row carries it). No parameter depends on ``E``, so one module runs with any number of entities.
  Computed so that, per row, only the token is evaluated and only for the rows the agent-step
  attends: the key projection is folded into the query, the value projection applied after the
  weighted sum of tokens, and (for learner batches) ``out_trans`` folded into ``fc2`` (exact up to
  float rounding; see ``_AttentionEncoder._own_query_attention``); and the rows' tokens are made,
  used and dropped, never stored: the backward makes them again (on a 2-core CPU the update is
  bound by memory traffic, not arithmetic). That per-row part runs in a native C++ kernel
  (``csrc/attend_rows.cpp``, compiled on first use by :mod:`rllib_ff.modules.native`) on each
  agent-step's attended rows, one agent-step at a time (``_AttendRaggedRows``). Without the kernel
  (no compiler, ``RLLIB_FF_NATIVE=0``, a GPU, or widths it is not compiled for: ``attn_embed_dim``
  not 16, 32, 64, 128 or 256) the same values and gradients come from torch ops: learner batches
  are sorted by their agent-steps' number of attended rows, so that every block of
  ``_AttendHiddenRows`` holds agent-steps of one count and no ignored row (``_attend_layout``),
  and acting batches are one masked block.

Batches
-------
- ``compute_q_values(batch)`` / ``forward_train`` / ``forward_target``: ``batch[Columns.OBS]``
  is a dict of tensors ``[B, T, ...]``; ``batch[Columns.STATE_IN] = {HIDDEN_STATE: [B, H]}``
  (``H = rnn_hidden_dim``; optional: missing means the initial state); optional ``batch[RESETS]`` ``[B, T]`` bool:
  where True the hidden state is re-initialised to the initial state *before* step ``t``
  (a newly appearing agent starts fresh). Returns ``{QF_PREDS: [B, T, A],
  Columns.STATE_OUT: {HIDDEN_STATE: [B, H]}}``. The per-row encoding runs batched over all
  ``T``; only the GRU is unrolled step by step.
- ``compute_q_values_packed(obs, batch_sizes, target=...)`` (the learner): sequences that all
  start from the initial (zero) state, in ``torch.nn.utils.rnn.PackedSequence`` order (no time
  axis: obs entries ``[M, ...]``; first step 0 of every sequence, longest first, then step 1 of
  the ``batch_sizes[1]`` sequences still running, ...). Returns ``QF_PREDS [M, A]``. Nothing is
  computed for steps outside a sequence, and at step ``t`` the GRU runs on the ``batch_sizes[t]``
  sequences that last that long, so a learner that packs only the steps agents are present
  skips the absent ones (a third of the GRU work in in-domain MPEv2 batches). With autograd
  recording (the learner's live pass) the GRU cell is stepped by
  :func:`rllib_ff.modules.packed_gru.packed_gru`, whose hand-written backward does a fraction of
  autograd's per-step ops; the target pass (no gradient) steps the cell itself.
- ``compute_q_values_packed_with_target(obs, batch_sizes)`` (the learner): the live and the target
  network's Q-values of the same packed sequences, ``{QF_PREDS, QF_TARGET_PREDS}``, each ``[M, A]``
  (the target's without gradient); the two GRU cells step side by side in one unroll.
- ``compute_q_values_imagined_packed(obs, batch_sizes, in_group)`` (REFIL's learner, attention
  only): packed like the above, plus ``in_group [M, E]`` bool (the row's entity and the agent are in
  the same one of the two random groups). Returns ``{QF_PREDS, QF_PREDS_IN, QF_PREDS_OUT}``, each
  ``[M, A]``: the full view and the two imagined views, which are the same network with the
  attended rows narrowed by :func:`imagined_masks` (in-group: the present rows with ``in_group``,
  the own row among them when the agent has a group; out-group: the other present rows, never the
  own row of an agent with a group). The own token stays the query in every view; a view that
  attends no row gives the attention output ``out_trans``'s bias (the reference's all-masked
  softmax turned to 0). The three run as one stacked batch through the encoder and side by side
  through the GRU, each from the initial state.
- ``forward_inference`` / ``forward_exploration`` (env runners): obs ``[B, 1, ...]`` and
  ``STATE_IN`` ``{HIDDEN_STATE: [B, H]}``; returns ``{Columns.ACTIONS: [B, 1] int64,
  Columns.STATE_OUT: {HIDDEN_STATE: [B, H]}}``. The actions keep the time axis because RLlib's
  default module-to-env piece ``RemoveSingleTsTimeRankFromBatch`` squeezes axis 0 of every
  per-agent item of a stateful module (all columns except ``STATE_OUT``). Obs without a time
  axis (``[B, ...]``: QMIX's env runners, which skip RLlib's ``AddTimeDimToBatchAndZeroPad``)
  give actions ``[B]``.

Attention weights (analysis, attention only): after ``record_attention(True)`` every forward pass
keeps its weights, read with ``attention_weights()``: ``[*lead, n_heads, E]`` (``lead`` = the
batch axes of ``entities``), each head summing to 1 over the attended rows, exactly 0 on the
others. They are the weights of the pass that computed the Q-values (no second code path);
``record_attention(False)`` stops and forgets them.

Exploration is epsilon-greedy with ``self.epsilon``, a plain float attribute (not a buffer,
so RLlib's weight sync never overwrites it); set it from the algorithm's schedule.

Target networks (``TargetNetworkAPI``) are created by ``make_target_networks()``, which the
owning Learner calls after building its optimizers (as RLlib's ``DQNLearner.build`` does), so
the frozen copies are never given to an optimizer. They are excluded from inference-only
modules and from ``get_state(inference_only=True)`` (``InferenceOnlyAPI``).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from typing import Any, NamedTuple

import gymnasium as gym
import torch
from ray.rllib.algorithms.dqn.dqn_learner import QF_PREDS
from ray.rllib.core.columns import Columns
from ray.rllib.core.learner.utils import make_target_network
from ray.rllib.core.rl_module.apis import InferenceOnlyAPI, QNetAPI, TargetNetworkAPI
from ray.rllib.core.rl_module.torch import TorchRLModule
from ray.rllib.utils.annotations import override
from ray.rllib.utils.typing import NetworkType
from torch import nn

import rllib_ff.modules.native as native
from rllib_ff.contract import Keys, check_n_train
from rllib_ff.modules.packed_gru import packed_gru, packed_gru_with_frozen

__all__ = [
    "BACKBONES",
    "HIDDEN_STATE",
    "QF_PREDS",
    "QF_PREDS_IN",
    "QF_PREDS_OUT",
    "QF_TARGET_PREDS",
    "RESETS",
    "QMIXAgentModule",
    "attend_queries",
    "imagined_masks",
]

#: Key of the GRU hidden state in ``STATE_IN`` / ``STATE_OUT`` / ``get_initial_state()``.
HIDDEN_STATE = "h"
#: Optional batch key ``[B, T]`` bool: re-initialise the hidden state before step ``t``.
RESETS = "resets"
#: Key of :meth:`QMIXAgentModule.compute_q_values_packed_with_target`: the target network's Q-values.
QF_TARGET_PREDS = "qf_target_preds"
#: Keys of :meth:`QMIXAgentModule.compute_q_values_imagined_packed`: REFIL's in-group / out-group Q-values.
QF_PREDS_IN = "qf_preds_in_group"
QF_PREDS_OUT = "qf_preds_out_group"
#: Internal obs key of the attention encoder: the rows each agent-step attends (REFIL's imagined views).
ATTEND = "_attend"
#: Allowed ``model_config["backbone"]`` values.
BACKBONES = ("mlp", "attention")

#: A ``model_config`` key of the old attention encoder; refused when set (see ``setup``).
REMOVED_RELATIVE_FEATURES = "relative_features"

_DEFAULT_RNN_DIM = 64
_DEFAULT_ATTN_EMBED_DIM = 128
_DEFAULT_N_HEADS = 4


def _int_list(cfg: Mapping[str, Any], key: str, *, length: int | None = None) -> list[int]:
    value = cfg.get(key)
    if value is None:
        raise ValueError(f"model_config[{key!r}] is required: a list of ints, one per entity type")
    try:
        out = [int(v) for v in value]
    except TypeError as e:
        raise ValueError(f"model_config[{key!r}] must be a list of ints, got {value!r}") from e
    if any(o != v for o, v in zip(out, value, strict=True)):
        raise ValueError(f"model_config[{key!r}] must be a list of ints, got {value!r}")
    if not out:
        raise ValueError(f"model_config[{key!r}] must not be empty")
    if length is not None and len(out) != length:
        raise ValueError(f"model_config[{key!r}] must have one entry per entity type ({length}), got {value!r}")
    return out


def _positive_int(cfg: Mapping[str, Any], key: str, default: int) -> int:
    value = cfg.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ValueError(f"model_config[{key!r}] must be an int > 0, got {value!r}")
    return value


def imagined_masks(entity_mask: torch.Tensor, in_group: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """REFIL's two imagined views of ``entity_mask [.., E]``: ``(in-group, out-group)`` bool masks of
    the rows each view attends.

    ``in_group [.., E]`` bool: the row's entity and the agent both belong to the same one of the two
    random groups (:func:`rllib_ff.qmix.refil.refil_inputs`; an entity absent at the episode's first
    step belongs to neither). The in-group view attends the present rows with ``in_group``, the
    out-group view every other present row; so, as in the reference code
    (``ImagineEntityAttentionRNNAgent``), the own row is in the in-group view and not in the
    out-group view, an entity of neither group is seen only out of group, and an agent of neither
    group attends nothing in its in-group view and every present row (itself included) in its
    out-group view.
    """
    present = entity_mask != 0
    in_group = in_group.bool()
    return present & in_group, present & ~in_group


class _MLPEncoder(nn.Module):
    """Flattened first-``n_train`` rows per block ++ last action -> Linear -> ReLU."""

    def __init__(self, rows: Sequence[int], n_features: int, n_actions: int, out_dim: int) -> None:
        super().__init__()
        # Non-persistent: an index, not a weight (never synced, never checkpointed).
        self.register_buffer("rows", torch.as_tensor(list(rows), dtype=torch.long), persistent=False)
        self.fc = nn.Linear(len(rows) * n_features + n_actions, out_dim)

    @staticmethod
    def inputs(obs: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, ...]:
        """``(entities, mask, last_action)`` of an obs dict, as :meth:`forward` takes them."""
        return obs[Keys.ENTITIES].float(), obs[Keys.ENTITY_MASK] != 0, obs[Keys.LAST_ACTION].float()

    def forward(self, entities: torch.Tensor, mask: torch.Tensor, last_action: torch.Tensor) -> torch.Tensor:
        return self.encode(self.prepare(entities, mask, last_action))

    def prepare(self, entities: torch.Tensor, mask: torch.Tensor, last_action: torch.Tensor) -> torch.Tensor:
        """The weight-free part: the Linear's input (the same for the live and the target network)."""
        rows = entities.index_select(-2, self.rows) * mask.index_select(-1, self.rows).unsqueeze(-1)
        return torch.cat([rows.flatten(-2), last_action], dim=-1)

    def encode(self, prepared: torch.Tensor) -> torch.Tensor:
        """The weighted part, on :meth:`prepare`'s output."""
        return torch.relu(self.fc(prepared))


#: Hidden-layer rows per block of :class:`_AttendHiddenRows` (x 128 wide: 1 MiB of float32 hidden
#: layers per block, which stay in cache between the ops that read them).
ATTEND_ROWS = 2048
#: Batches of at most this many agent-steps are attended in one block with a mask, and their query
#: and fc layers are applied one by one instead of folded (acting: a few agents per step, where
#: sorting them into equal-count blocks, or folding weights, would cost more than it saves).
ATTEND_MASKED_MAX = 256


def _inverse(order: torch.Tensor) -> torch.Tensor:
    """The inverse of the permutation ``order``."""
    return torch.empty_like(order).scatter_(0, order, torch.arange(len(order), device=order.device))


def _block_spans(rows: torch.Tensor, blocks: Sequence[tuple[int, int]]) -> Iterator[tuple[int, int, torch.Tensor]]:
    """``(first agent-step, n, rows [n, c, F])`` of every block ``(n, c)`` of packed ``rows [P, F]``."""
    lo = p = 0
    for n, c in blocks:
        yield lo, n, rows[p : p + n * c].view(n, c, rows.shape[-1])
        lo, p = lo + n, p + n * c


def _softmax_last(scores: torch.Tensor) -> torch.Tensor:
    """``torch.softmax(scores, -1)`` in place, for a short last axis (the rows of one agent-step),
    where torch's kernel is slower than these vectorised ops; all 0 where every score is -inf
    (an agent-step that attends no row, as the reference code's NaN-to-0), and for an empty axis."""
    if not scores.shape[-1]:
        return scores
    high = scores.amax(-1, keepdim=True).clamp_(min=torch.finfo(scores.dtype).min)
    scores = scores.sub_(high).exp_()
    return scores.div_(scores.sum(-1, keepdim=True).clamp_(min=torch.finfo(scores.dtype).tiny))


class _AttendHiddenRows(torch.autograd.Function):
    """Single-query attention over the rows' token hidden layers with folded key and value
    projections, blockwise, storing nothing row-sized or hidden-wide:

    ``hidden = relu(rows @ w_first)``, ``u = q W_k2`` (per head), ``weights = softmax(u .
    hidden^T)`` over the agent-step's rows, ``values = (weights @ hidden) W_v2^T`` (per head).

    ``rows [P, F]`` are the attended rows of all agent-steps, packed: block after block, each block
    ``(n, c)`` holding ``n`` agent-steps of ``c`` rows each (``n * c`` rows, agent-step after
    agent-step; ``M`` = the blocks' ``n`` summed); ``w_first [F, K]``; ``q [M, heads, d]`` the
    agent-steps' queries in the same order; ``w_k2, w_v2 [heads, d, K]`` (the score scale folded
    into ``w_k2``); ``ignore [M, c]`` bool (one block only) marks rows that get no weight, None when
    every row counts. Returns ``(values [M, heads, d], weights)``: with ``keep_weights``
    ``weights [P, heads]``, each packed row's weight per head (for analysis: not differentiable),
    else empty.

    The same values and gradients as autograd through the plain ops. Each block's ``[n, c, K]``
    hidden layers and ``[n, heads, K]`` folded queries and contexts are made, used and dropped while
    in cache (blocks of about :data:`ATTEND_ROWS` rows), and the backward makes them again (small
    GEMMs) instead of reading stored ones back from memory: on a 2-core CPU the update is bound by
    memory traffic over those tensors, not by arithmetic. The backward pairs its products so that
    each runs once per block: ``[d_context | u]`` from ``[d_values | q]`` and ``[W_v2 | W_k2]``,
    ``[context | d_u]`` from ``[weights | d_scores]`` and the hidden layers, the hidden layers'
    gradient from both pairs, and ``[d_W_v2 | d_W_k2]`` from the first pair's inputs and the second.
    """

    @staticmethod
    def forward(
        ctx: Any,
        rows: torch.Tensor,
        w_first: torch.Tensor,
        q: torch.Tensor,
        w_k2: torch.Tensor,
        w_v2: torch.Tensor,
        blocks: Sequence[tuple[int, int]],
        ignore: torch.Tensor | None,
        keep_weights: bool,
    ) -> Any:
        q_heads = q.transpose(0, 1)  # [heads, M, d]: per-head products are plain batched GEMMs
        w_v2_t = w_v2.transpose(1, 2)
        values, weights = [], []
        for lo, n, r in _block_spans(rows, blocks):
            hidden = (r @ w_first).relu_()
            u = torch.bmm(q_heads[:, lo : lo + n], w_k2).transpose(0, 1)  # [n, heads, K]
            scores = torch.bmm(u, hidden.transpose(1, 2))
            if ignore is not None:
                scores.masked_fill_(ignore[:, None, :], float("-inf"))
            weights.append(_softmax_last(scores))
            context = torch.bmm(weights[-1], hidden).transpose(0, 1)  # [heads, n, K]
            values.append(torch.bmm(context, w_v2_t).transpose(0, 1))
        values = torch.cat(values) if values else q.new_zeros(q.shape[0], *w_v2.shape[:2])
        ctx.save_for_backward(rows, w_first, q, w_k2, w_v2)
        ctx.blocks, ctx.weights = blocks, weights
        if keep_weights and weights:
            flat = torch.cat([w.transpose(1, 2).reshape(-1, w.shape[1]) for w in weights])
        else:
            flat = q.new_zeros(0)
        ctx.mark_non_differentiable(flat)
        return values, flat

    @staticmethod
    def backward(ctx: Any, d_values: torch.Tensor, _d_weights: Any) -> Any:
        rows, w_first, q, w_k2, w_v2 = ctx.saved_tensors
        need_rows, need_first, need_q, need_k2, need_v2 = ctx.needs_input_grad[:5]
        heads = w_v2.shape[0]
        pair_in = torch.cat([d_values.transpose(0, 1), q.transpose(0, 1)])  # [2 heads, M, d]
        w_vk = torch.cat([w_v2, w_k2])  # [2 heads, d, K]
        w_k2_t = w_k2.transpose(1, 2)
        d_rows: list[torch.Tensor] = []
        d_q: list[torch.Tensor] = []
        d_w = torch.zeros_like(w_first) if need_first else None
        d_vk = torch.zeros_like(w_vk) if need_k2 or need_v2 else None
        for (lo, n, r), w in zip(_block_spans(rows, ctx.blocks), ctx.weights, strict=True):
            x = pair_in[:, lo : lo + n]
            hidden = (r @ w_first).relu_()
            d_context_u = torch.bmm(x, w_vk).transpose(0, 1)  # [n, 2 heads, K]: d_context | u
            d_weights = torch.bmm(d_context_u[:, :heads], hidden.transpose(1, 2))
            d_scores = w * (d_weights - (d_weights * w).sum(-1, keepdim=True))  # softmax backward
            w_d_scores = torch.cat([w, d_scores], 1)  # [n, 2 heads, c]
            if d_vk is not None or need_q:
                context_d_u = torch.bmm(w_d_scores, hidden)  # [n, 2 heads, K]: context | d_u
                if d_vk is not None:
                    d_vk.baddbmm_(x.transpose(1, 2), context_d_u.transpose(0, 1))
                if need_q:
                    d_q.append(torch.bmm(context_d_u[:, heads:].transpose(0, 1), w_k2_t).transpose(0, 1))
            if not (need_rows or need_first):
                continue
            # Both uses of the hidden layers (scores and context) in one product, then relu's
            # backward (threshold_backward: much faster than a masked_fill with a bool mask).
            d_hidden = torch.bmm(w_d_scores.transpose(1, 2), d_context_u)
            d_hidden = torch.ops.aten.threshold_backward(d_hidden, hidden, 0.0).reshape(-1, hidden.shape[-1])
            if d_w is not None:
                d_w.addmm_(r.reshape(-1, r.shape[-1]).T, d_hidden)
            if need_rows:
                d_rows.append(d_hidden @ w_first.T)
        return (
            (torch.cat(d_rows) if d_rows else torch.zeros_like(rows)) if need_rows else None,
            d_w,
            (torch.cat(d_q) if d_q else torch.zeros_like(q)) if need_q else None,
            d_vk[heads:] if need_k2 else None,
            d_vk[:heads] if need_v2 else None,
            None,
            None,
            None,
        )


#: Widths (in vectors of 64 bytes) the native kernel is compiled for; see :func:`_native_kernel`.
NATIVE_WIDTHS = (1, 2, 4, 8, 16)


def _native_kernel(embed_dim: int, dtype: torch.dtype, device: torch.device) -> Any | None:
    """The native attention kernel (:mod:`rllib_ff.modules.native`) if it is on, built, and compiled
    for this width, dtype and device (the CPU; float32: ``embed_dim`` in 16, 32, 64, 128, 256;
    float64: half those), else None (the pure-torch path, e.g. on a GPU learner)."""
    if device.type != "cpu" or dtype not in (torch.float32, torch.float64):
        return None
    lanes = 64 // torch.empty((), dtype=dtype).element_size()
    if embed_dim % lanes or embed_dim // lanes not in NATIVE_WIDTHS:
        return None
    return native.attend_rows()


class _AttendRaggedRows(torch.autograd.Function):
    """:class:`_AttendHiddenRows`' single-query attention over hidden layers, in the native kernel
    (``rllib_ff/modules/csrc/attend_rows.cpp``), on ragged groups: agent-step ``i`` owns the packed
    rows ``start[i] : start[i + 1]`` of ``rows [P, F]`` (``start [M + 1]`` int64, non-decreasing),
    ``kernel`` the built :mod:`rllib_ff.modules.native` kernel. With the folded per-head queries
    ``u [heads, M, K]`` and ``w_first [F, K]``: ``hidden = relu(rows @ w_first)``, ``weights =
    softmax(u . hidden)`` over the agent-step's rows, ``context = weights @ hidden``. Returns
    ``(context [heads, M, K], weights [P, heads])`` (weights not differentiable). The kernel makes
    each agent-step's hidden layers in cache and drops them; the backward makes them again."""

    @staticmethod
    def forward(
        ctx: Any, rows: torch.Tensor, w_first: torch.Tensor, u: torch.Tensor, start: torch.Tensor, kernel: Any
    ) -> Any:
        context, weights = kernel.forward(rows, w_first, u, start)
        ctx.save_for_backward(rows, w_first, u, start, weights)
        ctx.kernel = kernel
        ctx.mark_non_differentiable(weights)
        return context, weights

    @staticmethod
    def backward(ctx: Any, d_context: torch.Tensor, _d_weights: Any) -> Any:
        rows, w_first, u, start, weights = ctx.saved_tensors
        need_rows = ctx.needs_input_grad[0]
        d_u, d_w, d_rows = ctx.kernel.backward(rows, w_first, u, start, weights, d_context.contiguous(), need_rows)
        return d_rows if need_rows else None, d_w, d_u, None, None


def _ragged_layout(attend: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The native kernel's layout of ``attend [M, E]`` bool: ``(flat, start)``, ``flat``
    indexing the ``M * E`` rows of the attended rows, agent-step after agent-step in order;
    agent-step ``i`` owns ``flat[start[i] : start[i + 1]]``."""
    m, e = attend.shape
    count = attend.sum(1)
    step, row = torch.nonzero(attend, as_tuple=True)
    start = torch.zeros(m + 1, dtype=torch.long, device=attend.device)
    torch.cumsum(count, 0, out=start[1:])
    return step * e + row, start


def _attend_layout(
    attend: torch.Tensor,
) -> tuple[torch.Tensor | None, torch.Tensor, list[tuple[int, int]], torch.Tensor | None]:
    """How :class:`_AttendHiddenRows` walks the rows of a batch, ``attend [M, E]`` bool (the rows
    each agent-step attends): ``(order, flat, blocks, ignore)``, ``flat`` indexing the ``M * E``
    rows in packed order.

    Large batches are sorted by their number of attended rows (stable; ``order [M]``: agent-step
    at each sorted position) and packed without the other rows, agent-step after agent-step, in
    blocks of equal counts: every row of a block is attended, so no work is spent on ignored rows
    and no mask is needed (``ignore`` None). Small batches (:data:`ATTEND_MASKED_MAX` agent-steps
    or fewer) keep their order (``order`` None) and the rows any of them attends (at least row 0),
    in one block with ``ignore [M, rows]``.
    """
    m, e = attend.shape
    if m <= ATTEND_MASKED_MAX:
        keep = attend.any(0)
        keep[0] = True
        cols = torch.nonzero(keep).squeeze(1)
        flat = (torch.arange(m, device=attend.device)[:, None] * e + cols).reshape(-1)
        return None, flat, [(m, len(cols))], ~attend.index_select(1, cols)
    count = attend.sum(1)
    order = torch.argsort(count, stable=True)
    step, row = torch.nonzero(attend.index_select(0, order), as_tuple=True)
    blocks = []
    for c, n in enumerate(torch.bincount(count, minlength=e + 1).tolist()):
        per_block = max(1, ATTEND_ROWS // max(c, 1))
        blocks += [(min(per_block, n - lo), c) for lo in range(0, n, per_block)]
    return order, order.index_select(0, step) * e + row, blocks, None


def attend_queries(
    rows: torch.Tensor,
    n: int,
    attend: torch.Tensor,
    w_first: torch.Tensor,
    q: torch.Tensor,
    w_k2: torch.Tensor,
    w_v2: torch.Tensor,
    *,
    sum_over: torch.Tensor | None = None,
) -> torch.Tensor:
    """Single-query attention of ``Q = S n`` queries over token rows, through the attention encoder's
    per-row machinery (the native kernel, else :class:`_AttendHiddenRows`), for the attention
    mixer's hypernetworks (:class:`rllib_ff.modules.mixer.AttentionHyperNet`).

    ``rows [S, R, D + 1]`` (the inputs of ``S`` steps, with the bias column), query ``i`` belongs to
    step ``i // n`` and attends its rows ``attend[i] [R]`` (none: values 0); ``w_first [D + 1, K]``
    makes the tokens ``relu(rows @ w_first)``; ``q [Q, heads, d]``; ``w_k2, w_v2 [heads, d, K]`` (the
    score scale folded into ``w_k2``). Returns the per-head values ``W_v,h sum_j w_hj token_j``,
    ``[Q, heads, d]``; with ``sum_over [S, n]`` bool, each step's sum of the values of the queries
    it marks, ``[S, heads, d]`` (the value projection then applied once per step).
    """
    n_steps, r = rows.shape[:2]
    if attend.shape != (n_steps * n, r):
        raise ValueError(f"attend must be [{n_steps * n}, {r}], got {tuple(attend.shape)}")
    kernel = _native_kernel(w_first.shape[1], rows.dtype, rows.device)
    if kernel is not None:
        order, blocks, ignore = None, [], None
        flat, start = _ragged_layout(attend)
    else:
        order, flat, blocks, ignore = _attend_layout(attend)
    # flat indexes the [Q, R] (query, row) pairs; the row's input is row (flat % R) of its query's step.
    src = torch.div(flat, r * n, rounding_mode="floor") * r + flat % r
    packed = rows.reshape(-1, rows.shape[-1]).index_select(0, src)
    if kernel is not None:
        u = torch.bmm(q.transpose(0, 1).contiguous(), w_k2)  # [heads, Q, K]
        context, _ = _AttendRaggedRows.apply(packed, w_first, u, start, kernel)
        if sum_over is not None:
            keep = sum_over.to(context.dtype).view(1, n_steps, n, 1)
            context = (context.view(-1, n_steps, n, context.shape[-1]) * keep).sum(2)  # [heads, S, K]
        return torch.bmm(context, w_v2.transpose(1, 2)).transpose(0, 1)
    queries = q if order is None else q.index_select(0, order)
    values, _ = _AttendHiddenRows.apply(packed, w_first, queries, w_k2, w_v2, blocks, ignore, False)
    values = values if order is None else values.index_select(0, _inverse(order))
    if sum_over is not None:
        values = (values.view(n_steps, n, *values.shape[1:]) * sum_over.to(values.dtype).view(n_steps, n, 1, 1)).sum(1)
    return values


class _AttendInputs(NamedTuple):
    """:meth:`_AttentionEncoder.prepare`'s output: ``lead`` batch axes, ``e`` rows per agent-step,
    ``n_rows = M * e``; the rows' layout: with the native ``kernel``, :func:`_ragged_layout`'s
    ``flat, start`` (``inverse`` None, ``blocks`` empty, ``ignore`` None), else (``kernel`` and
    ``start`` None) the inverse of :func:`_attend_layout`'s ``order`` (None when it keeps the
    order) and its ``flat, blocks, ignore``; the packed attended rows ``[P, F + A + 1]`` and own
    rows ``[M, F + A + 1]`` (features, last-action one-hot, the bias column), in the layout's
    order."""

    lead: torch.Size
    e: int
    n_rows: int
    inverse: torch.Tensor | None
    flat: torch.Tensor
    blocks: list[tuple[int, int]]
    ignore: torch.Tensor | None
    kernel: Any | None
    start: torch.Tensor | None
    rows: torch.Tensor
    own: torch.Tensor


def _row_action_one_hot(row_actions: torch.Tensor, n_actions: int, dtype: torch.dtype) -> torch.Tensor:
    """``[..., A]`` one-hot of ``row_actions [...]`` (``entity_last_action``); zeros where it is
    negative (no previous action)."""
    return (row_actions.long().unsqueeze(-1) == torch.arange(n_actions, device=row_actions.device)).to(dtype)


class _AttentionEncoder(nn.Module):
    """The reference code's ``EntityAttentionRNNAgent`` up to the GRU (see the module docstring):
    ``fc1`` token per row, one multi-head attention layer queried by the own row's token, ``fc2``."""

    def __init__(self, n_features: int, n_actions: int, embed_dim: int, out_dim: int, n_heads: int) -> None:
        super().__init__()
        if embed_dim % n_heads:
            raise ValueError(f"embed_dim ({embed_dim}) must be divisible by n_heads ({n_heads})")
        self.n_actions = n_actions
        self.n_heads = n_heads
        self.embed_dim = embed_dim
        #: Token of a row: ``relu(fc1(features ++ one_hot(entity_last_action)))``.
        self.fc1 = nn.Linear(n_features + n_actions, embed_dim)
        #: Query, key and value projections in one bias-free Linear (``[W_q; W_k; W_v]``).
        self.in_trans = nn.Linear(embed_dim, 3 * embed_dim, bias=False)
        self.out_trans = nn.Linear(embed_dim, embed_dim)
        self.fc2 = nn.Linear(embed_dim, out_dim)

    #: When True, :meth:`forward` keeps the attention weights of its last call in :attr:`weights`
    #: (for analysis: the same forward pass, nothing recomputed).
    record_weights: bool = False
    #: ``[*lead, n_heads, E]`` weights of the last recorded forward (0 on unattended rows), or None.
    weights: torch.Tensor | None = None

    @staticmethod
    def inputs(obs: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor | None, ...]:
        """``(entities, mask, entity_last_action, attend)`` of an obs dict, as :meth:`forward` takes
        them (``attend``: REFIL's imagined views only, else None)."""
        return obs[Keys.ENTITIES].float(), obs[Keys.ENTITY_MASK] != 0, obs[Keys.ENTITY_LAST_ACTION], obs.get(ATTEND)

    def forward(
        self,
        entities: torch.Tensor,
        mask: torch.Tensor,
        row_actions: torch.Tensor,
        attend: torch.Tensor | None = None,
    ) -> torch.Tensor:
        return self.encode(self.prepare(entities, mask, row_actions, attend))

    def prepare(
        self,
        entities: torch.Tensor,
        mask: torch.Tensor,
        row_actions: torch.Tensor,
        attend: torch.Tensor | None = None,
    ) -> _AttendInputs:
        """The weight-free part (the same for the live and the target network): which rows each
        agent-step attends, their layout, and the packed row and own-row inputs.

        ``attend [.., E]`` bool (REFIL's imagined views): the rows that are keys, the own row
        included only where set (an agent-step may attend no row: its attention output is then
        ``out_trans``'s bias, as the reference's all-masked softmax turned to 0); default: the
        present rows and always the own row.
        """
        lead, (e, f) = entities.shape[:-2], entities.shape[-2:]
        ent, msk = entities.reshape(-1, e, f), mask.reshape(-1, e)
        if attend is None:
            attend = msk.clone()
            # The own row always counts as present (also guards all-padding learner rows against NaN).
            attend[:, 0] = True
        else:
            attend = attend.reshape(-1, e) & msk
        # Only the rows an agent-step attends are encoded (in-domain MPEv2 Spread: 6 of 14 on
        # average), packed: ragged for the native kernel, else as _attend_layout says.
        start = None
        kernel = _native_kernel(self.embed_dim, ent.dtype, ent.device)
        if kernel is not None:
            order, blocks, ignore = None, [], None
            flat, start = _ragged_layout(attend)
        else:
            order, flat, blocks, ignore = _attend_layout(attend)

        # Per row: features ++ one-hot of the row agent's last action (zero rows where absent: a
        # fill, not a product, so junk, even inf/nan, in padding never leaks through) ++ a
        # constant-1 column that carries fc1's bias inside its matmul (no bias copy into, and no
        # bias-gradient sum over, the [rows, K] output).
        def table(features: torch.Tensor, actions: torch.Tensor, absent: torch.Tensor) -> torch.Tensor:
            one_hot = _row_action_one_hot(actions, self.n_actions, features.dtype)
            x = torch.cat([features, one_hot], dim=-1).masked_fill_(absent.unsqueeze(-1), 0.0)
            return torch.cat([x, x.new_ones(x.shape[0], 1)], dim=-1)

        acts = row_actions.reshape(-1, e)
        rows = table(
            ent.reshape(-1, f).index_select(0, flat),
            acts.reshape(-1).index_select(0, flat),
            ~msk.reshape(-1).index_select(0, flat),
        )
        own = table(ent[:, 0], acts[:, 0], ~msk[:, 0])
        if order is not None:
            # Everything per agent-step is computed in the rows' (sorted) order, from the narrow
            # inputs; only the output is put back.
            own = own.index_select(0, order)
        inverse = None if order is None else _inverse(order)
        return _AttendInputs(lead, e, attend.numel(), inverse, flat, blocks, ignore, kernel, start, rows, own)

    def encode(self, prepared: _AttendInputs) -> torch.Tensor:
        """The weighted part, on :meth:`prepare`'s output."""
        p = prepared
        # Built [in + 1, K] contiguous, not as the transpose of a [K, in + 1] matrix: autograd gives
        # a weight gradient the layout of the weight, and as a transpose it is ``d_hidden^T @ rows``,
        # a [K, rows] x [rows, in + 1] product that MKL runs many times slower than
        # ``rows^T @ d_hidden`` (results/throughput/README.md, "Numbers behind design choices").
        w_first = torch.cat([self.fc1.weight.T, self.fc1.bias.unsqueeze(0)], dim=0)
        own_token = torch.relu(p.own @ w_first)
        x, weights = self._own_query_attention(own_token, p.rows, w_first, p)
        if p.inverse is not None:
            x = x.index_select(0, p.inverse)
        if self.record_weights:
            per_row = weights.new_zeros(p.n_rows, weights.shape[-1]).index_copy_(0, p.flat, weights.detach())
            self.weights = per_row.view(*p.lead, p.e, -1).transpose(-1, -2)  # [*lead, heads, E]
        return x.reshape(*p.lead, -1)

    def _own_query_attention(
        self, own_token: torch.Tensor, rows: torch.Tensor, w_first: torch.Tensor, layout: _AttendInputs
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``relu(fc2(out_trans(attention)))`` for the single query ``W_q own_token`` (``own_token [M,
        K]``) over the tokens ``relu(rows @ w_first)`` of the attended rows (``rows [P, F + A + 1]``
        with the bias column, packed as ``layout`` says, in the order of ``own_token``); and the rows'
        per-head weights ``[P, heads]`` (with the pure-torch path only when recording).

        The same result as projecting every token to keys and values, cheaper for one query: no key
        or value is computed per row. The key projection is folded into the query (``q_h . W_k,h
        token = (W_k,h^T q_h) . token``), the value projection applied after the weighted sum of
        tokens (``sum_j w_j W_v,h token_j = W_v,h sum_j w_j token_j``); both are bias-free, as in
        the reference. For learner batches ``out_trans`` is also folded into ``fc2`` (a linear map
        of the same vector); acting batches apply the layers one by one.
        """
        m, hid = own_token.shape
        heads = self.n_heads
        d = hid // heads
        w_q, w_k, w_v = self.in_trans.weight.split(hid)
        q = own_token @ w_q.T  # [M, K]
        # [heads, d, K]: keys (with the score scale) and values of tokens.
        w_k2 = w_k.view(heads, d, hid) * (1.0 / math.sqrt(d))
        w_v2 = w_v.view(heads, d, hid)
        if layout.kernel is not None:
            # The native kernel: the folded queries and the value projection as batched GEMMs (one
            # per head), everything per row in the kernel.
            u = torch.bmm(q.view(m, heads, d).transpose(0, 1), w_k2)  # [heads, M, K]
            context, weights = _AttendRaggedRows.apply(rows, w_first, u, layout.start, layout.kernel)
            values = torch.bmm(context, w_v2.transpose(1, 2)).transpose(0, 1)  # [M, heads, d]
        else:
            values, weights = _AttendHiddenRows.apply(
                rows, w_first, q.view(m, heads, d), w_k2, w_v2, layout.blocks, layout.ignore, self.record_weights
            )
        values = values.reshape(m, hid)
        out, fc2 = self.out_trans, self.fc2
        if m <= ATTEND_MASKED_MAX:
            return torch.relu(fc2(out(values))), weights
        # Folding out_trans into fc2 costs a [out, K] x [K, K] product per call: it pays for learner
        # batches, not for the few agent-steps of acting.
        x = torch.addmm(fc2.bias + fc2.weight @ out.bias, values, (fc2.weight @ out.weight).T)
        return torch.relu(x), weights


class QMIXAgentModule(TorchRLModule, QNetAPI, TargetNetworkAPI, InferenceOnlyAPI):
    """Shared recurrent Q-network over entity observations (see the module docstring)."""

    #: Epsilon of epsilon-greedy exploration; a plain attribute (never synced as a weight).
    epsilon: float = 0.0

    @override(TorchRLModule)
    def setup(self) -> None:
        cfg: Mapping[str, Any] = self.model_config or {}
        obs_space = self.observation_space
        if not isinstance(obs_space, gym.spaces.Dict) or Keys.ENTITIES not in obs_space.spaces:
            raise ValueError(
                f"QMIXAgentModule needs a Dict observation space with keys {list(Keys.ALL)}, got {obs_space}"
            )
        if not isinstance(self.action_space, gym.spaces.Discrete):
            raise ValueError(f"QMIXAgentModule needs a Discrete action space, got {self.action_space}")
        n_rows, n_features = (int(d) for d in obs_space[Keys.ENTITIES].shape)
        n_actions = int(self.action_space.n)
        last_action_shape = tuple(obs_space[Keys.LAST_ACTION].shape)
        if last_action_shape != (n_actions,):
            raise ValueError(f"obs {Keys.LAST_ACTION!r} must have shape ({n_actions},), got {last_action_shape}")

        backbone = cfg.get("backbone", "mlp")
        if backbone not in BACKBONES:
            raise ValueError(f"model_config['backbone'] must be one of {BACKBONES}, got {backbone!r}")
        widths = ("rnn_input_dim", "rnn_hidden_dim", "attn_embed_dim")
        if "hidden_dim" in cfg and not any(k in cfg for k in widths):
            legacy = _positive_int(cfg, "hidden_dim", _DEFAULT_RNN_DIM)
            cfg = {**cfg, **dict.fromkeys(widths, legacy)}
        rnn_input_dim = _positive_int(cfg, "rnn_input_dim", _DEFAULT_RNN_DIM)
        rnn_hidden_dim = _positive_int(cfg, "rnn_hidden_dim", _DEFAULT_RNN_DIM)
        type_caps = _int_list(cfg, "type_caps")
        if any(c < 1 for c in type_caps) or sum(type_caps) != n_rows:
            raise ValueError(
                f"model_config['type_caps'] must be ints >= 1 summing to the {n_rows} entity rows of the "
                f"observation space, got {type_caps}"
            )

        self.backbone: str = backbone
        self.rnn_input_dim: int = rnn_input_dim
        #: Width of the GRU state (``rnn_hidden_dim``).
        self.hidden_dim: int = rnn_hidden_dim
        self.n_actions: int = n_actions
        self.type_caps: list[int] = type_caps
        self.epsilon = 0.0

        if backbone == "mlp":
            key = "mlp_rows" if cfg.get("mlp_rows") is not None else "n_train"
            mlp_rows = _int_list(cfg, key, length=len(type_caps))
            if key == "n_train":
                check_n_train(mlp_rows, type_caps, where="model_config['n_train']")
            if any(not 0 <= n <= c for n, c in zip(mlp_rows, type_caps, strict=True)) or mlp_rows[0] < 1:
                raise ValueError(
                    f"model_config[{key!r}] must satisfy 0 <= {key}[l] <= type_caps[l] = {type_caps} and "
                    f"{key}[0] >= 1 (the own row), got {mlp_rows}"
                )
            #: Rows the MLP reads per type block.
            self.mlp_rows: list[int] | None = mlp_rows
            offsets = [sum(type_caps[:l]) for l in range(len(type_caps))]
            rows = [o + i for o, n in zip(offsets, mlp_rows, strict=True) for i in range(n)]
            encoder: nn.Module = _MLPEncoder(rows, n_features, n_actions, rnn_input_dim)
        else:
            n_heads = _positive_int(cfg, "n_heads", _DEFAULT_N_HEADS)
            embed_dim = _positive_int(cfg, "attn_embed_dim", _DEFAULT_ATTN_EMBED_DIM)
            if embed_dim % n_heads:
                raise ValueError(
                    f"model_config['attn_embed_dim'] ({embed_dim}) must be divisible by model_config['n_heads'] "
                    f"({n_heads})"
                )
            if cfg.get(REMOVED_RELATIVE_FEATURES):
                raise ValueError(
                    f"model_config[{REMOVED_RELATIVE_FEATURES!r}]={cfg[REMOVED_RELATIVE_FEATURES]!r}: the attention "
                    "encoder no longer has relative features (it is now the reference code's network, which has "
                    "none); a checkpoint made with them cannot be loaded into it"
                )
            row_actions_shape = (
                tuple(obs_space[Keys.ENTITY_LAST_ACTION].shape) if Keys.ENTITY_LAST_ACTION in obs_space.spaces else None
            )
            if row_actions_shape != (n_rows,):
                raise ValueError(
                    f"the attention backbone needs obs {Keys.ENTITY_LAST_ACTION!r} of shape ({n_rows},), got "
                    f"{row_actions_shape}"
                )
            self.mlp_rows = None
            encoder = _AttentionEncoder(n_features, n_actions, embed_dim, rnn_input_dim, n_heads)

        #: The sub-networks: encoder (per step, batched over T), GRU cell, Q head.
        self.nets = nn.ModuleDict(
            {
                "encoder": encoder,
                "gru": nn.GRUCell(rnn_input_dim, rnn_hidden_dim),
                "head": nn.Linear(rnn_hidden_dim, n_actions),
            }
        )

    # ------------------------------------------------------------------ state
    @override(TorchRLModule)
    def get_initial_state(self) -> dict[str, torch.Tensor]:
        return {HIDDEN_STATE: torch.zeros(self.hidden_dim, dtype=torch.float32)}

    # ------------------------------------------------------------------ core unroll
    def _unroll(self, nets: nn.ModuleDict, batch: Mapping[str, Any]) -> dict[str, Any]:
        obs = batch[Columns.OBS]
        entities = obs[Keys.ENTITIES]
        if entities.dim() != 4:
            raise ValueError(f"obs {Keys.ENTITIES!r} must be [B, T, E, F], got shape {tuple(entities.shape)}")
        b, t = entities.shape[:2]

        x = nets["encoder"](*nets["encoder"].inputs(obs))  # [B, T, H], all steps at once
        h0 = torch.zeros(b, self.hidden_dim, dtype=x.dtype, device=x.device)
        state_in = batch.get(Columns.STATE_IN)
        h = h0 if not state_in else state_in[HIDDEN_STATE].to(dtype=x.dtype, device=x.device)
        resets = batch.get(RESETS)
        if resets is not None:
            resets = (resets != 0).to(x.device).unsqueeze(-1)  # [B, T, 1]
        gru = nets["gru"]
        hs = []
        # unbind, not x[:, i]: each slice's backward would zero-fill a full [B, T, H] gradient.
        steps = x.unbind(1)
        reset_steps = resets.unbind(1) if resets is not None else [None] * t
        for xi, ri in zip(steps, reset_steps):
            if ri is not None:
                h = torch.where(ri, h0, h)
            h = gru(xi, h)
            hs.append(h)
        q = nets["head"](torch.stack(hs, dim=1))  # [B, T, A]
        return {QF_PREDS: q, Columns.STATE_OUT: {HIDDEN_STATE: h}}

    def _unroll_packed(
        self, nets: nn.ModuleDict, obs: Mapping[str, torch.Tensor], batch_sizes: Sequence[int], *, copies: int = 1
    ) -> torch.Tensor:
        """``[copies, M, A]`` Q-values; obs rows ``[copies * M, ...]`` are ``copies`` stacked packed batches
        of the same sequences (REFIL's imagined passes), unrolled side by side through one GRU."""
        x = nets["encoder"](*nets["encoder"].inputs(obs))
        m = sum(batch_sizes)
        if x.shape[0] != copies * m:
            raise ValueError(f"packed obs have {x.shape[0]} rows, {copies} x batch_sizes sum to {copies * m}")
        x = x.reshape(copies, m, x.shape[-1])
        gru = nets["gru"]
        if copies == 1 and torch.is_grad_enabled():
            # The learner's live pass: the hand-written backward of rllib_ff.modules.packed_gru.
            return nets["head"](packed_gru(x[0], batch_sizes, gru)).unsqueeze(0)
        h = x.new_zeros(copies, batch_sizes[0] if batch_sizes else 0, self.hidden_dim)
        hs = []
        # split, not slicing: one backward cat instead of a zero-filled [M, H] per step.
        for xi, bs in zip(x.split(list(batch_sizes), dim=1), batch_sizes, strict=True):
            h = gru(xi.reshape(copies * bs, -1), h[:, :bs].reshape(copies * bs, -1)).reshape(copies, bs, -1)
            hs.append(h)
        return nets["head"](torch.cat(hs, dim=1) if hs else x.new_zeros(copies, 0, self.hidden_dim))

    # ------------------------------------------------------------------ QNetAPI
    @override(QNetAPI)
    def compute_q_values(self, batch: dict[str, Any]) -> dict[str, Any]:
        return self._unroll(self.nets, batch)

    def compute_q_values_packed(
        self, obs: Mapping[str, torch.Tensor], batch_sizes: Sequence[int], *, target: bool = False
    ) -> dict[str, torch.Tensor]:
        """Q-values ``{QF_PREDS: [M, A]}`` of packed sequences (see the module docstring).

        Args:
            obs: ``entities [M, E, F]``, ``entity_mask [M, E]``, ``last_action [M, A]`` (the MLP's),
                ``entity_last_action [M, E]`` (the attention backbone's).
            batch_sizes: sequences still running at each step (non-increasing, summing to ``M``).
            target: use the target networks (no gradient).
        """
        if target:
            nets = self._require_targets()
            with torch.no_grad():
                return {QF_PREDS: self._unroll_packed(nets, obs, batch_sizes)[0]}
        return {QF_PREDS: self._unroll_packed(self.nets, obs, batch_sizes)[0]}

    def compute_q_values_packed_with_target(
        self, obs: Mapping[str, torch.Tensor], batch_sizes: Sequence[int]
    ) -> dict[str, torch.Tensor]:
        """Live and target Q-values of the same packed sequences in one unroll: ``{QF_PREDS: [M, A],
        QF_TARGET_PREDS: [M, A]}``, equal to :meth:`compute_q_values_packed` with ``target=False`` and
        with ``target=True`` (the target's without gradient).

        Each network encodes the rows itself; the two GRU cells step side by side through the same
        per-step ops (:func:`rllib_ff.modules.packed_gru.packed_gru_with_frozen`), so the target's
        unroll adds its GEMMs but no per-step ops.
        """
        target = self._require_targets()
        # The encoders' weight-free part (row selection, packing, layout) once for both networks.
        prepared = self.nets["encoder"].prepare(*self.nets["encoder"].inputs(obs))
        x = self.nets["encoder"].encode(prepared)
        with torch.no_grad():
            x_target = target["encoder"].encode(prepared)
        # packed_gru_with_frozen checks that the rows match batch_sizes.
        h, h_target = packed_gru_with_frozen(x, batch_sizes, self.nets["gru"], x_target, target["gru"])
        with torch.no_grad():
            q_target = target["head"](h_target)
        return {QF_PREDS: self.nets["head"](h), QF_TARGET_PREDS: q_target}

    def compute_q_values_imagined_packed(
        self, obs: Mapping[str, torch.Tensor], batch_sizes: Sequence[int], in_group: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """REFIL: Q-values of the full view and of the two imagined views, ``{QF_PREDS, QF_PREDS_IN,
        QF_PREDS_OUT}``, each ``[M, A]`` (packed order as :meth:`compute_q_values_packed`).

        ``in_group [M, E]`` bool: the row's entity is in the agent's own group. The three views differ
        only in the attention mask (:func:`imagined_masks`); they run as one stacked batch through
        the live networks, each view's GRU from the initial state.
        """
        if self.backbone != "attention":
            raise ValueError(f"imagined Q-values need the attention backbone, this module has {self.backbone!r}")
        mask = obs[Keys.ENTITY_MASK] != 0
        in_mask, out_mask = imagined_masks(mask, in_group)
        full = mask.clone()
        full[:, 0] = True  # the full view: as compute_q_values_packed
        stacked = {
            Keys.ENTITIES: obs[Keys.ENTITIES].repeat(3, 1, 1),
            Keys.ENTITY_MASK: obs[Keys.ENTITY_MASK].repeat(3, 1),
            Keys.ENTITY_LAST_ACTION: obs[Keys.ENTITY_LAST_ACTION].repeat(3, 1),
            ATTEND: torch.cat([full, in_mask, out_mask]),
        }
        q, q_in, q_out = self._unroll_packed(self.nets, stacked, batch_sizes, copies=3)
        return {QF_PREDS: q, QF_PREDS_IN: q_in, QF_PREDS_OUT: q_out}

    def record_attention(self, on: bool = True) -> None:
        """Keep (``on``) or stop keeping the attention weights of every forward pass (analysis only;
        attention backbone); read them with :meth:`attention_weights`."""
        encoder = self._attention_encoder()
        encoder.record_weights = on
        encoder.weights = None

    def attention_weights(self) -> torch.Tensor | None:
        """``[*lead, n_heads, E]`` attention weights of the last forward pass while recording (each head
        sums to 1 over the attended rows, 0 elsewhere); None before one."""
        return self._attention_encoder().weights

    def _attention_encoder(self) -> _AttentionEncoder:
        encoder = self.nets["encoder"]
        if not isinstance(encoder, _AttentionEncoder):
            raise ValueError(f"attention weights need the attention backbone, this module has {self.backbone!r}")
        return encoder

    # ------------------------------------------------------------------ forward passes
    def _act_q(self, batch: dict[str, Any]) -> tuple[dict[str, Any], bool]:
        """``compute_q_values`` for acting; obs without a time axis (``[B, ...]``) get one of 1."""
        obs = batch[Columns.OBS]
        squeeze = obs[Keys.ENTITIES].dim() == 3
        if squeeze:
            batch = {**batch, Columns.OBS: {k: v.unsqueeze(1) for k, v in obs.items()}}
        return self.compute_q_values(batch), squeeze

    @override(TorchRLModule)
    def _forward_inference(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
        with torch.no_grad():
            out, squeeze = self._act_q(batch)
        actions = out[QF_PREDS].argmax(dim=-1)
        return {Columns.ACTIONS: actions[:, 0] if squeeze else actions, Columns.STATE_OUT: out[Columns.STATE_OUT]}

    @override(TorchRLModule)
    def _forward_exploration(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
        with torch.no_grad():
            out, squeeze = self._act_q(batch)
            q = out[QF_PREDS][:, 0] if squeeze else out[QF_PREDS]
            actions = q.argmax(dim=-1)
            eps = float(self.epsilon)
            if eps > 0.0:
                random_actions = torch.randint(0, self.n_actions, actions.shape, device=q.device)
                explore = torch.rand(actions.shape, device=q.device) < eps
                actions = torch.where(explore, random_actions, actions)
        return {Columns.ACTIONS: actions, Columns.STATE_OUT: out[Columns.STATE_OUT]}

    @override(TorchRLModule)
    def _forward_train(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
        return self.compute_q_values(batch)

    # ------------------------------------------------------------------ TargetNetworkAPI
    @override(TargetNetworkAPI)
    def make_target_networks(self) -> None:
        self._target_nets = nn.ModuleDict({name: make_target_network(net) for name, net in self.nets.items()})

    @override(TargetNetworkAPI)
    def get_target_network_pairs(self) -> list[tuple[NetworkType, NetworkType]]:
        target = self._require_targets()
        return [(self.nets[name], target[name]) for name in self.nets]

    @override(TargetNetworkAPI)
    def forward_target(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
        target = self._require_targets()
        with torch.no_grad():
            return self._unroll(target, batch)

    def _require_targets(self) -> nn.ModuleDict:
        target = getattr(self, "_target_nets", None)
        if target is None:
            raise RuntimeError(
                "QMIXAgentModule has no target networks: call make_target_networks() first (the Learner does "
                "this in build())"
            )
        return target

    # ------------------------------------------------------------------ InferenceOnlyAPI
    @override(InferenceOnlyAPI)
    def get_non_inference_attributes(self) -> list[str]:
        return ["_target_nets"]
