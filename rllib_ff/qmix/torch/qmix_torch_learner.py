"""Torch QMIX learner: packed GRU unroll over the agents' present steps, monotonic mixing, double-Q TD(0).

Batch (numpy, from the replay; B episodes, T steps, N agent slots, E entity rows, F features,
A actions): observations ``[B, T+1, N, ...]``, ``actions [B, T, N]``, ``reward [B, T]``,
``active [B, T+1, N]`` (the agent acts at t), ``present [B, T+1, N]`` (it has an observation),
``terminated [B, T]``, ``truncated [B, T]``, ``filled [B, T]``, ``state [B, T+1, E, F]``, ``state_mask [B, T+1, E]``.

Rewards: with ``reward_standardization`` (default) the batch's rewards are z-scored over all its
filled steps, ``r <- (r - mean) / (std + 1e-5)`` (``std`` with Bessel's correction, as
``torch.std``; the reference code's), before the TD target; see :func:`standardize_rewards`.

Loss: ``Q_tot(t) = mix(Q_a(tau_t, u_t) for active a, s_t)``;
``y_t = r_t + gamma (1 - done_t) mix_target(Q_target_a(tau_{t+1}, u*) for active a, s_{t+1})``, where
``done_t`` is ``terminated_t`` or, unless ``bootstrap_truncation``, ``truncated_t`` (the time limit is
terminal, as in the reference code; :func:`done_steps`)
with ``u* = argmax Q_a(tau_{t+1})`` of the live network when ``double_q`` (else argmax of the
target); squared TD error averaged over filled steps with at least one active agent. Absent
agents follow ``absent_agents`` (:mod:`rllib_ff.modules.absent_agents`): ``"masked"`` (default) an
agent appearing at t starts from a fresh GRU state and absent agents contribute nothing;
``"reference"`` every agent slot is unrolled from step 0 on zero observations where absent and
mixed at every step (:func:`every_slot`).

REFIL (``refil_lambda`` set) adds its imagined loss in its own learner over this one:
:mod:`rllib_ff.qmix.torch.refil_torch_learner`.

Work: only the slots up to the last one present in the batch are unrolled and mixed, and of
those only the steps an agent is present (each (episode, slot) span packed from its entry
step, longest first); the update is GEMM-bound on CPU, so skipping absent steps (a third of
an in-domain MPEv2 batch) is what saves time. Building the learner raises the process's glibc
malloc thresholds so that each update reuses the previous one's memory
(:mod:`rllib_ff.qmix.torch.allocator`), and turns off torch's NaN fill of new tensors that
RLlib's seeding switches on (:mod:`rllib_ff.torch_settings`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import torch
from ray.rllib.core.columns import Columns
from ray.rllib.core.learner.torch.torch_learner import TorchLearner
from ray.rllib.utils.annotations import override
from ray.rllib.utils.metrics import ALL_MODULES
from ray.rllib.utils.torch_utils import clip_gradients, compute_global_norm

from rllib_ff.contract import Keys
from rllib_ff.modules import (
    HIDDEN_STATE,
    QF_PREDS,
    QF_TARGET_PREDS,
    RESETS,
)
from rllib_ff.qmix.constants import (
    AGENT_MODULE,
    GRAD_NORM,
    LOSS,
    MIXER_MODULE,
    Q_TOT_MEAN,
    TARGET_MEAN,
    TD_LOSS,
)
from rllib_ff.qmix.episodes import EpisodeCols as C
from rllib_ff.qmix.qmix_learner import QMIXLearner
from rllib_ff.qmix.torch.allocator import keep_freed_memory
from rllib_ff.torch_settings import skip_empty_tensor_fill


class TD(NamedTuple):
    """QMIX's TD terms of one batch (:meth:`QMIXTorchLearner._td`): the loss, the targets ``y_t``
    ``[B, T]``, the mask of the loss's steps and its sum (at least 1), the mixer's state input, the
    active agents, the actions taken, and the metrics."""

    loss: torch.Tensor
    targets: torch.Tensor
    mask: torch.Tensor
    denom: torch.Tensor
    state: torch.Tensor
    active: torch.Tensor
    actions: torch.Tensor
    stats: dict[str, float]


class QMIXTorchLearner(QMIXLearner, TorchLearner):
    """Torch learner for :class:`rllib_ff.QMIX`."""

    #: True: every update unrolls each slot over all steps (the slow reference the packed unroll is
    #: checked against; same loss and gradients). For benchmarks comparing the two
    #: (``scripts/bench_update.py --compare-reference``); training leaves it False.
    reference_unroll: bool = False

    @override(TorchLearner)
    def build(self) -> None:
        super().build()
        # Updates free and re-allocate the same large tensors: keep them in the heap instead of
        # page-faulting them in again every update (see rllib_ff.qmix.torch.allocator).
        keep_freed_memory()
        # RLlib's seeding turned deterministic algorithms on, which NaN-fills every new empty
        # tensor; the update writes its buffers before reading them (rllib_ff.torch_settings).
        skip_empty_tensor_fill()

    @override(TorchLearner)
    def configure_optimizers_for_module(self, module_id: str, config=None) -> None:
        params = self.get_parameters(self._module[module_id])
        if not params:  # VDN's mixer has no parameters
            return
        optimizer = torch.optim.RMSprop(params, lr=config.lr, alpha=config.rmsprop_alpha, eps=config.rmsprop_eps)
        self.register_optimizer(module_id=module_id, optimizer=optimizer, params=params, lr_or_lr_schedule=config.lr)

    @override(TorchLearner)
    def postprocess_gradients(self, gradients_dict):
        # RLlib's clipping with the config's grad_clip / grad_clip_by; the default, "global_norm",
        # is one clip over agent and mixer gradients together (as in pymarl). The logged norm is the
        # global norm before clipping, whatever the mode.
        grads = [g for g in gradients_dict.values() if g is not None]
        if not grads:
            return gradients_dict
        cfg = self.config
        if cfg.grad_clip is not None and cfg.grad_clip_by == "global_norm":
            norm = clip_gradients(gradients_dict, grad_clip=cfg.grad_clip, grad_clip_by="global_norm")  # pre-clip norm
        else:  # the other modes return no norm, and change the gradients: take it first
            norm = compute_global_norm(grads)
            clip_gradients(gradients_dict, grad_clip=cfg.grad_clip, grad_clip_by=cfg.grad_clip_by)
        self.metrics.log_value((ALL_MODULES, GRAD_NORM), float(norm), window=1)
        return gradients_dict

    def _tensors(self, batch: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        # Agent slots after the last one ever present in this batch hold nothing: leave them out
        # of the GRU unroll and the mixer (in-domain Spread uses 4 of 7 slots).
        used = np.flatnonzero(batch[C.PRESENT].any(axis=(0, 1)))
        n_used = int(used[-1]) + 1 if len(used) else 1
        out = {}
        for k, v in batch.items():
            if k in C.AGENT_AXIS:
                v = v[:, :, :n_used] if v.ndim >= 3 else v
            out[k] = torch.from_numpy(np.ascontiguousarray(v)).to(self._device)
        return out

    def _agent_q(self, b: dict[str, torch.Tensor], *, target: bool) -> torch.Tensor:
        """Per-agent Q-values ``[B, T+1, N, A]``; zero where the agent is absent.

        Each (episode, slot) present in one contiguous span (MPEv2: agents enter once and leave
        once) is one sequence starting from a zero GRU state at its first present step; only
        present steps are encoded and unrolled (packed, longest first). Absent steps' Qs are
        never read by the loss (the mixer and the targets mask inactive agents), so the loss and
        its gradients equal those of :meth:`_agent_q_reference`.
        """
        packing = None if self.reference_unroll else _packing(b[C.PRESENT])
        if packing is None:
            return self._agent_q_reference(b, target=target)
        obs, unpack = _packed_obs(b, packing[0])
        return unpack(self.module[AGENT_MODULE].compute_q_values_packed(obs, packing[1], target=target)[QF_PREDS])

    def _agent_q_pair(self, b: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """``(_agent_q(b, target=False), _agent_q(b, target=True))`` from one packing of the batch and one
        unroll in which the target network's GRU steps beside the live one (the target's without
        gradient); the step-by-step reference for both where the packed path declines."""
        packing = None if self.reference_unroll else _packing(b[C.PRESENT])
        if packing is None:
            return self._agent_q_reference(b, target=False), self._agent_q_reference(b, target=True)
        obs, unpack = _packed_obs(b, packing[0])
        out = self.module[AGENT_MODULE].compute_q_values_packed_with_target(obs, packing[1])
        return unpack(out[QF_PREDS]), unpack(out[QF_TARGET_PREDS])

    def _agent_q_reference(self, b: dict[str, torch.Tensor], *, target: bool) -> torch.Tensor:
        """The slow reference of :meth:`_agent_q`: every slot unrolled over all ``T+1`` steps.

        The GRU steps over ``[B*N, T+1]`` with a reset at every slot's first present step. Used
        when a slot is present in more than one span (re-initialised at each entry), and by the
        tests as the reference the packed unroll must match.
        """
        ent = b[C.OBS_ENTITIES]
        bsz, t1, n = ent.shape[:3]

        def fold(x: torch.Tensor) -> torch.Tensor:  # [B, T+1, N, ...] -> [B*N, T+1, ...]
            return x.transpose(1, 2).reshape(bsz * n, t1, *x.shape[3:])

        present = b[C.PRESENT]
        first = present.clone()
        first[:, 1:] &= ~present[:, :-1]
        first[:, 0] = True
        entity_type = b[C.ENTITY_TYPE]
        if entity_type.dim() == 1:
            entity_type = entity_type.expand(bsz, -1)
        agent = self.module[AGENT_MODULE]
        inputs = {
            Columns.OBS: {
                Keys.ENTITIES: fold(ent),
                Keys.ENTITY_MASK: fold(b[C.OBS_ENTITY_MASK]),
                Keys.LAST_ACTION: fold(b[C.OBS_LAST_ACTION]),
                Keys.ENTITY_LAST_ACTION: fold(b[C.OBS_ENTITY_LAST_ACTION]),
                Keys.ENTITY_TYPE: entity_type[:, None, None, :]
                .expand(bsz, t1, n, -1)
                .transpose(1, 2)
                .reshape(bsz * n, t1, -1),
            },
            Columns.STATE_IN: {HIDDEN_STATE: torch.zeros(bsz * n, agent.hidden_dim, device=ent.device)},
            RESETS: fold(first),
        }
        out = agent.forward_target(inputs) if target else agent.compute_q_values(inputs)
        q = out[QF_PREDS]
        return q.reshape(bsz, n, t1, -1).transpose(1, 2)

    def _loss(self, batch: dict[str, np.ndarray]) -> tuple[torch.Tensor, dict[str, float]]:
        """The batch's QMIX TD loss and its metrics."""
        b = self._tensors(batch)
        # Steps with an agent that acts: the loss's steps under either absent-agent rule.
        acting = b[C.ACTIVE].bool()[:, :-1].any(-1)
        if self.config.absent_agents == "reference":
            b = every_slot(b, self.config.env_info().n_agents)
        q, q_target = self._agent_q_pair(b)  # [B, T+1, n, A] each
        td = self._td(b, q, q_target, acting)
        stats = {**td.stats, LOSS: td.stats[TD_LOSS]}
        return td.loss, stats

    def _td(self, b: dict[str, torch.Tensor], q: torch.Tensor, q_target: torch.Tensor, acting: torch.Tensor) -> TD:
        """QMIX's TD terms of batch ``b`` from the live and target per-agent Q-values (``[B, T+1, n, A]``)."""
        mixer = self.module[MIXER_MODULE]
        active = b[C.ACTIVE].bool()
        actions = b[C.ACTIONS].long()
        with torch.no_grad():
            q_next_target = q_target[:, 1:]
            if self.config.double_q:
                best = q[:, 1:].detach().argmax(-1, keepdim=True)
            else:
                best = q_next_target.argmax(-1, keepdim=True)
            next_q = q_next_target.gather(-1, best).squeeze(-1)  # [B, T, N]
        chosen = q[:, :-1].gather(-1, actions.unsqueeze(-1)).squeeze(-1)  # [B, T, N]
        # [B, T+1, S] flat (QMIX, VDN), or the entity rows with last actions (flex_qmix).
        state = mixer.state_input(b[C.STATE], b[C.STATE_MASK], b[C.STATE_LAST_ACTION], b[C.PRESENT])
        q_tot = mixer.mix(chosen, state[:, :-1], active[:, :-1])
        with torch.no_grad():
            next_tot = mixer.mix_target(next_q, state[:, 1:], active[:, 1:])
            done = done_steps(b[C.TERMINATED].bool(), b[C.TRUNCATED].bool(), self.config.bootstrap_truncation)
            not_done = 1.0 - done.float()
            reward = b[C.REWARD].float()
            if self.config.reward_standardization:
                reward = standardize_rewards(reward, b[C.FILLED].bool())
            targets = reward + self.config.gamma * not_done * next_tot
        mask = (b[C.FILLED].bool() & acting).float()
        denom = mask.sum().clamp(min=1.0)
        td_loss = (((q_tot - targets) * mask) ** 2).sum() / denom
        stats = {
            TD_LOSS: float(td_loss.detach()),
            Q_TOT_MEAN: float((q_tot.detach() * mask).sum() / denom),
            TARGET_MEAN: float((targets * mask).sum() / denom),
        }
        return TD(td_loss, targets, mask, denom, state, active, actions, stats)

    def _update_from_arrays(self, batch: dict[str, np.ndarray]) -> None:
        loss, stats = self._loss(batch)
        grads = self.compute_gradients({ALL_MODULES: loss})
        grads = self.postprocess_gradients(grads)
        self.apply_gradients(grads)
        for key, value in stats.items():
            self.metrics.log_value((ALL_MODULES, key), value, window=1)


def every_slot(b: dict[str, torch.Tensor], n_agents: int) -> dict[str, torch.Tensor]:
    """The batch as the ``absent_agents="reference"`` rule reads it (:mod:`rllib_ff.modules.absent_agents`):
    all ``n_agents`` slots (agent axis zero-padded), each present and active at every step, so every
    slot is unrolled from step 0 on its observations, zero where its agent is absent, and mixed
    at every step; an absent slot's action is the stored 0 (``no_action``)."""
    out = dict(b)
    for key in C.AGENT_AXIS:
        v = b[key]
        if v.ndim >= 3 and v.shape[2] < n_agents:
            pad = v.new_zeros(*v.shape[:2], n_agents - v.shape[2], *v.shape[3:])
            out[key] = torch.cat([v, pad], dim=2)
    for key in (C.PRESENT, C.ACTIVE):
        out[key] = torch.ones_like(out[key])
    return out


def done_steps(terminated: torch.Tensor, truncated: torch.Tensor, bootstrap_truncation: bool) -> torch.Tensor:
    """``[B, T]`` bool: the steps whose TD target has no bootstrap term: ``terminated`` alone with
    ``bootstrap_truncation``, else ``terminated | truncated`` (the time-limit step counts as
    terminal, as the reference's pymarl runner has it)."""
    return terminated if bootstrap_truncation else terminated | truncated


#: Added to the standard deviation of :func:`standardize_rewards` (the reference code's).
REWARD_STD_EPS = 1e-5


def standardize_rewards(reward: torch.Tensor, filled: torch.Tensor) -> torch.Tensor:
    """``(r - mean) / (std + 1e-5)`` with mean and std (Bessel-corrected) over the filled steps of
    the whole batch; unfilled steps become 0."""
    values = reward[filled]
    if values.numel() < 2:  # r - mean is 0 (one step) or there is nothing to standardize
        return torch.zeros_like(reward)
    z = (reward - values.mean()) / (values.std() + REWARD_STD_EPS)
    return torch.where(filled, z, reward.new_zeros(()))


def _pick(x: torch.Tensor, flat: torch.Tensor) -> torch.Tensor:
    """``[B, T+1, N, ...] -> [M, ...]``: the rows ``flat`` (packed order) of the flattened steps."""
    return x.reshape(-1, *x.shape[3:]).index_select(0, flat)


def _packed_obs(
    b: dict[str, torch.Tensor], flat: torch.Tensor
) -> tuple[dict[str, torch.Tensor], Callable[[torch.Tensor], torch.Tensor]]:
    """The agent module's packed obs of the batch's steps ``flat``, and the map of its ``[M, A]`` outputs
    back to ``[B, T+1, N, A]`` (zero at the steps not packed)."""
    ent = b[C.OBS_ENTITIES]
    bsz, t1, n = ent.shape[:3]
    obs = {
        Keys.ENTITIES: _pick(ent, flat),
        Keys.ENTITY_MASK: _pick(b[C.OBS_ENTITY_MASK], flat),
        Keys.LAST_ACTION: _pick(b[C.OBS_LAST_ACTION], flat),
        Keys.ENTITY_LAST_ACTION: _pick(b[C.OBS_ENTITY_LAST_ACTION], flat),
    }

    def unpack(q: torch.Tensor) -> torch.Tensor:
        return q.new_zeros(bsz * t1 * n, q.shape[-1]).index_copy(0, flat, q).reshape(bsz, t1, n, -1)

    return obs, unpack


def _packing(present: torch.Tensor) -> tuple[torch.Tensor, list[int]] | None:
    """Packed order of the present steps of ``present [B, T+1, N]``, or None if a slot has gaps.

    Returns ``(flat, batch_sizes)``: ``flat [M]`` indexes the flattened ``[B*(T+1)*N]`` steps in
    ``PackedSequence`` order (step 0 of every (episode, slot) sequence, longest first, then
    step 1, ...), ``batch_sizes[t]`` = sequences longer than ``t``.
    """
    bsz, t1, n = present.shape
    p = present.transpose(1, 2).reshape(bsz * n, t1)  # one row per (episode, slot)
    count = p.sum(1)
    seq = torch.nonzero(count > 0).squeeze(1)
    if not len(seq):
        return None
    p, count = p[seq], count[seq]
    steps = torch.arange(t1, device=p.device)
    start = torch.where(p, steps, t1).amin(1)
    end = torch.where(p, steps, -1).amax(1)
    if bool((end - start + 1 != count).any()):
        return None  # a slot that leaves and comes back: re-initialised at each entry
    order = torch.argsort(count, descending=True, stable=True)
    seq, count, start = seq[order], count[order], start[order]
    t_max = int(count[0])
    sizes = (count[None, :] > steps[:t_max, None]).sum(1)  # [t_max], non-increasing
    tau = torch.repeat_interleave(steps[:t_max], sizes)  # step within the sequence
    offsets = torch.cumsum(sizes, 0) - sizes
    idx = torch.arange(len(tau), device=p.device) - offsets[tau]  # sequence (sorted) at each packed row
    ep, slot = seq[idx] // n, seq[idx] % n
    flat = (ep * t1 + start[idx] + tau) * n + slot
    return flat, sizes.tolist()
