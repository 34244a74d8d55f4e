"""The attention backbone's per-row work, computed fast: single-query attention over the tokens of
the rows an agent-step attends, for :class:`rllib_ff.modules.encoders.AttentionEncoder` and the
attention mixer's hypernetworks (:func:`attend_queries`).

Computed so that, per row, only the token is evaluated and only for the rows the agent-step
attends: the key projection is folded into the query, the value projection applied after the
weighted sum of tokens, and (for learner batches) ``out_trans`` folded into ``fc2`` (exact up to
float rounding; see ``rllib_ff.modules.encoders.AttentionEncoder._own_query_attention``); and the rows' tokens are made,
used and dropped, never stored: the backward makes them again (on a 2-core CPU the update is
bound by memory traffic, not arithmetic). That per-row part runs in a native C++ kernel
(``csrc/attend_rows.cpp``, compiled on first use by :mod:`rllib_ff.modules.native`) on each
agent-step's attended rows, one agent-step at a time (``AttendRaggedRows``). Without the kernel
(no compiler, ``RLLIB_FF_NATIVE=0``, a GPU, or widths it is not compiled for: ``attn_embed_dim``
not 16, 32, 64, 128 or 256) the same values and gradients come from torch ops: learner batches
are sorted by their agent-steps' number of attended rows, so that every block of
``AttendHiddenRows`` holds agent-steps of one count and no ignored row (``attend_layout``),
and acting batches are one masked block.

Each path here has an equality test against autograd through the plain ops
(``tests/test_modules.py``); which path runs is chosen in one place, :func:`native_kernel`.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import torch

import rllib_ff.modules.native as native

__all__ = [
    "ATTEND_MASKED_MAX",
    "ATTEND_ROWS",
    "NATIVE_WIDTHS",
    "AttendHiddenRows",
    "AttendRaggedRows",
    "attend_layout",
    "attend_queries",
    "inverse_permutation",
    "native_kernel",
    "ragged_layout",
]


#: Hidden-layer rows per block of :class:`AttendHiddenRows` (x 128 wide: 1 MiB of float32 hidden
#: layers per block, which stay in cache between the ops that read them).
ATTEND_ROWS = 2048
#: Batches of at most this many agent-steps are attended in one block with a mask, and their query
#: and fc layers are applied one by one instead of folded (acting: a few agents per step, where
#: sorting them into equal-count blocks, or folding weights, would cost more than it saves).
ATTEND_MASKED_MAX = 256


def inverse_permutation(order: torch.Tensor) -> torch.Tensor:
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


class AttendHiddenRows(torch.autograd.Function):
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


#: Widths (in vectors of 64 bytes) the native kernel is compiled for; see :func:`native_kernel`.
NATIVE_WIDTHS = (1, 2, 4, 8, 16)


def native_kernel(embed_dim: int, dtype: torch.dtype, device: torch.device) -> Any | None:
    """The native attention kernel (:mod:`rllib_ff.modules.native`) if it is on, built, and compiled
    for this width, dtype and device (the CPU; float32: ``embed_dim`` in 16, 32, 64, 128, 256;
    float64: half those), else None (the pure-torch path, e.g. on a GPU learner)."""
    if device.type != "cpu" or dtype not in (torch.float32, torch.float64):
        return None
    lanes = 64 // torch.empty((), dtype=dtype).element_size()
    if embed_dim % lanes or embed_dim // lanes not in NATIVE_WIDTHS:
        return None
    return native.attend_rows()


class AttendRaggedRows(torch.autograd.Function):
    """:class:`AttendHiddenRows`' single-query attention over hidden layers, in the native kernel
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


def ragged_layout(attend: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The native kernel's layout of ``attend [M, E]`` bool: ``(flat, start)``, ``flat``
    indexing the ``M * E`` rows of the attended rows, agent-step after agent-step in order;
    agent-step ``i`` owns ``flat[start[i] : start[i + 1]]``."""
    m, e = attend.shape
    count = attend.sum(1)
    step, row = torch.nonzero(attend, as_tuple=True)
    start = torch.zeros(m + 1, dtype=torch.long, device=attend.device)
    torch.cumsum(count, 0, out=start[1:])
    return step * e + row, start


def attend_layout(
    attend: torch.Tensor,
) -> tuple[torch.Tensor | None, torch.Tensor, list[tuple[int, int]], torch.Tensor | None]:
    """How :class:`AttendHiddenRows` walks the rows of a batch, ``attend [M, E]`` bool (the rows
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
    per-row machinery (the native kernel, else :class:`AttendHiddenRows`), for the attention
    mixer's hypernetworks (:class:`rllib_ff.modules.mixing.AttentionHyperNet`).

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
    kernel = native_kernel(w_first.shape[1], rows.dtype, rows.device)
    if kernel is not None:
        order, blocks, ignore = None, [], None
        flat, start = ragged_layout(attend)
    else:
        order, flat, blocks, ignore = attend_layout(attend)
    # flat indexes the [Q, R] (query, row) pairs; the row's input is row (flat % R) of its query's step.
    src = torch.div(flat, r * n, rounding_mode="floor") * r + flat % r
    packed = rows.reshape(-1, rows.shape[-1]).index_select(0, src)
    if kernel is not None:
        u = torch.bmm(q.transpose(0, 1).contiguous(), w_k2)  # [heads, Q, K]
        context, _ = AttendRaggedRows.apply(packed, w_first, u, start, kernel)
        if sum_over is not None:
            keep = sum_over.to(context.dtype).view(1, n_steps, n, 1)
            context = (context.view(-1, n_steps, n, context.shape[-1]) * keep).sum(2)  # [heads, S, K]
        return torch.bmm(context, w_v2.transpose(1, 2)).transpose(0, 1)
    queries = q if order is None else q.index_select(0, order)
    values, _ = AttendHiddenRows.apply(packed, w_first, queries, w_k2, w_v2, blocks, ignore, False)
    values = values if order is None else values.index_select(0, inverse_permutation(order))
    if sum_over is not None:
        values = (values.view(n_steps, n, *values.shape[1:]) * sum_over.to(values.dtype).view(n_steps, n, 1, 1)).sum(1)
    return values
