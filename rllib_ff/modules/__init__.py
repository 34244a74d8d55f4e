"""QMIX RLModules: the shared recurrent agent network (MLP / attention backbone) and the mixers.

See :mod:`rllib_ff.modules.agent` and :mod:`rllib_ff.modules.mixer` for ``model_config`` keys
and batch shapes.
"""

from __future__ import annotations

from rllib_ff.modules.agent import (
    BACKBONES,
    HIDDEN_STATE,
    QF_PREDS,
    QF_PREDS_IN,
    QF_PREDS_OUT,
    QF_TARGET_PREDS,
    RESETS,
    QMIXAgentModule,
    imagined_masks,
)
from rllib_ff.modules.mixer import (
    FLEX_QMIX,
    HYPERNET_ACTIVATIONS,
    MIXERS,
    FlexQMixer,
    MixerModule,
    MixerState,
    QMixer,
    VDNMixer,
    entity_state,
    state_features,
)

__all__ = [
    "BACKBONES",
    "FLEX_QMIX",
    "HIDDEN_STATE",
    "HYPERNET_ACTIVATIONS",
    "MIXERS",
    "QF_PREDS",
    "QF_PREDS_IN",
    "QF_PREDS_OUT",
    "QF_TARGET_PREDS",
    "RESETS",
    "FlexQMixer",
    "MixerModule",
    "MixerState",
    "QMIXAgentModule",
    "QMixer",
    "VDNMixer",
    "entity_state",
    "imagined_masks",
    "state_features",
]
