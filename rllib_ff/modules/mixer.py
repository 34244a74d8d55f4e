"""The learner-only mixer ``RLModule`` (:class:`MixerModule`) over the mixing networks of
:mod:`rllib_ff.modules.mixing` (QMIX's hypernetwork mixer, the reference's attention mixer, VDN).

A ``TorchRLModule`` wrapping one of the mixers plus a target copy. It
is meant to be a ``learner_only`` module in the algorithm's ``MultiRLModuleSpec`` (env
runners never build it), so its ``_forward*`` methods are not implemented; the learner calls
:meth:`MixerModule.mix` / :meth:`MixerModule.mix_target`.

``MixerModule`` ``model_config`` keys (the default of a key not given:
:data:`rllib_ff.modules.defaults.MIXER_DEFAULTS`)
-------------------------------------
- ``mixer``: ``"qmix"``, ``"flex_qmix"`` or ``"vdn"``.
- ``n_agents``: int > 0, agent slots ``N`` (required for ``"qmix"`` and ``"flex_qmix"``; for
  ``"flex_qmix"`` also the rows of the state's agent block).
- ``state_dim``: int > 0, ``S`` = ``E * F`` of :func:`state_features` (required for ``"qmix"``).
- ``n_features``, ``n_actions``: ints > 0, ``F`` and ``A`` (required for ``"flex_qmix"``).
- ``n_heads``: int > 0, attention heads of ``"flex_qmix"``'s hypernetworks.
- ``mixing_embed_dim``: int > 0.
- ``hypernet_embed_dim``: int > 0.
- ``hypernet_activation``: ``"abs"`` or ``"softmax"``.
- ``mixer_entities`` (``"flex_qmix"`` only): the entity rows its hypernetworks attend,
  ``"agents"`` (the present agents only, as the reference code computes it: its MPEv2
  envs' ``entity_mask``, which the reference's mixer attends with, marks only living agents
  present, so adversaries, targets and other non-agent entities never reach its mixer, nor
  REFIL's imagined groups there) or ``"all"`` (every present entity row).

Optimizers and a parameter-less VDN module: RLlib's default
``TorchLearner.configure_optimizers_for_module`` builds ``torch.optim.Adam(list(module.parameters()))``
for every module, and torch raises ``ValueError: optimizer got an empty parameter list`` for
a VDN ``MixerModule``. A QMIX learner should therefore override ``configure_optimizers`` (or
``configure_optimizers_for_module``) and register one optimizer over the agent module's and
the mixer's parameters together (or skip modules whose ``parameters()`` is empty);
:attr:`MixerModule.has_parameters` tells which case applies.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from ray.rllib.core.learner.utils import make_target_network
from ray.rllib.core.rl_module.apis import TargetNetworkAPI
from ray.rllib.core.rl_module.torch import TorchRLModule
from ray.rllib.utils.annotations import override
from ray.rllib.utils.typing import NetworkType
from torch import nn

from rllib_ff.modules.defaults import MIXER_DEFAULTS
from rllib_ff.modules.mixing import (
    FLEX_QMIX,
    HYPERNET_ACTIVATIONS,
    MIXER_ENTITIES,
    MIXERS,
    AttentionHyperNet,
    FlexQMixer,
    MixerState,
    QMixer,
    VDNMixer,
    entity_state,
    state_features,
)

# The mixing networks and their constants are re-exported: this module was their home before.
__all__ = [
    "FLEX_QMIX",
    "HYPERNET_ACTIVATIONS",
    "MIXERS",
    "MIXER_ENTITIES",
    "AttentionHyperNet",
    "FlexQMixer",
    "MixerModule",
    "MixerState",
    "QMixer",
    "VDNMixer",
    "entity_state",
    "state_features",
]


def _cfg_int(cfg: Mapping[str, Any], key: str, default: int | None) -> int:
    value = cfg.get(key, default)
    if value is None:
        raise ValueError(f"model_config[{key!r}] is required (an int > 0)")
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ValueError(f"model_config[{key!r}] must be an int > 0, got {value!r}")
    return value


class MixerModule(TorchRLModule, TargetNetworkAPI):
    """Learner-only RLModule holding a :class:`QMixer`, :class:`FlexQMixer` or :class:`VDNMixer` and
    its target copy.

    The observation/action spaces it is built with are not used (pass the agent's). Call
    :meth:`make_target_networks` once after the optimizers are built (the Learner does).
    """

    @override(TorchRLModule)
    def setup(self) -> None:
        cfg: Mapping[str, Any] = self.model_config or {}
        kind = cfg.get("mixer", MIXER_DEFAULTS["mixer"])
        if kind not in MIXERS:
            raise ValueError(f"model_config['mixer'] must be one of {MIXERS}, got {kind!r}")
        activation = cfg.get("hypernet_activation", MIXER_DEFAULTS["hypernet_activation"])
        if activation not in HYPERNET_ACTIVATIONS:
            raise ValueError(
                f"model_config['hypernet_activation'] must be one of {HYPERNET_ACTIVATIONS}, got {activation!r}"
            )
        self.kind: str = kind
        entities = cfg.get("mixer_entities") or MIXER_DEFAULTS["mixer_entities"]
        if entities not in MIXER_ENTITIES:
            raise ValueError(f"model_config['mixer_entities'] must be one of {MIXER_ENTITIES}, got {entities!r}")
        #: The rows ``"flex_qmix"`` attends (``model_config["mixer_entities"]``).
        self.mixer_entities: str = entities
        if kind == FLEX_QMIX:
            n_agents = _cfg_int(cfg, "n_agents", None)
            self.n_actions: int = _cfg_int(cfg, "n_actions", None)
            self.mixer = FlexQMixer(
                n_agents,
                _cfg_int(cfg, "n_features", None) + self.n_actions,
                embed_dim=_cfg_int(cfg, "mixing_embed_dim", MIXER_DEFAULTS["mixing_embed_dim"]),
                hypernet_embed=_cfg_int(cfg, "hypernet_embed_dim", MIXER_DEFAULTS["hypernet_embed_dim"]),
                n_heads=_cfg_int(cfg, "n_heads", MIXER_DEFAULTS["n_heads"]),
                activation=activation,
            )
        elif kind == "qmix":
            self.mixer: nn.Module = QMixer(
                _cfg_int(cfg, "n_agents", None),
                _cfg_int(cfg, "state_dim", None),
                embed_dim=_cfg_int(cfg, "mixing_embed_dim", MIXER_DEFAULTS["mixing_embed_dim"]),
                hypernet_embed=_cfg_int(cfg, "hypernet_embed_dim", MIXER_DEFAULTS["hypernet_embed_dim"]),
                activation=activation,
            )
        else:
            for key in ("n_agents", "state_dim"):  # unused by VDN, but still checked when given
                if cfg.get(key) is not None:
                    _cfg_int(cfg, key, None)
            self.mixer = VDNMixer()

    @property
    def has_parameters(self) -> bool:
        """False for VDN: do not hand this module alone to a torch optimizer (it would raise)."""
        return any(True for _ in self.mixer.parameters())

    def state_input(
        self,
        state: torch.Tensor,
        state_mask: torch.Tensor,
        state_last_action: torch.Tensor,
        agent_present: torch.Tensor,
    ) -> torch.Tensor | MixerState:
        """The mixer's state input ``[B, T, ...]`` from the contract's ``state [B, T, E, F]``,
        ``state_mask``, ``state_last_action [B, T, E]`` and ``agent_present [B, T, n]`` (slot ``k``
        observes the step): :func:`state_features` for QMIX and VDN (which never read the last
        actions), :func:`entity_state` for ``"flex_qmix"``. Index it on the leading axes."""
        if self.kind != FLEX_QMIX:
            return state_features(state, state_mask)
        rows = entity_state(
            state,
            state_mask,
            state_last_action,
            agent_present,
            n_actions=self.n_actions,
            n_agent_rows=self.mixer.n_agents,
        )
        if self.mixer_entities == "agents":  # the reference's: non-agent rows masked out and zeroed
            keep = torch.zeros_like(rows.mask)
            keep[..., : agent_present.shape[-1]] = True  # entity_state's agent rows: one per given slot
            rows = MixerState(rows.rows.masked_fill(~keep.unsqueeze(-1), 0.0), rows.mask & keep)
        return rows

    def imagined_groups(
        self,
        group: torch.Tensor,
        agent_group: torch.Tensor,
        state: torch.Tensor,
        state_mask: torch.Tensor,
        n: int,
    ) -> dict[str, Any]:
        """The group arguments of :meth:`mix_imagined` for REFIL's groups.

        ``group [B, E]`` int (every state slot's group: 0 A, 1 B, -1 neither, i.e. absent at the
        episode's first step; :func:`rllib_ff.qmix.refil.slot_groups`), ``agent_group [B, T, n]``
        bool (the agent is in group A), ``state [B, T, E, F]`` / ``state_mask [B, T, E]`` (the
        steps mixed), ``n`` agent slots. ``"flex_qmix"``: ``group_masks``, the rows (agent slots,
        then the other entities, as :func:`entity_state`) that agent ``i``'s in-group ``w1`` row
        attends (same group as ``i``) and its out-group row attends (the other group), never a row
        or an agent of neither group (the reference's ``Wattnmask_noobs`` / ``Iattnmask_noobs``).
        ``"qmix"``: ``group_states`` (the state restricted to each group's entities, neither group's
        left out) and ``agent_group``. VDN: none.
        """
        if self.kind == "vdn":
            return {}
        group = group.long()
        if self.kind == FLEX_QMIX:
            n_agents = self.mixer.n_agents
            others = group[:, n_agents:]
            if self.mixer_entities == "agents":  # non-agent rows are never attended (state_input)
                others = torch.full_like(others, -1)
            rows = torch.cat([group[:, :n], others], dim=-1)  # [B, R]
            own = group[:, :n, None]
            valid = (own >= 0) & (rows[:, None, :] >= 0)
            same = own == rows[:, None, :]
            return {"group_masks": ((valid & same)[:, None], (valid & ~same)[:, None])}  # [B, 1, n, R]
        present = state_mask != 0
        in_a, in_b = (group == 0)[:, None, :], (group == 1)[:, None, :]
        return {
            "group_states": (state_features(state, present & in_a), state_features(state, present & in_b)),
            "agent_group": agent_group.bool(),
        }

    def mix(
        self, q: torch.Tensor, state: torch.Tensor | MixerState, agent_mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``q [B, T, N]``, ``state`` (:meth:`state_input`), ``agent_mask [B, T, N]`` bool -> ``q_tot [B, T]``."""
        return self.mixer(q, state, agent_mask)

    def mix_imagined(
        self,
        q_in: torch.Tensor,
        q_out: torch.Tensor,
        state: torch.Tensor | MixerState,
        agent_mask: torch.Tensor | None,
        *,
        group_states: tuple[torch.Tensor, torch.Tensor] | None = None,
        agent_group: torch.Tensor | None = None,
        group_masks: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """REFIL's imagined ``q_tot [B, T]`` from the in-group and out-group Qs ``[B, T, N]`` (see
        :meth:`QMixer.forward`, which takes ``group_states`` and ``agent_group``, and
        :meth:`FlexQMixer.forward`, which takes ``group_masks``; VDN sums both over the present
        agents)."""
        q = torch.cat([q_in, q_out], dim=-1)
        if self.kind == "vdn":
            mask = None if agent_mask is None else torch.cat([agent_mask, agent_mask], dim=-1)
            return self.mixer(q, state, mask)
        if self.kind == FLEX_QMIX:
            if group_masks is None:
                raise ValueError("the flex_qmix mixer's imagined mixing needs group_masks")
            return self.mixer(q, state, agent_mask, group_masks=group_masks)
        if group_states is None or agent_group is None:
            raise ValueError("the qmix mixer's imagined mixing needs group_states and agent_group")
        return self.mixer(q, state, agent_mask, group_states=group_states, agent_group=agent_group)

    def mix_target(
        self, q: torch.Tensor, state: torch.Tensor | MixerState, agent_mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Like :meth:`mix` with the target mixer (no gradient)."""
        target = self._require_target()
        with torch.no_grad():
            return target(q, state, agent_mask)

    # ------------------------------------------------------------------ TargetNetworkAPI
    @override(TargetNetworkAPI)
    def make_target_networks(self) -> None:
        self._target_mixer = make_target_network(self.mixer)

    @override(TargetNetworkAPI)
    def get_target_network_pairs(self) -> list[tuple[NetworkType, NetworkType]]:
        return [(self.mixer, self._require_target())]

    @override(TargetNetworkAPI)
    def forward_target(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
        raise NotImplementedError("MixerModule: use mix_target(q, state, agent_mask) instead of forward_target")

    def _require_target(self) -> nn.Module:
        target = getattr(self, "_target_mixer", None)
        if target is None:
            raise RuntimeError("MixerModule has no target mixer: call make_target_networks() first")
        return target

    # ------------------------------------------------------------------ RLModule forward passes
    def _no_forward(self, *args: Any, **kwargs: Any) -> dict[str, Any]:
        raise NotImplementedError(
            "MixerModule is a learner-only module: it computes no actions; call mix()/mix_target() from the learner"
        )

    @override(TorchRLModule)
    def _forward(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
        return self._no_forward()

    @override(TorchRLModule)
    def _forward_inference(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
        return self._no_forward()

    @override(TorchRLModule)
    def _forward_exploration(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
        return self._no_forward()

    @override(TorchRLModule)
    def _forward_train(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
        return self._no_forward()
