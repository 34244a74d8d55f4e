"""A GRU unrolled over packed sequences with a hand-written backward pass (the learner's hot loop).

``packed_gru(x, batch_sizes, cell)`` equals stepping ``cell`` (a ``torch.nn.GRUCell``) through
packed sequences from a zero state::

    h = zeros(copies, batch_sizes[0], H)
    for t, bs in enumerate(batch_sizes):           # rows of step t: x[:, off_t : off_t + bs]
        h = cell(x[:, off_t : off_t + bs], h[:, :bs])
        out[:, off_t : off_t + bs] = h

``x [copies, M, I]`` holds ``copies`` stacked packed batches of the same sequences
(``torch.nn.utils.rnn.PackedSequence`` order: step 0 of every sequence, longest first, then step 1
of the ``batch_sizes[1]`` sequences still running, ...; ``sum(batch_sizes) = M``); the result is
``[copies, M, H]``. The gate equations are ``torch.nn.GRUCell``'s (gates r, z, n in that order)::

    gi = W_ih x + b_ih,  gh = W_hh h + b_hh
    r = sigmoid(gi_r + gh_r),  z = sigmoid(gi_z + gh_z),  n = tanh(gi_n + r * gh_n)
    h' = (1 - z) * n + z * h

Why: through autograd, a step costs about 30 small tensor ops forward and backward (slices, views,
zero-filled gradients of ``h[:, :bs]``, per-step weight-gradient GEMMs), which on a CPU cost more
than the arithmetic at these widths. Here the input projection of all steps is one GEMM, each
step does one GEMM and a few in-place element-wise ops into preallocated buffers, and backward
walks the steps in reverse with one GEMM each; the weight gradients are two GEMMs over all steps at
the end. The result and the gradients equal the step-by-step cell to float rounding (tests).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import nn


class _PackedGRU(torch.autograd.Function):
    """Autograd function of :func:`packed_gru`: inputs ``gi [C, M, 3H]`` (input projection with its
    bias, computed by autograd outside) and the recurrent weight and bias."""

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any, gi: torch.Tensor, w_hh: torch.Tensor, b_hh: torch.Tensor, batch_sizes: Sequence[int]
    ) -> torch.Tensor:
        copies, m, three_h = gi.shape
        hid = three_h // 3
        out = gi.new_empty(copies, m, hid)
        h_prev = gi.new_empty(copies, m, hid)  # the state each step started from
        gates = gi.new_empty(copies, m, three_h)  # r, z, n after their activations
        gh_n = gi.new_empty(copies, m, hid)  # W_hn h + b_hn (r multiplies it)
        h = gi.new_zeros(copies, batch_sizes[0] if batch_sizes else 0, hid)
        w_t = w_hh.t()
        off = 0
        for bs in batch_sizes:
            rows = slice(off, off + bs)
            hp = h[:, :bs]
            h_prev[:, rows] = hp
            gh = (
                torch.baddbmm(b_hh, hp, w_t.expand(copies, *w_t.shape))
                if copies > 1
                else torch.addmm(b_hh, hp[0], w_t).unsqueeze(0)
            )
            g = gates[:, rows]
            gi_t = gi[:, rows]
            torch.sigmoid(gi_t[..., : 2 * hid] + gh[..., : 2 * hid], out=g[..., : 2 * hid])
            r, z, n = g[..., :hid], g[..., hid : 2 * hid], g[..., 2 * hid :]
            gh_n[:, rows] = gh[..., 2 * hid :]
            torch.tanh(torch.addcmul(gi_t[..., 2 * hid :], r, gh[..., 2 * hid :]), out=n)
            h = torch.lerp(n, hp, z)  # n + z * (h_prev - n)
            out[:, rows] = h
            off += bs
        ctx.save_for_backward(w_hh, h_prev, gates, gh_n)
        ctx.batch_sizes = list(batch_sizes)
        return out

    @staticmethod
    def backward(ctx: Any, d_out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, None]:  # type: ignore[override]
        w_hh, h_prev, gates, gh_n = ctx.saved_tensors
        batch_sizes = ctx.batch_sizes
        copies, m, hid = d_out.shape
        d_gi = d_out.new_empty(copies, m, 3 * hid)  # d(gi): the gate pre-activations' gradients
        d_gh = d_out.new_empty(copies, m, 3 * hid)  # d(gh)
        carry = d_out.new_zeros(copies, 0, hid)  # d h' of the next step, for its first rows
        off = m
        for bs in reversed(batch_sizes):
            off -= bs
            rows = slice(off, off + bs)
            dh = d_out[:, rows].clone()
            dh[:, : carry.shape[1]] += carry
            g = gates[:, rows]
            r, z, n = g[..., :hid], g[..., hid : 2 * hid], g[..., 2 * hid :]
            hp = h_prev[:, rows]
            dgi, dgh = d_gi[:, rows], d_gh[:, rows]
            # h' = n + z (h - n)
            d_n = dh * (1 - z)
            # n = tanh(a_n), a_n = gi_n + r * gh_n
            d_an = d_n * (1 - n * n)
            dgi[..., 2 * hid :] = d_an
            dgh[..., 2 * hid :] = d_an * r
            # r = sigmoid(a_r): d a_r = d_an * gh_n * r (1 - r); z likewise with d z = dh (h - n)
            dgi[..., :hid] = d_an * gh_n[:, rows] * r * (1 - r)
            dgi[..., hid : 2 * hid] = dh * (hp - n) * z * (1 - z)
            dgh[..., : 2 * hid] = dgi[..., : 2 * hid]
            carry = torch.matmul(dgh, w_hh).addcmul_(dh, z)  # d h_prev
        flat = d_gh.reshape(copies * m, 3 * hid)
        d_w_hh = flat.t() @ h_prev.reshape(copies * m, hid)
        d_b_hh = flat.sum(0)
        return d_gi, d_w_hh, d_b_hh, None


def packed_gru(x: torch.Tensor, batch_sizes: Sequence[int], cell: nn.GRUCell) -> torch.Tensor:
    """``cell`` stepped through the packed sequences ``x [copies, M, I]`` from a zero state:
    ``[copies, M, H]`` (see the module docstring)."""
    if cell.bias is False or cell.bias_ih is None:
        raise ValueError("packed_gru needs a GRUCell with biases")
    if x.shape[1] != sum(batch_sizes):
        raise ValueError(f"packed input has {x.shape[1]} rows, batch_sizes sum to {sum(batch_sizes)}")
    gi = torch.nn.functional.linear(x, cell.weight_ih, cell.bias_ih)
    return _PackedGRU.apply(gi, cell.weight_hh, cell.bias_hh, list(batch_sizes))


__all__ = ["packed_gru"]
