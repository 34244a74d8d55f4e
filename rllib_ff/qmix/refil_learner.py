"""Framework-free part of REFIL's learner: every batch gets new random entity groups (numpy;
:mod:`rllib_ff.qmix.refil`) before the loss, drawn from a stream of the run's seed of its own
(fresh entropy when unseeded; not checkpointed). The loss: :mod:`rllib_ff.qmix.torch.refil_torch_learner`.
"""

from __future__ import annotations

import numpy as np
from ray.rllib.utils.annotations import override

import rllib_ff.qmix.refil as refil
from rllib_ff.qmix.episodes import EpisodeCols as C
from rllib_ff.qmix.qmix_learner import QMIXLearner

#: Mixed into the seed of REFIL's group draws (a stream of its own).
REFIL_SEED_TAG = 0x2EF1


class REFILLearner(QMIXLearner):
    """QMIX's learner logic plus REFIL's group draws."""

    @override(QMIXLearner)
    def prepare_batch(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return self.with_refil_groups(batch)

    def with_refil_groups(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """``batch`` plus REFIL's group arrays (:func:`rllib_ff.qmix.refil.refil_inputs`, new groups
        for every batch); ``batch`` itself when it has them already."""
        if refil.IN_GROUP in batch:
            return batch
        rng = getattr(self, "_refil_rng", None)
        if rng is None:
            # Its own stream of the run's seed (fresh entropy when unseeded); not checkpointed.
            seed = None if self.config.seed is None else [int(self.config.seed), REFIL_SEED_TAG]
            rng = self._refil_rng = np.random.default_rng(seed)
        group_a = refil.draw_groups(rng, *batch[C.STATE_MASK].shape[::2])
        return {**batch, **refil.refil_inputs(batch, group_a)}
