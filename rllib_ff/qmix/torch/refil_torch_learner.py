"""REFIL's torch learner (Iqbal et al. 2021) over QMIX's (:mod:`rllib_ff.qmix.torch.qmix_torch_learner`).

REFIL (``refil_lambda`` set; :mod:`rllib_ff.qmix.refil`): the live Q-values of the full view and of
the two imagined views come from one stacked packed unroll; the imagined ``Q_tot`` mixes every
active agent's in-group and out-group Q (``MixerModule.mix_imagined``, group-restricted states for
``w1``) and is regressed on the same target ``y_t``; the loss is ``(1 - lambda) * TD + lambda *
imagined TD`` (metrics ``td_loss``, ``refil_imagined_loss``, ``loss``). The target networks never
imagine.

The QMIX TD terms are QMIX's own (:meth:`QMIXTorchLearner._td`); this learner adds the imagined
ones. The groups are drawn per batch by :class:`rllib_ff.qmix.refil_learner.REFILLearner`.
"""

from __future__ import annotations

import numpy as np
import torch

import rllib_ff.qmix.refil as refil
from rllib_ff.modules import QF_PREDS, QF_PREDS_IN, QF_PREDS_OUT
from rllib_ff.qmix.constants import AGENT_MODULE, LOSS, MIXER_MODULE, REFIL_IM_LOSS
from rllib_ff.qmix.episodes import EpisodeCols as C
from rllib_ff.qmix.refil_learner import REFILLearner
from rllib_ff.qmix.torch.qmix_torch_learner import QMIXTorchLearner, _packed_obs, _packing, _pick


class REFILTorchLearner(REFILLearner, QMIXTorchLearner):
    """Torch learner of QMIX with REFIL's imagined loss (``refil_lambda`` set)."""

    def _agent_q_imagined(self, b: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
        """REFIL: live per-agent Q-values of the full, in-group and out-group views, each ``[B, T+1, N, A]``
        (zero where absent), packed as :meth:`_agent_q`; None when no agent is present."""
        packing = _packing(b[C.PRESENT])
        if packing is None:
            if bool(b[C.PRESENT].any()):
                raise ValueError("REFIL needs every (episode, agent slot) present in one contiguous span")
            return None
        flat, batch_sizes = packing
        obs, unpack = _packed_obs(b, flat)
        in_group = _pick(b[refil.IN_GROUP], flat)
        out = self.module[AGENT_MODULE].compute_q_values_imagined_packed(obs, batch_sizes, in_group)
        return unpack(out[QF_PREDS]), unpack(out[QF_PREDS_IN]), unpack(out[QF_PREDS_OUT])

    def _tensors(self, batch: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        b = super()._tensors(batch)
        n_used = b[C.PRESENT].shape[2]  # the group arrays of the used slots, as every agent-axis array
        for key in (refil.IN_GROUP, refil.AGENT_GROUP):
            b[key] = b[key][:, :, :n_used]
        return b

    def _loss(self, batch: dict[str, np.ndarray]) -> tuple[torch.Tensor, dict[str, float]]:
        """``(1 - refil_lambda) * TD + refil_lambda * imagined TD`` of the batch and its metrics."""
        b = self._tensors(batch)
        acting = b[C.ACTIVE].bool()[:, :-1].any(-1)
        imagined = self._agent_q_imagined(b)
        if imagined is None:
            q, q_target = self._agent_q_pair(b)
        else:
            q, q_target = imagined[0], self._agent_q(b, target=True)
        td = self._td(b, q, q_target, acting)
        if imagined is None:
            im_loss = td.loss.new_zeros(())
        else:
            # Imagined Q_tot against the same target: every agent's in- and out-group Q mixed,
            # the hypernetwork's w1 rows from the entities of the group each imagined Q saw.
            mixer = self.module[MIXER_MODULE]
            groups = mixer.imagined_groups(
                b[refil.GROUP],
                b[refil.AGENT_GROUP][:, :-1],
                b[C.STATE][:, :-1],
                b[C.STATE_MASK][:, :-1],
                td.actions.shape[-1],
            )
            pick = td.actions.unsqueeze(-1)
            im_tot = mixer.mix_imagined(
                imagined[1][:, :-1].gather(-1, pick).squeeze(-1),
                imagined[2][:, :-1].gather(-1, pick).squeeze(-1),
                td.state[:, :-1],
                td.active[:, :-1],
                **groups,
            )
            im_loss = (((im_tot - td.targets) * td.mask) ** 2).sum() / td.denom
        loss = refil.combine_losses(td.loss, im_loss, float(self.config.refil_lambda))
        stats = {**td.stats, REFIL_IM_LOSS: float(im_loss.detach()), LOSS: float(loss.detach())}
        return loss, stats
