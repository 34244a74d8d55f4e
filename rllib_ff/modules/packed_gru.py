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
        copies, _, three_h = gi.shape
        hid = three_h // 3
        # Per-step results are kept in lists and concatenated once: no preallocated buffers, which
        # RLlib's seeding (torch.use_deterministic_algorithms) would have torch.empty NaN-fill first.
        outs, h_prevs, rzs, ns, gh_ns = [], [], [], [], []
        h = gi.new_zeros(copies, batch_sizes[0] if batch_sizes else 0, hid)
        w_t = w_hh.t()
        w_b = w_t.expand(copies, *w_t.shape)
        for gi_t in gi.split(list(batch_sizes), dim=1):
            bs = gi_t.shape[1]
            hp = h[:, :bs]
            gh = torch.baddbmm(b_hh, hp, w_b)
            rz = torch.sigmoid(gi_t[..., : 2 * hid] + gh[..., : 2 * hid])
            r, z = rz[..., :hid], rz[..., hid:]
            gh_n = gh[..., 2 * hid :]
            n = torch.tanh(torch.addcmul(gi_t[..., 2 * hid :], r, gh_n))
            h = torch.lerp(n, hp, z)  # n + z * (h_prev - n)
            outs.append(h)
            h_prevs.append(hp)
            rzs.append(rz)
            ns.append(n)
            gh_ns.append(gh_n)

        def cat(xs: list[torch.Tensor], width: int) -> torch.Tensor:
            return torch.cat(xs, dim=1) if xs else gi.new_zeros(copies, 0, width)

        ctx.save_for_backward(w_hh, cat(h_prevs, hid), cat(rzs, 2 * hid), cat(ns, hid), cat(gh_ns, hid))
        ctx.batch_sizes = list(batch_sizes)
        return cat(outs, hid)

    @staticmethod
    def backward(ctx: Any, d_out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, None]:  # type: ignore[override]
        w_hh, h_prev, rz, n_all, gh_n_all = ctx.saved_tensors
        batch_sizes = ctx.batch_sizes
        copies, m, hid = d_out.shape
        d_gis, d_ghs = [], []  # per step, last step first
        carry = d_out.new_zeros(copies, 0, hid)  # d h' of the next step, for its first rows
        off = m
        for bs in reversed(batch_sizes):
            off -= bs
            rows = slice(off, off + bs)
            dh = d_out[:, rows]
            if carry.shape[1]:
                dh = dh.clone()
                dh[:, : carry.shape[1]] += carry
            r, z = rz[:, rows, :hid], rz[:, rows, hid:]
            n, hp = n_all[:, rows], h_prev[:, rows]
            # h' = n + z (h - n);  n = tanh(a_n), a_n = gi_n + r * gh_n
            d_an = dh * (1 - z) * (1 - n * n)
            # r = sigmoid(a_r): d a_r = d_an * gh_n * r (1 - r); z: d a_z = dh (h - n) z (1 - z)
            d_ar = d_an * gh_n_all[:, rows] * r * (1 - r)
            d_az = dh * (hp - n) * z * (1 - z)
            d_gis.append(torch.cat((d_ar, d_az, d_an), dim=-1))
            d_gh = torch.cat((d_ar, d_az, d_an * r), dim=-1)
            d_ghs.append(d_gh)
            carry = torch.matmul(d_gh, w_hh).addcmul_(dh, z)  # d h_prev
        if not d_gis:
            zero = d_out.new_zeros(copies, 0, 3 * hid)
            return zero, torch.zeros_like(w_hh), w_hh.new_zeros(3 * hid), None
        d_gi = torch.cat(d_gis[::-1], dim=1)
        flat = torch.cat(d_ghs[::-1], dim=1).reshape(copies * m, 3 * hid)
        d_w_hh = flat.t() @ h_prev.reshape(copies * m, hid)
        return d_gi, d_w_hh, flat.sum(0), None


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
