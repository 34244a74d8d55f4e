"""The agent network's encoders: what runs per step in front of the GRU of
:class:`rllib_ff.modules.agent.QMIXAgentModule` (the definition; ``model_config`` keys are the
agent module's).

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

The attention encoder's per-row work is computed by :mod:`rllib_ff.modules.attention_rows`
(exactly this network up to float rounding).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import torch
from torch import nn

import rllib_ff.modules.attention_rows as attention_rows
from rllib_ff.contract import Keys
from rllib_ff.modules.attention_rows import (
    AttendHiddenRows,
    AttendRaggedRows,
    attend_layout,
    inverse_permutation,
    native_kernel,
    ragged_layout,
)

__all__ = ["ATTEND", "AttendInputs", "AttentionEncoder", "MLPEncoder", "imagined_masks"]

#: Internal obs key of the attention encoder: the rows each agent-step attends (REFIL's imagined views).
ATTEND = "_attend"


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


class MLPEncoder(nn.Module):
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


class AttendInputs(NamedTuple):
    """:meth:`AttentionEncoder.prepare`'s output: ``lead`` batch axes, ``e`` rows per agent-step,
    ``n_rows = M * e``; the rows' layout: with the native ``kernel``, :func:`ragged_layout`'s
    ``flat, start`` (``inverse`` None, ``blocks`` empty, ``ignore`` None), else (``kernel`` and
    ``start`` None) the inverse of :func:`attend_layout`'s ``order`` (None when it keeps the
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


class AttentionEncoder(nn.Module):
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
    ) -> AttendInputs:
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
        # average), packed: ragged for the native kernel, else as attend_layout says.
        start = None
        kernel = native_kernel(self.embed_dim, ent.dtype, ent.device)
        if kernel is not None:
            order, blocks, ignore = None, [], None
            flat, start = ragged_layout(attend)
        else:
            order, flat, blocks, ignore = attend_layout(attend)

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
        inverse = None if order is None else inverse_permutation(order)
        return AttendInputs(lead, e, attend.numel(), inverse, flat, blocks, ignore, kernel, start, rows, own)

    def encode(self, prepared: AttendInputs) -> torch.Tensor:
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
        self, own_token: torch.Tensor, rows: torch.Tensor, w_first: torch.Tensor, layout: AttendInputs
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
            context, weights = AttendRaggedRows.apply(rows, w_first, u, layout.start, layout.kernel)
            values = torch.bmm(context, w_v2.transpose(1, 2)).transpose(0, 1)  # [M, heads, d]
        else:
            values, weights = AttendHiddenRows.apply(
                rows, w_first, q.view(m, heads, d), w_k2, w_v2, layout.blocks, layout.ignore, self.record_weights
            )
        values = values.reshape(m, hid)
        out, fc2 = self.out_trans, self.fc2
        if m <= attention_rows.ATTEND_MASKED_MAX:
            return torch.relu(fc2(out(values))), weights
        # Folding out_trans into fc2 costs a [out, K] x [K, K] product per call: it pays for learner
        # batches, not for the few agent-steps of acting.
        x = torch.addmm(fc2.bias + fc2.weight @ out.bias, values, (fc2.weight @ out.weight).T)
        return torch.relu(x), weights
