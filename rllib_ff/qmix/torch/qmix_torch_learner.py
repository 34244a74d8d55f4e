"""Torch QMIX learner: GRU unroll over all agent slots, monotonic mixing, double-Q TD(0).

Batch (numpy, from the replay; B episodes, T steps, N agent slots, E entity rows, F features,
A actions): observations ``[B, T+1, N, ...]``, ``actions [B, T, N]``, ``reward [B, T]``,
``active [B, T+1, N]`` (the agent acts at t), ``present [B, T+1, N]`` (it has an observation),
``terminated [B, T]``, ``filled [B, T]``, ``state [B, T+1, E, F]``, ``state_mask [B, T+1, E]``.

Rewards: with ``reward_standardization`` (default) the batch's rewards are z-scored over all its
filled steps, ``r <- (r - mean) / (std + 1e-5)`` (``std`` with Bessel's correction, as
``torch.std``; the reference code's), before the TD target; see :func:`standardize_rewards`.

Loss: ``Q_tot(t) = mix(Q_a(tau_t, u_t) for active a, s_t)``;
``y_t = r_t + gamma (1 - terminated_t) mix_target(Q_target_a(tau_{t+1}, u*) for active a, s_{t+1})``
with ``u* = argmax Q_a(tau_{t+1})`` of the live network when ``double_q`` (else argmax of the
target); squared TD error averaged over filled steps with at least one active agent. An agent
appearing at t starts from a fresh GRU state; absent agents contribute nothing.
"""

from __future__ import annotations

import numpy as np
import torch
from mpev2 import Keys
from ray.rllib.core.columns import Columns
from ray.rllib.core.learner.torch.torch_learner import TorchLearner
from ray.rllib.utils.annotations import override
from ray.rllib.utils.metrics import ALL_MODULES

from rllib_ff.modules import HIDDEN_STATE, QF_PREDS, RESETS, state_features
from rllib_ff.qmix.constants import AGENT_MODULE, GRAD_NORM, MIXER_MODULE, Q_TOT_MEAN, TARGET_MEAN, TD_LOSS
from rllib_ff.qmix.episodes import EpisodeCols as C
from rllib_ff.qmix.qmix_learner import QMIXLearner


class QMIXTorchLearner(QMIXLearner, TorchLearner):
    """Torch learner for :class:`rllib_ff.QMIX`."""

    @override(TorchLearner)
    def configure_optimizers_for_module(self, module_id: str, config=None) -> None:
        params = self.get_parameters(self._module[module_id])
        if not params:  # VDN's mixer has no parameters
            return
        optimizer = torch.optim.RMSprop(params, lr=config.lr, alpha=config.rmsprop_alpha, eps=config.rmsprop_eps)
        self.register_optimizer(module_id=module_id, optimizer=optimizer, params=params, lr_or_lr_schedule=config.lr)

    @override(TorchLearner)
    def postprocess_gradients(self, gradients_dict):
        # One global-norm clip over agent and mixer gradients together (as in pymarl).
        grads = [g for g in gradients_dict.values() if g is not None]
        if not grads:
            return gradients_dict
        norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads]))
        clip = self.config.grad_clip
        if clip is not None:
            scale = (clip / (norm + 1e-6)).clamp(max=1.0)
            for g in grads:
                g.mul_(scale)
        self.metrics.log_value((ALL_MODULES, GRAD_NORM), float(norm), window=1)
        return gradients_dict

    def _tensors(self, batch: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        # Agent slots after the last one ever present in this batch hold nothing: leave them out
        # of the GRU unroll (in-domain Spread uses 4 of 7 slots) and pad their Qs back later.
        used = np.flatnonzero(batch[C.PRESENT].any(axis=(0, 1)))
        n_used = int(used[-1]) + 1 if len(used) else 1
        out = {}
        for k, v in batch.items():
            if k in _AGENT_AXIS:
                v = v[:, :, :n_used] if v.ndim >= 3 else v
            out[k] = torch.from_numpy(np.ascontiguousarray(v)).to(self._device)
        return out

    def _agent_q(self, b: dict[str, torch.Tensor], *, target: bool) -> torch.Tensor:
        """Per-agent Q-values ``[B, T+1, N, A]`` from the whole episode (GRU unrolled over T+1)."""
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

    def _update_from_arrays(self, batch: dict[str, np.ndarray]) -> None:
        n_agents = batch[C.PRESENT].shape[2]
        b = self._tensors(batch)
        mixer = self.module[MIXER_MODULE]
        active = _pad_agents(b[C.ACTIVE].bool(), n_agents)
        actions = _pad_agents(b[C.ACTIONS].long(), n_agents)
        q = _pad_agents(self._agent_q(b, target=False), n_agents)  # [B, T+1, N, A]
        with torch.no_grad():
            q_next_target = _pad_agents(self._agent_q(b, target=True), n_agents)[:, 1:]
            if self.config.double_q:
                best = q[:, 1:].detach().argmax(-1, keepdim=True)
            else:
                best = q_next_target.argmax(-1, keepdim=True)
            next_q = q_next_target.gather(-1, best).squeeze(-1)  # [B, T, N]
        chosen = q[:, :-1].gather(-1, actions.unsqueeze(-1)).squeeze(-1)  # [B, T, N]
        state = state_features(b[C.STATE], b[C.STATE_MASK])  # [B, T+1, S]
        q_tot = mixer.mix(chosen, state[:, :-1], active[:, :-1])
        with torch.no_grad():
            next_tot = mixer.mix_target(next_q, state[:, 1:], active[:, 1:])
            not_done = 1.0 - b[C.TERMINATED].float()
            reward = b[C.REWARD].float()
            if self.config.reward_standardization:
                reward = standardize_rewards(reward, b[C.FILLED].bool())
            targets = reward + self.config.gamma * not_done * next_tot
        mask = (b[C.FILLED].bool() & active[:, :-1].any(-1)).float()
        td = (q_tot - targets) * mask
        loss = (td**2).sum() / mask.sum().clamp(min=1.0)
        grads = self.compute_gradients({ALL_MODULES: loss})
        grads = self.postprocess_gradients(grads)
        self.apply_gradients(grads)
        denom = float(mask.sum().clamp(min=1.0))
        self.metrics.log_value((ALL_MODULES, TD_LOSS), float(loss.detach()), window=1)
        self.metrics.log_value((ALL_MODULES, Q_TOT_MEAN), float((q_tot.detach() * mask).sum()) / denom, window=1)
        self.metrics.log_value((ALL_MODULES, TARGET_MEAN), float((targets * mask).sum()) / denom, window=1)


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


#: Batch keys with an agent axis at dim 2 (``[B, T(+1), N, ...]``).
_AGENT_AXIS = frozenset({C.OBS_ENTITIES, C.OBS_ENTITY_MASK, C.OBS_LAST_ACTION, C.PRESENT, C.ACTIVE, C.ACTIONS})


def _pad_agents(x: torch.Tensor, n: int) -> torch.Tensor:
    """Zero-pad the agent axis (dim 2) back to ``n`` slots (padded slots are inactive)."""
    if x.shape[2] == n:
        return x
    pad = torch.zeros((*x.shape[:2], n - x.shape[2], *x.shape[3:]), dtype=x.dtype, device=x.device)
    return torch.cat([x, pad], dim=2)
