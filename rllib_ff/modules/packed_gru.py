"""A GRU cell stepped through packed sequences, with a hand-written backward (the learner's live unroll).

``packed_gru(x, batch_sizes, cell)`` equals stepping ``cell`` (a ``torch.nn.GRUCell`` with
biases) through packed sequences from a zero state, autograd recording every step::

    h = zeros(batch_sizes[0], H)
    for t, bs in enumerate(batch_sizes):          # rows of step t: x[off_t : off_t + bs]
        h = cell(x[off_t : off_t + bs], h[:bs])
        out[off_t : off_t + bs] = h

``x [M, I]`` is in ``torch.nn.utils.rnn.PackedSequence`` order (step 0 of every sequence, longest
first, then step 1 of the ``batch_sizes[1]`` sequences still running, ...; ``sum(batch_sizes) = M``,
``batch_sizes`` non-increasing), so the state of step ``t``'s rows is the output of the first
``batch_sizes[t]`` rows of step ``t - 1``. Returns ``out [M, H]``. The gate equations are
``torch.nn.GRUCell``'s (gates r, z, n in that order)::

    gi = W_ih x + b_ih,  gh = W_hh h + b_hh
    r = sigmoid(gi_r + gh_r),  z = sigmoid(gi_z + gh_z),  n = tanh(gi_n + r * gh_n)
    h' = (1 - z) * n + z * h

Why: stepped through autograd, each step of a learner batch (~100 rows of 64-128 features) costs
two GEMMs and a dozen small ops forward and about twice that backward (per-step weight-gradient
GEMMs, zero-filled gradients of ``h[:bs]``, gradient accumulation), and on a CPU the per-op cost
at these sizes rivals the arithmetic. Here the input projection of all steps is one GEMM (with
the r and z gates' recurrent bias folded into its bias); each step does two GEMMs (the r | z
pre-activations, written from the input projection, and ``W_hn h + b_hn``) and four element-wise
ops forward into preallocated buffers, and one GEMM and eight element-wise ops backward; the
weight gradients and the input gradient are GEMMs over all steps at the end. Same numbers as the
stepped cell up to float rounding (tests check both, and ``gradcheck``).

:func:`packed_gru_with_frozen` also steps a second, frozen cell (the target network's) through its
own input alongside, in the same per-step ops on stacked ``[2, rows, ...]`` buffers, without
gradient: the learner's target unroll then costs its GEMMs but no per-step ops of its own. Alone, a
pass without autograd steps the cell itself, which then records nothing (and does fewer ops than
this function's forward, which keeps its gates for the backward).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

__all__ = ["packed_gru", "packed_gru_with_frozen"]

_tanh_backward = torch.ops.aten.tanh_backward.grad_input  # grad * (1 - y^2), into a given tensor
_sigmoid_backward = torch.ops.aten.sigmoid_backward.grad_input  # grad * y * (1 - y)


class _PackedGRU(torch.autograd.Function):
    """Autograd function of :func:`packed_gru` over the cell's four parameters, optionally stepping a
    second, frozen cell (its input and parameters after ``batch_sizes``) alongside, without gradient."""

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any,
        x: torch.Tensor,
        w_ih: torch.Tensor,
        b_ih: torch.Tensor,
        w_hh: torch.Tensor,
        b_hh: torch.Tensor,
        batch_sizes: list[int],
        *frozen: torch.Tensor,
    ) -> tuple[torch.Tensor, ...]:
        # Copy 0 is the cell with gradients, copy 1 (if given) the frozen one; both run through the
        # same per-step ops on stacked [copies, rows, ...] buffers.
        cells = [(x, w_ih, b_ih, w_hh, b_hh)]
        if frozen:
            cells.append(tuple(frozen))
        c, m, hid = len(cells), x.shape[0], w_hh.shape[1]
        sizes = batch_sizes
        gi = x.new_empty(c, m, 3 * hid)
        for i, (xi, wi, *_) in enumerate(cells):
            torch.mm(xi, wi.t(), out=gi[i])
        # The r and z gates add b_ih and b_hh alike: both go into gi; b_hn stays apart (r scales it).
        b_hh_s = torch.stack([cell[4] for cell in cells])
        bias = torch.stack([cell[2] for cell in cells])
        bias[:, : 2 * hid] += b_hh_s[:, : 2 * hid]
        gi += bias.unsqueeze(1)
        gh_n = b_hh_s[:, 2 * hid :].unsqueeze(1).expand(c, m, hid).clone()  # W_hn h + b_hn (h = 0: b_hn)
        rz = x.new_empty(c, m, 2 * hid)  # r | z after the sigmoid
        n = x.new_empty(c, m, hid)
        out = x.new_empty(c, m, hid)
        w_rz = torch.stack([cell[3][: 2 * hid].t() for cell in cells])  # [c, H, 2H]
        w_n = torch.stack([cell[3][2 * hid :].t() for cell in cells])  # [c, H, H]
        # Per-step views, made by one split each instead of a slice per step.
        gi_rz, gi_n = gi[..., : 2 * hid].split(sizes, 1), gi[..., 2 * hid :].split(sizes, 1)
        gh_n_s = gh_n.split(sizes, 1)
        rz_s, r_s, z_s = rz.split(sizes, 1), rz[..., :hid].split(sizes, 1), rz[..., hid:].split(sizes, 1)
        n_s, out_s = n.split(sizes, 1), out.split(sizes, 1)
        for t, bs in enumerate(sizes):
            if t:
                h_prev = out_s[t - 1][:, :bs]
                torch.baddbmm(gi_rz[t], h_prev, w_rz, out=rz_s[t]).sigmoid_()
                gh_n_s[t].baddbmm_(h_prev, w_n)
            else:
                torch.sigmoid(gi_rz[0], out=rz_s[0])
            torch.addcmul(gi_n[t], r_s[t], gh_n_s[t], out=n_s[t]).tanh_()
            if t:
                torch.lerp(n_s[t], h_prev, z_s[t], out=out_s[t])  # n + z (h - n)
            else:
                torch.addcmul(n_s[0], n_s[0], z_s[0], value=-1, out=out_s[0])  # (1 - z) n
        ctx.save_for_backward(x, w_ih, w_hh, gh_n[0], rz[0], n[0], out[0])
        ctx.batch_sizes = sizes
        ctx.n_frozen = len(frozen)
        outs = out.unbind(0)
        if c > 1:
            ctx.mark_non_differentiable(outs[1])
        return outs

    @staticmethod
    def backward(ctx: Any, d_out: torch.Tensor, *_d_frozen: Any) -> tuple[Any, ...]:  # type: ignore[override]
        x, w_ih, w_hh, gh_n, rz, n, out = ctx.saved_tensors
        sizes: list[int] = ctx.batch_sizes
        m, hid = out.shape
        d_h = d_out.contiguous().clone()  # the rows' d h', each step adding its d h_prev into the one before
        # Gate pre-activation gradients [d a_n | d a_r | d a_z | d gh_n]: the input side's (in the
        # order n, r, z) are columns [0, 3H), the recurrent side's (r, z, n: W_hh's order) [H, 4H).
        d_g = d_out.new_empty(m, 4 * hid)
        scratch = d_out.new_empty(sizes[0] if sizes else 0, 2 * hid)
        d_h_s, out_s, n_s = d_h.split(sizes), out.split(sizes), n.split(sizes)
        rz_s, r_s, z_s = rz.split(sizes), rz[:, :hid].split(sizes), rz[:, hid:].split(sizes)
        gh_n_s = gh_n.split(sizes)
        d_an_s, d_arz_s = d_g[:, :hid].split(sizes), d_g[:, hid : 3 * hid].split(sizes)
        d_ghn_s, d_gh_s = d_g[:, 3 * hid :].split(sizes), d_g[:, hid:].split(sizes)
        for t in range(len(sizes) - 1, -1, -1):
            bs = sizes[t]
            dh, z, nt, d_an = d_h_s[t], z_s[t], n_s[t], d_an_s[t]
            # h' = n + z (h - n): d n = dh (1 - z); n = tanh(a_n)
            _tanh_backward(torch.addcmul(dh, dh, z, value=-1), nt, grad_input=d_an)
            torch.mul(d_an, r_s[t], out=d_ghn_s[t])  # a_n = gi_n + r gh_n
            d_rz = scratch[:bs]
            torch.mul(d_an, gh_n_s[t], out=d_rz[:, :hid])  # d r
            if t:
                h_prev = out_s[t - 1][:bs]
                torch.mul(dh, h_prev - nt, out=d_rz[:, hid:])  # d z = dh (h - n)
            else:
                torch.mul(dh, nt, out=d_rz[:, hid:]).neg_()  # h = 0
            _sigmoid_backward(d_rz, rz_s[t], grad_input=d_arz_s[t])
            if t:
                d_prev = d_h_s[t - 1][:bs]
                d_prev.addcmul_(dh, z)
                d_prev.addmm_(d_gh_s[t], w_hh)
        w_ih_nrz = torch.cat([w_ih[2 * hid :], w_ih[: 2 * hid]])  # rows in d_g's input-side order
        d_gi = d_g[:, : 3 * hid]
        d_x = d_gi @ w_ih_nrz if ctx.needs_input_grad[0] else None
        d_w_nrz = d_gi.t() @ x
        d_w_ih = torch.cat([d_w_nrz[hid:], d_w_nrz[:hid]])
        sums = d_g.sum(0)
        d_b_ih = torch.cat([sums[hid : 3 * hid], sums[:hid]])
        d_b_hh = sums[hid:]
        if len(sizes) > 1:
            # The state each row stepped from (step 0's is zero and adds nothing).
            h_prev_all = torch.cat([out_s[t - 1][: sizes[t]] for t in range(1, len(sizes))])
            d_w_hh = d_g[sizes[0] :, hid:].t() @ h_prev_all
        else:
            d_w_hh = torch.zeros_like(w_hh)
        return d_x, d_w_ih, d_b_ih, d_w_hh, d_b_hh, None, *([None] * ctx.n_frozen)


def _check(x: torch.Tensor, batch_sizes: Sequence[int], cell: nn.GRUCell) -> list[int]:
    if cell.bias_ih is None or cell.bias_hh is None:
        raise ValueError("packed_gru needs a GRUCell with biases (bias=True)")
    sizes = [int(s) for s in batch_sizes]
    if any(s < 1 for s in sizes) or any(a < b for a, b in itertools.pairwise(sizes)):
        raise ValueError(f"batch_sizes must be positive and non-increasing, got {sizes}")
    if x.dim() != 2 or x.shape[0] != sum(sizes):
        raise ValueError(f"packed input must be [M, I] with M = sum(batch_sizes) = {sum(sizes)}, got {tuple(x.shape)}")
    return sizes


def packed_gru(x: torch.Tensor, batch_sizes: Sequence[int], cell: nn.GRUCell) -> torch.Tensor:
    """``cell`` stepped through the packed sequences ``x [M, I]`` from a zero state: ``[M, H]`` (see the
    module docstring).

    Raises:
        ValueError: ``cell`` has no biases, ``batch_sizes`` is not non-increasing and positive, or it
            does not sum to ``M``.
    """
    sizes = _check(x, batch_sizes, cell)
    if not sizes:
        return x.new_zeros(0, cell.hidden_size)
    return _PackedGRU.apply(x, cell.weight_ih, cell.bias_ih, cell.weight_hh, cell.bias_hh, sizes)[0]


def packed_gru_with_frozen(
    x: torch.Tensor, batch_sizes: Sequence[int], cell: nn.GRUCell, x_frozen: torch.Tensor, frozen: nn.GRUCell
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(packed_gru(x, batch_sizes, cell), frozen stepped through x_frozen without gradient)`` in one pass.

    The frozen cell (a target network's: same sizes, no gradient wanted) steps alongside ``cell``
    through the same per-step ops on stacked buffers, so its steps cost no ops of their own; its
    output is the stepped cell's, up to float rounding, and records no gradient.

    Raises:
        ValueError: as :func:`packed_gru`, for either cell; ``x_frozen`` or the frozen cell's
            parameters require gradients; the two cells differ in size.
    """
    sizes = _check(x, batch_sizes, cell)
    _check(x_frozen, sizes, frozen)
    if (frozen.input_size, frozen.hidden_size) != (cell.input_size, cell.hidden_size):
        raise ValueError(
            f"the frozen cell is {frozen.input_size} -> {frozen.hidden_size}, the cell {cell.input_size} -> "
            f"{cell.hidden_size}"
        )
    params = (frozen.weight_ih, frozen.bias_ih, frozen.weight_hh, frozen.bias_hh)
    if x_frozen.requires_grad or any(p.requires_grad for p in params):
        raise ValueError("the frozen cell's input and parameters must not require gradients (a target network's)")
    if not sizes:
        return x.new_zeros(0, cell.hidden_size), x.new_zeros(0, cell.hidden_size)
    out, out_frozen = _PackedGRU.apply(
        x, cell.weight_ih, cell.bias_ih, cell.weight_hh, cell.bias_hh, sizes, x_frozen, *params
    )
    return out, out_frozen
