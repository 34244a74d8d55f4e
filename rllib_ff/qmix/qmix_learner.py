"""Framework-free part of the QMIX learner: the update entry point and target syncing.

The algorithm calls, via ``LearnerGroup.foreach_learner``:

- ``update_from_arrays(batch)`` with a replay batch of joint episode arrays (see
  ``rllib_ff.qmix.episodes``); the framework learner implements ``_update_from_arrays``;
- every batch first goes through :meth:`QMIXLearner.prepare_batch` (REFIL's learner,
  :class:`rllib_ff.qmix.refil_learner.REFILLearner`, adds new random entity groups there);
- ``after_gradient_based_update(timesteps=...)`` (RLlib's hook) once after a training step's
  ``num_updates_per_iteration`` updates, as RLlib's own ``Learner.update`` calls it after its
  minibatch updates, with ``NUM_EPISODES_LIFETIME`` (episodes added to the replay) and
  ``NUM_ENV_STEPS_SAMPLED_LIFETIME``: RLlib's work (learning-rate schedules), then the target copy
  whenever ``target_network_update_freq`` episodes have been added since the last one
  (``update_target_networks()``: a full copy, tau = 1, of every (main, target) pair of every
  module implementing ``TargetNetworkAPI``). The clock (``episodes_at_last_target_update``,
  ``num_target_updates``) is saved with the algorithm's checkpoint.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from ray.rllib.core.learner.learner import Learner
from ray.rllib.core.learner.utils import update_target_network
from ray.rllib.core.rl_module.apis import TargetNetworkAPI
from ray.rllib.utils.annotations import override
from ray.rllib.utils.metrics import ALL_MODULES, NUM_EPISODES_LIFETIME

from rllib_ff.qmix.constants import NUM_UPDATES


class QMIXLearner(Learner):
    """QMIX learner logic shared by all frameworks."""

    @override(Learner)
    def build(self) -> None:
        super().build()
        # Targets are made after the optimizers so that frozen copies never reach one.
        self.module.foreach_module(
            lambda mid, mod: mod.make_target_networks() if isinstance(mod, TargetNetworkAPI) else None
        )
        #: The target-copy clock: episodes added at the last copy, and copies so far.
        self.episodes_at_last_target_update = 0
        self.num_target_updates = 0

    @override(Learner)
    def after_gradient_based_update(self, *, timesteps: dict[str, Any]) -> None:
        super().after_gradient_based_update(timesteps=timesteps)
        episodes = int(timesteps.get(NUM_EPISODES_LIFETIME, 0))
        if episodes - self.episodes_at_last_target_update >= self.config.target_network_update_freq:
            self.update_target_networks()
            self.episodes_at_last_target_update = episodes
            self.num_target_updates += 1

    def update_from_arrays(self, batch: dict[str, np.ndarray]) -> dict[str, Any]:
        """One gradient step on a batch of joint episodes; returns the reduced metrics."""
        self._update_from_arrays(self.prepare_batch(batch))
        self.metrics.log_value((ALL_MODULES, NUM_UPDATES), 1, reduce="sum")
        return self.metrics.reduce()

    def _update_from_arrays(self, batch: dict[str, np.ndarray]) -> None:
        raise NotImplementedError

    def prepare_batch(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The replay batch as this learner's loss reads it (QMIX: as it is; REFIL adds its groups)."""
        return batch

    def update_target_networks(self) -> None:
        """Copy every main network into its target network."""
        for module_id in self.module.keys():
            module = self.module[module_id]
            if isinstance(module, TargetNetworkAPI):
                for main, target in module.get_target_network_pairs():
                    update_target_network(main_net=main, target_net=target, tau=1.0)

    def compute_loss_for_module(self, *, module_id: str, config: Any, batch: dict, fwd_out: dict) -> Any:
        # Required by TorchLearner; QMIX's loss couples all agents through the mixer and is
        # computed for the whole MultiRLModule in `_update_from_arrays`.
        raise NotImplementedError("QMIX computes one joint loss in _update_from_arrays")
