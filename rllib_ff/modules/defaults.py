"""The networks' defaults, the reference code's (``flickerfusion305/FlickerFusion``: its agent and
mixer configs; the paper's appendix agrees): the one home of these values. The RLModules read them
for a ``model_config`` key that is not given (:mod:`rllib_ff.modules.agent`,
:mod:`rllib_ff.modules.mixer`) and ``QMIXConfig`` takes its defaults of the same knobs from here;
the MPEv2 per-env values live in ``tune_configs/defaults/``.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

#: ``QMIXAgentModule``'s ``model_config`` defaults: backbone, the fc width before the GRU, the GRU
#: state width, the attention token width and heads (the attention backbone's).
AGENT_DEFAULTS: Mapping[str, Any] = MappingProxyType(
    {"backbone": "mlp", "rnn_input_dim": 64, "rnn_hidden_dim": 64, "attn_embed_dim": 128, "n_heads": 4}
)

#: ``MixerModule``'s ``model_config`` defaults: the mixer, its embedding and hypernetwork widths, the
#: attention heads of ``flex_qmix``'s hypernetworks (the agent's, one knob in the reference), the
#: mixing-weight activation of ``"qmix"`` and the rows ``flex_qmix`` attends.
MIXER_DEFAULTS: Mapping[str, Any] = MappingProxyType(
    {
        "mixer": "qmix",
        "mixing_embed_dim": 32,
        "hypernet_embed_dim": 128,
        "n_heads": AGENT_DEFAULTS["n_heads"],
        "hypernet_activation": "abs",
        "mixer_entities": "agents",
    }
)

__all__ = ["AGENT_DEFAULTS", "MIXER_DEFAULTS"]
