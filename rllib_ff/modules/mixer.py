"""Value-decomposition mixers (QMIX, VDN) and the learner-only mixer ``RLModule``.

- :class:`QMixer`: the monotonic hypernetwork mixer of Rashid et al. (2018). Mixing weights
  are produced from the global state and made non-negative (``"abs"``: ``|w|``; ``"softmax"``:
  the first layer's weights are a softmax over the present agents, the final layer's ``|w|``),
  so ``q_tot`` is monotonic in every agent's Q. The final layer is never normalised: the ELU
  hidden layer is bounded below by -1, so convex final weights could not reach the large
  negative team returns of MPEv2 (measured: Q_tot stuck near V(s), the policy degrading).
- :class:`VDNMixer`: ``q_tot = sum of the present agents' Q`` (no parameters).
- :func:`state_features`: the masked, flattened global state ``[.., E * F]`` fed to a mixer.
- :class:`MixerModule`: a ``TorchRLModule`` wrapping one of the mixers plus a target copy. It
  is meant to be a ``learner_only`` module in the algorithm's ``MultiRLModuleSpec`` (env
  runners never build it), so its ``_forward*`` methods are not implemented; the learner calls
  :meth:`MixerModule.mix` / :meth:`MixerModule.mix_target`.

REFIL's imagined mixing (:meth:`MixerModule.mix_imagined`, the ``group_states`` /
``agent_group`` arguments of :meth:`QMixer.forward`): the ``2N`` inputs are every agent's in-group
and out-group Q; agent ``i``'s rows of ``w1`` come from the hypernetwork applied to the state
restricted to its own group's entities (in-group Q) and to the other group's (out-group Q), the
bias, final weights and ``V`` from the full state; ``"softmax"`` normalises ``w1`` over all ``2N``
present inputs. No parameter is added: the same hypernetworks mix both.

Absent agents contribute nothing: their Q is zeroed, and (QMIX) their rows of the first mixing
matrix are zeroed, so changing an absent agent's Q never changes ``q_tot``. Steps in which no
agent is present give a finite ``q_tot`` (the learner's loss masks them out anyway).

``MixerModule`` ``model_config`` keys
-------------------------------------
- ``mixer``: ``"qmix"`` (default) or ``"vdn"``.
- ``n_agents``: int > 0, agent slots ``N`` (required for ``"qmix"``).
- ``state_dim``: int > 0, ``S`` = ``E * F`` of :func:`state_features` (required for ``"qmix"``).
- ``mixing_embed_dim``: int > 0 (default 32).
- ``hypernet_embed_dim``: int > 0 (default 128).
- ``hypernet_activation``: ``"abs"`` (default) or ``"softmax"``.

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

__all__ = [
    "HYPERNET_ACTIVATIONS",
    "MIXERS",
    "MixerModule",
    "QMixer",
    "VDNMixer",
    "state_features",
]

#: Allowed ``MixerModule`` ``model_config["mixer"]`` values.
MIXERS = ("qmix", "vdn")
#: Allowed hypernetwork weight activations.
HYPERNET_ACTIVATIONS = ("abs", "softmax")


def state_features(state: torch.Tensor, state_mask: torch.Tensor) -> torch.Tensor:
    """The mixer's state input: rows with ``state_mask == 0`` zeroed, ``[.., E, F] -> [.., E * F]``."""
    return (state * (state_mask != 0).unsqueeze(-1).to(state.dtype)).flatten(-2)


def _present(q: torch.Tensor, agent_mask: torch.Tensor | None) -> torch.Tensor:
    if agent_mask is None:
        return torch.ones_like(q, dtype=torch.bool)
    if agent_mask.shape != q.shape:
        raise ValueError(f"agent_mask shape {tuple(agent_mask.shape)} must equal q shape {tuple(q.shape)}")
    return agent_mask != 0


class VDNMixer(nn.Module):
    """``q_tot = sum_i mask_i * q_i`` (Sunehag et al. 2018); no parameters."""

    def forward(
        self, q: torch.Tensor, state: torch.Tensor | None = None, agent_mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``q [B, T, N]`` (``state`` unused) ``-> q_tot [B, T]``."""
        present = _present(q, agent_mask)
        return torch.where(present, q, torch.zeros_like(q)).sum(dim=-1)


class QMixer(nn.Module):
    """Monotonic hypernetwork mixer (QMIX).

    ``hidden = ELU(q @ w1 + b1)``, ``q_tot = hidden @ w_final + V(s)`` with ``w1 [N, embed]``,
    ``w_final [embed, 1]`` produced by 2-layer hypernetworks from the state and made
    non-negative by ``activation``; ``b1 = Linear(S, embed)(s)``; ``V = Linear -> ReLU -> Linear``.

    Args:
        n_agents: agent slots ``N``.
        state_dim: state features ``S``.
        embed_dim: mixing embedding width.
        hypernet_embed: hidden width of the weight hypernetworks.
        activation: ``"abs"`` (``|w|``) or ``"softmax"`` (``w1``: softmax over the present
            agents; ``w_final``: ``|w|``).
    """

    def __init__(
        self,
        n_agents: int,
        state_dim: int,
        *,
        embed_dim: int = 32,
        hypernet_embed: int = 128,
        activation: str = "abs",
    ) -> None:
        super().__init__()
        if activation not in HYPERNET_ACTIVATIONS:
            raise ValueError(f"activation must be one of {HYPERNET_ACTIVATIONS}, got {activation!r}")
        for name, value in (
            ("n_agents", n_agents),
            ("state_dim", state_dim),
            ("embed_dim", embed_dim),
            ("hypernet_embed", hypernet_embed),
        ):
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise ValueError(f"{name} must be an int > 0, got {value!r}")
        self.n_agents = n_agents
        self.state_dim = state_dim
        self.embed_dim = embed_dim
        self.activation = activation
        self.hyper_w1 = nn.Sequential(
            nn.Linear(state_dim, hypernet_embed), nn.ReLU(), nn.Linear(hypernet_embed, n_agents * embed_dim)
        )
        self.hyper_b1 = nn.Linear(state_dim, embed_dim)
        self.hyper_w_final = nn.Sequential(
            nn.Linear(state_dim, hypernet_embed), nn.ReLU(), nn.Linear(hypernet_embed, embed_dim)
        )
        self.V = nn.Sequential(nn.Linear(state_dim, embed_dim), nn.ReLU(), nn.Linear(embed_dim, 1))

    def forward(
        self,
        q: torch.Tensor,
        state: torch.Tensor,
        agent_mask: torch.Tensor | None = None,
        *,
        group_states: tuple[torch.Tensor, torch.Tensor] | None = None,
        agent_group: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``q [B, T, n]``, ``state [B, T, S]``, ``agent_mask [B, T, n]`` bool ``-> q_tot [B, T]``.

        ``n <= N``: the first ``n`` agent slots; the rest count as absent (their rows of ``w1``
        are not computed: the same ``q_tot`` and gradients as with ``N`` slots, absent ones
        padded, for less work).

        REFIL's imagined mixing (``group_states`` given): ``q [B, T, 2n]`` holds the agents'
        in-group Qs, then their out-group Qs, ``agent_mask`` stays ``[B, T, n]``; ``group_states =
        (state_a, state_b)`` are ``state`` restricted to the entities of group A / B and
        ``agent_group [B, T, n]`` bool is True for agents in group A. Agent ``i``'s in-group row of
        ``w1`` comes from its own group's state, its out-group row from the other group's (the
        hypernetwork sees what the imagined Q saw); ``b1``, ``w_final`` and ``V`` from the full state.
        """
        n = q.shape[-1] if group_states is None else q.shape[-1] // 2
        if not 1 <= n <= self.n_agents or (group_states is not None and q.shape[-1] != 2 * n):
            raise ValueError(f"q has {q.shape[-1]} agents, the mixer was built for {self.n_agents}")
        if state.shape[-1] != self.state_dim:
            raise ValueError(f"state has {state.shape[-1]} features, the mixer was built for {self.state_dim}")
        present = _present(q[..., :n], agent_mask)
        if group_states is None:
            w1 = self._w1(state, n)
        else:
            if agent_group is None:
                raise ValueError("imagined mixing needs agent_group (True: the agent is in group A)")
            w1_a, w1_b = (self._w1(s, n) for s in group_states)
            g = agent_group.bool().unsqueeze(-1)
            w1 = torch.cat([torch.where(g, w1_a, w1_b), torch.where(g, w1_b, w1_a)], dim=-2)
            present = torch.cat([present, present], dim=-1)
        q = torch.where(present, q, torch.zeros_like(q))
        keep = present.unsqueeze(-1).to(q.dtype)  # [.., n, 1]
        w_final = self.hyper_w_final(state)  # [.., embed]
        if self.activation == "abs":
            w1 = w1.abs()
            w_final = w_final.abs()
        else:
            # A finite fill (not -inf) keeps all-absent steps (and their gradients) NaN-free;
            # exp(min - max) underflows to exactly 0 whenever one agent is present.
            w1 = w1.masked_fill(~present.unsqueeze(-1), torch.finfo(w1.dtype).min).softmax(dim=-2)
            w_final = w_final.abs()
        w1 = w1 * keep  # absent agents' rows contribute nothing

        b1 = self.hyper_b1(state)  # [.., embed]
        # Per-step products of a few agents by embed (and embed by 1) as broadcast multiply-sums:
        # einsum makes them batched GEMMs of one row each, ~2x slower forward and backward on CPU.
        hidden = nn.functional.elu((q.unsqueeze(-1) * w1).sum(-2) + b1)
        q_tot = (hidden * w_final).sum(-1) + self.V(state).squeeze(-1)
        return q_tot

    def _w1(self, state: torch.Tensor, n: int) -> torch.Tensor:
        """The first ``n`` agents' rows of the raw first mixing matrix, ``[.., n, embed]``."""
        hyper_in, act, hyper_out = self.hyper_w1
        cols = n * self.embed_dim  # agent-major columns: the first n agents' rows of w1
        w1 = nn.functional.linear(act(hyper_in(state)), hyper_out.weight[:cols], hyper_out.bias[:cols])
        return w1.reshape(*state.shape[:-1], n, self.embed_dim)


def _cfg_int(cfg: Mapping[str, Any], key: str, default: int | None) -> int:
    value = cfg.get(key, default)
    if value is None:
        raise ValueError(f"model_config[{key!r}] is required (an int > 0)")
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ValueError(f"model_config[{key!r}] must be an int > 0, got {value!r}")
    return value


class MixerModule(TorchRLModule, TargetNetworkAPI):
    """Learner-only RLModule holding a :class:`QMixer` or :class:`VDNMixer` and its target copy.

    The observation/action spaces it is built with are not used (pass the agent's). Call
    :meth:`make_target_networks` once after the optimizers are built (the Learner does).
    """

    @override(TorchRLModule)
    def setup(self) -> None:
        cfg: Mapping[str, Any] = self.model_config or {}
        kind = cfg.get("mixer", "qmix")
        if kind not in MIXERS:
            raise ValueError(f"model_config['mixer'] must be one of {MIXERS}, got {kind!r}")
        activation = cfg.get("hypernet_activation", "abs")
        if activation not in HYPERNET_ACTIVATIONS:
            raise ValueError(
                f"model_config['hypernet_activation'] must be one of {HYPERNET_ACTIVATIONS}, got {activation!r}"
            )
        self.kind: str = kind
        if kind == "qmix":
            self.mixer: nn.Module = QMixer(
                _cfg_int(cfg, "n_agents", None),
                _cfg_int(cfg, "state_dim", None),
                embed_dim=_cfg_int(cfg, "mixing_embed_dim", 32),
                hypernet_embed=_cfg_int(cfg, "hypernet_embed_dim", 128),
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

    def mix(self, q: torch.Tensor, state: torch.Tensor, agent_mask: torch.Tensor | None = None) -> torch.Tensor:
        """``q [B, T, N]``, ``state [B, T, S]``, ``agent_mask [B, T, N]`` bool -> ``q_tot [B, T]``."""
        return self.mixer(q, state, agent_mask)

    def mix_imagined(
        self,
        q_in: torch.Tensor,
        q_out: torch.Tensor,
        state: torch.Tensor,
        agent_mask: torch.Tensor | None,
        *,
        group_states: tuple[torch.Tensor, torch.Tensor],
        agent_group: torch.Tensor,
    ) -> torch.Tensor:
        """REFIL's imagined ``q_tot [B, T]`` from the in-group and out-group Qs ``[B, T, N]`` (see
        :meth:`QMixer.forward`; VDN sums both over the present agents)."""
        q = torch.cat([q_in, q_out], dim=-1)
        if self.kind == "vdn":
            mask = None if agent_mask is None else torch.cat([agent_mask, agent_mask], dim=-1)
            return self.mixer(q, state, mask)
        return self.mixer(q, state, agent_mask, group_states=group_states, agent_group=agent_group)

    def mix_target(self, q: torch.Tensor, state: torch.Tensor, agent_mask: torch.Tensor | None = None) -> torch.Tensor:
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
