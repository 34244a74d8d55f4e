"""QMIX RLModules: the shared recurrent agent network (MLP / attention backbone) and the mixers.

The RLModules (``model_config`` keys, batch shapes): :mod:`rllib_ff.modules.agent` and
:mod:`rllib_ff.modules.mixer`. The networks they run: the agent's encoders
(:mod:`rllib_ff.modules.encoders`) and the mixing networks (:mod:`rllib_ff.modules.mixing`).
The accelerators, each chosen in one place and tested equal to the plain ops:
:mod:`rllib_ff.modules.attention_rows` (with the native kernel of :mod:`rllib_ff.modules.native`)
and :mod:`rllib_ff.modules.packed_gru`; the reference's absent-agent rule:
:mod:`rllib_ff.modules.absent_agents`.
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
