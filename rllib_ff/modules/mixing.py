"""The mixing networks of value decomposition (QMIX, VDN, the reference's attention mixer), which
the learner-only :class:`rllib_ff.modules.mixer.MixerModule` wraps.

- :class:`QMixer`: the monotonic hypernetwork mixer of Rashid et al. (2018). Mixing weights
  are produced from the global state and made non-negative (``"abs"``: ``|w|``; ``"softmax"``:
  the first layer's weights are a softmax over the present agents, the final layer's ``|w|``),
  so ``q_tot`` is monotonic in every agent's Q. The final layer is never normalised: the ELU
  hidden layer is bounded below by -1, so convex final weights could not reach the large
  negative team returns of MPEv2 (measured: Q_tot stuck near V(s), the policy degrading).
- :class:`FlexQMixer` (``"flex_qmix"``, the attention backbone's default): the reference code's
  attention-hypernetwork mixer (``flickerfusion305/FlickerFusion``, ``src/modules/mixers/flex_qmix.py``).
  Its input is the state's entity rows (:func:`entity_state`: agent slots first, every row ++ the
  one-hot of its ``state_last_action``), not the flat state. Each of ``w1``, ``b1``, ``w_final``
  and ``V`` is an :class:`AttentionHyperNet`: ``relu(Linear(D, hypernet_embed))`` per row, one
  multi-head attention layer with the agent rows as queries over the present rows (absent agents'
  outputs zeroed), ``Linear(hypernet_embed, embed)``. ``w1 [n, embed]`` is that per agent;
  ``b1``, ``w_final`` its sum over the agents divided by the ``N`` slots (the reference's mean
  over every slot, absent ones zero), ``V`` the same mean also over the embedding. With
  ``"softmax"`` (the reference's ``softmax_mixing_weights``) ``w1`` is a softmax over the
  embedding for every agent and ``w_final`` a softmax over the embedding (so ``q_tot`` is a convex
  combination of ELUs plus ``V``); with ``"abs"``, ``|w|``. ``q_tot = ELU(q @ w1 + b1) @ w_final + V``.
- :class:`VDNMixer`: ``q_tot = sum of the present agents' Q`` (no parameters).
- :func:`state_features`: the masked, flattened global state ``[.., E * F]`` fed to a mixer.

REFIL's imagined mixing (:meth:`MixerModule.mix_imagined`): the ``2N`` inputs are every agent's
in-group and out-group Q. :class:`FlexQMixer` (``group_masks``, as the reference's imagined path):
agent ``i``'s in-group row of ``w1`` attends only the entities of its own group, its out-group row
only those of the other group (entities of neither group, those absent at the episode's first
step, in neither), ``b1``, ``w_final`` and ``V`` are the full state's. :class:`QMixer`
(``group_states`` / ``agent_group``): agent ``i``'s rows of ``w1`` come from the hypernetwork
applied to the state restricted to its own group's entities (in-group Q) and to the other group's
(out-group Q), the bias, final weights and ``V`` from the full state; ``"softmax"`` normalises
``w1`` over all ``2N`` present inputs. No parameter is added: the same hypernetworks mix both.

Absent agents contribute nothing: their Q is zeroed, and (QMIX) their rows of the first mixing
matrix are zeroed, so changing an absent agent's Q never changes ``q_tot`` (FlexQMixer: their
hypernetwork rows are zeroed before the means). Steps in which no
agent is present give a finite ``q_tot`` (the learner's loss masks them out anyway).
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import nn

from rllib_ff.modules.attention_rows import attend_queries

__all__ = [
    "FLEX_QMIX",
    "HYPERNET_ACTIVATIONS",
    "MIXERS",
    "MIXER_ENTITIES",
    "AttentionHyperNet",
    "FlexQMixer",
    "MixerState",
    "QMixer",
    "VDNMixer",
    "entity_state",
    "state_features",
]

#: Allowed ``MixerModule`` ``model_config["mixer_entities"]`` values (the first is the default).
MIXER_ENTITIES = ("agents", "all")
#: Allowed ``MixerModule`` ``model_config["mixer"]`` values.
MIXERS = ("qmix", "vdn", "flex_qmix")
#: The attention-hypernetwork mixer (:class:`FlexQMixer`), the attention backbone's default.
FLEX_QMIX = "flex_qmix"
#: Allowed hypernetwork weight activations.
HYPERNET_ACTIVATIONS = ("abs", "softmax")


def state_features(state: torch.Tensor, state_mask: torch.Tensor) -> torch.Tensor:
    """The mixer's state input: rows with ``state_mask == 0`` zeroed, ``[.., E, F] -> [.., E * F]``."""
    return (state * (state_mask != 0).unsqueeze(-1).to(state.dtype)).flatten(-2)


def _check_mixer_args(activation: str, **sizes: Any) -> None:
    """A mixer's constructor checks: ``activation`` in :data:`HYPERNET_ACTIVATIONS`, every size an int > 0."""
    if activation not in HYPERNET_ACTIVATIONS:
        raise ValueError(f"activation must be one of {HYPERNET_ACTIVATIONS}, got {activation!r}")
    for name, value in sizes.items():
        if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
            raise ValueError(f"{name} must be an int > 0, got {value!r}")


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
        embed_dim: int,
        hypernet_embed: int,
        activation: str,
    ) -> None:
        super().__init__()
        _check_mixer_args(
            activation, n_agents=n_agents, state_dim=state_dim, embed_dim=embed_dim, hypernet_embed=hypernet_embed
        )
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
        # einsum makes them batched GEMMs of one row each, slower forward and backward on CPU.
        hidden = nn.functional.elu((q.unsqueeze(-1) * w1).sum(-2) + b1)
        q_tot = (hidden * w_final).sum(-1) + self.V(state).squeeze(-1)
        return q_tot

    def _w1(self, state: torch.Tensor, n: int) -> torch.Tensor:
        """The first ``n`` agents' rows of the raw first mixing matrix, ``[.., n, embed]``."""
        hyper_in, act, hyper_out = self.hyper_w1
        cols = n * self.embed_dim  # agent-major columns: the first n agents' rows of w1
        w1 = nn.functional.linear(act(hyper_in(state)), hyper_out.weight[:cols], hyper_out.bias[:cols])
        return w1.reshape(*state.shape[:-1], n, self.embed_dim)


class MixerState:
    """The attention mixer's state input: ``rows [.., R, D]`` (the first ``n`` rows the agent slots in
    slot order, then the other entities; ``D = F + A``: features ++ last-action one-hot) and
    ``mask [.., R]`` bool (the row holds a present entity). Indexing applies to the leading axes
    of both (``state[:, :-1]``), as on the flat state tensor of :class:`QMixer`."""

    __slots__ = ("mask", "rows")

    def __init__(self, rows: torch.Tensor, mask: torch.Tensor) -> None:
        if rows.shape[:-1] != mask.shape:
            raise ValueError(f"rows {tuple(rows.shape)} and mask {tuple(mask.shape)} must share their leading axes")
        self.rows, self.mask = rows, mask

    def __getitem__(self, index: Any) -> MixerState:
        return MixerState(self.rows[index], self.mask[index])

    @property
    def shape(self) -> torch.Size:
        """The leading axes."""
        return self.mask.shape[:-1]


def entity_state(
    state: torch.Tensor,
    state_mask: torch.Tensor,
    state_last_action: torch.Tensor,
    agent_present: torch.Tensor,
    *,
    n_actions: int,
    n_agent_rows: int,
) -> MixerState:
    """:class:`FlexQMixer`'s input from the contract's state: ``state [.., E, F]``, ``state_mask
    [.., E]``, ``state_last_action [.., E]`` (-1: none), ``agent_present [.., n]`` bool (agent slot
    ``k`` observes the step); the first ``n_agent_rows`` state rows are the agent block, which holds
    the observing agents in slot order.

    Returns ``n`` agent rows (row ``k``: agent slot ``k``'s state row, zero and masked where the slot
    is absent) and then the ``E - n_agent_rows`` other rows, each row ++ the one-hot of its
    ``state_last_action`` (zeros for -1; absent rows all zero), as the reference code's mixer
    entities (``q_learner._get_mixer_ins``: agents first, their last actions appended).
    """
    present = state_mask != 0
    one_hot = (state_last_action.long().unsqueeze(-1) == torch.arange(n_actions, device=state.device)).to(state.dtype)
    rows = torch.cat([state, one_hot], dim=-1).masked_fill(~present.unsqueeze(-1), 0.0)
    agent_present = agent_present.bool()
    # Agent slot k sits in the agent block's row (number of observing slots before k).
    rank = (agent_present.long().cumsum(-1) - 1).clamp(min=0, max=n_agent_rows - 1)
    agents = rows[..., :n_agent_rows, :].gather(-2, rank.unsqueeze(-1).expand(*rank.shape, rows.shape[-1]))
    agent_mask = agent_present & present[..., :n_agent_rows].gather(-1, rank)
    agents = agents.masked_fill(~agent_mask.unsqueeze(-1), 0.0)
    return MixerState(
        torch.cat([agents, rows[..., n_agent_rows:, :]], dim=-2),
        torch.cat([agent_mask, present[..., n_agent_rows:]], dim=-1),
    )


class AttentionHyperNet(nn.Module):
    """One hypernetwork of :class:`FlexQMixer`, the reference code's ``AttentionHyperNet``
    (``flickerfusion305/FlickerFusion``, ``src/modules/mixers/flex_qmix.py``): ``relu(fc1(row))``
    per entity row; one multi-head attention layer whose queries are the agent rows (bias-free
    ``in_trans`` to ``[q; k; v]``, scaled dot product over the attended rows, an all-masked softmax
    as 0, ``out_trans`` with bias, absent agents' outputs zeroed); ``fc2`` to ``out_dim``, absent
    agents' rows zeroed. Returns ``[.., n, out_dim]``.
    """

    def __init__(self, in_dim: int, embed_dim: int, out_dim: int, n_heads: int) -> None:
        super().__init__()
        if embed_dim % n_heads:
            raise ValueError(f"hypernet_embed ({embed_dim}) must be divisible by n_heads ({n_heads})")
        self.n_heads = n_heads
        self.fc1 = nn.Linear(in_dim, embed_dim)
        self.in_trans = nn.Linear(embed_dim, 3 * embed_dim, bias=False)
        self.out_trans = nn.Linear(embed_dim, embed_dim)
        self.fc2 = nn.Linear(embed_dim, out_dim)

    def forward(
        self, state: MixerState, n: int, attend: torch.Tensor | None = None, *, agent_sum: bool = False
    ) -> torch.Tensor:
        """``state`` rows ``[.., R, D]``, the first ``n`` the agents (queries); ``attend [.., n, R]``
        bool: which rows each agent attends (default: every present row, for present agents).
        Returns ``[.., n, out_dim]``, or with ``agent_sum`` its sum over the agents ``[.., out_dim]``.

        Computed without a key or value per row: the key projection is folded into each query
        (``q_h . W_k,h t_j = (W_k,h^T q_h) . t_j``), the value projection applied after the weighted
        sum of tokens (``sum_j w_hj W_v,h t_j = W_v,h sum_j w_hj t_j``), ``out_trans`` folded into
        ``fc2``, and with ``agent_sum`` the agents summed before those linear maps (exact up to
        float rounding; on the CPU a fraction of the plain products).
        """
        rows, mask = state.rows, state.mask
        lead, (r, dim) = mask.shape[:-1], rows.shape[-2:]
        k = self.fc1.out_features
        heads, d = self.n_heads, k // self.n_heads
        rows = rows.reshape(-1, r, dim)
        m = rows.shape[0]
        agents = mask.reshape(m, r)[:, :n]
        allowed = agents.unsqueeze(-1) & mask.reshape(m, 1, r)
        if attend is not None:
            allowed = allowed & attend.expand(*lead, n, r).reshape(m, n, r)
        # fc1's bias inside its matmul (a constant-1 column), as the agent encoder's rows.
        rows = torch.cat([rows, rows.new_ones(m, r, 1)], dim=-1)
        w_first = torch.cat([self.fc1.weight.T, self.fc1.bias.unsqueeze(0)], dim=0)
        w_q, w_k, w_v = self.in_trans.weight.split(k)
        q = torch.relu(rows[:, :n].reshape(m * n, -1) @ w_first) @ w_q.T  # the agents' queries
        values = attend_queries(
            rows,
            n,
            allowed.reshape(m * n, r),
            w_first,
            q.view(m * n, heads, d),
            w_k.view(heads, d, k) * (1.0 / math.sqrt(d)),
            w_v.view(heads, d, k),
            sum_over=agents if agent_sum else None,  # the present agents' values, summed
        )
        w_out = self.fc2.weight @ self.out_trans.weight  # [out, K]: fc2 after out_trans
        b_out = self.fc2.weight @ self.out_trans.bias + self.fc2.bias
        if agent_sum:
            out = torch.addmm(agents.sum(1, keepdim=True).to(values.dtype) * b_out, values.reshape(m, k), w_out.T)
            return out.reshape(*lead, -1)
        keep = agents.unsqueeze(-1)
        out = torch.addmm(b_out, values.reshape(m * n, k), w_out.T).view(m, n, -1).masked_fill(~keep, 0.0)
        return out.reshape(*lead, n, -1)


class FlexQMixer(nn.Module):
    """The reference code's attention-hypernetwork QMIX mixer (``FlexQMixer``; see the module
    docstring): ``w1 [n, embed]``, ``b1``, ``w_final [embed]`` and ``V`` from four
    :class:`AttentionHyperNet` over the entity rows (:func:`entity_state`); ``b1``, ``w_final``
    and ``V`` average over the ``N`` agent slots (absent slots count as zeros), ``V`` also over
    the embedding.

    Args:
        n_agents: agent slots ``N`` (the mean's divisor).
        entity_dim: ``D`` = state features + actions.
        embed_dim: mixing embedding width (reference ``mixing_embed_dim``).
        hypernet_embed: width of the hypernetworks' tokens and attention (reference ``hypernet_embed``).
        n_heads: attention heads of the hypernetworks (reference ``attn_n_heads``).
        activation: ``"softmax"`` (reference ``softmax_mixing_weights: True``: ``w1`` a softmax over
            the embedding per agent, ``w_final`` over the embedding) or ``"abs"`` (``|w|``).
    """

    def __init__(
        self,
        n_agents: int,
        entity_dim: int,
        *,
        embed_dim: int,
        hypernet_embed: int,
        n_heads: int,
        activation: str,
    ) -> None:
        super().__init__()
        _check_mixer_args(
            activation,
            n_agents=n_agents,
            entity_dim=entity_dim,
            embed_dim=embed_dim,
            hypernet_embed=hypernet_embed,
            n_heads=n_heads,
        )
        self.n_agents = n_agents
        self.embed_dim = embed_dim
        self.activation = activation
        self.hyper_w_1 = AttentionHyperNet(entity_dim, hypernet_embed, embed_dim, n_heads)
        self.hyper_w_final = AttentionHyperNet(entity_dim, hypernet_embed, embed_dim, n_heads)
        self.hyper_b_1 = AttentionHyperNet(entity_dim, hypernet_embed, embed_dim, n_heads)
        self.V = AttentionHyperNet(entity_dim, hypernet_embed, embed_dim, n_heads)

    def _weights(self, w: torch.Tensor) -> torch.Tensor:
        return torch.softmax(w, dim=-1) if self.activation == "softmax" else w.abs()

    def forward(
        self,
        q: torch.Tensor,
        state: MixerState,
        agent_mask: torch.Tensor | None = None,
        *,
        group_masks: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """``q [B, T, n]``, ``state`` (:func:`entity_state`, ``n`` agent rows), ``agent_mask [B, T,
        n]`` bool (the agents whose Q counts; the others' Q is zeroed) ``-> q_tot [B, T]``.

        REFIL's imagined mixing (``group_masks = (in_attend, out_attend)``, each ``[B, T, n, R]``
        bool: the rows agent ``i``'s in-group / out-group ``w1`` row attends): ``q [B, T, 2n]`` holds
        the in-group Qs, then the out-group Qs; ``b1``, ``w_final`` and ``V`` come from the full
        state, as the reference's imagined path.
        """
        n = q.shape[-1] if group_masks is None else q.shape[-1] // 2
        if not 1 <= n <= self.n_agents or (group_masks is not None and q.shape[-1] != 2 * n):
            raise ValueError(f"q has {q.shape[-1]} agents, the mixer was built for {self.n_agents}")
        present = _present(q[..., :n], agent_mask)
        if group_masks is not None:
            present = torch.cat([present, present], dim=-1)
        q = torch.where(present, q, torch.zeros_like(q))
        w1, b1, w_final, v = self.mixing_weights(state, n, group_masks=group_masks)
        hidden = nn.functional.elu((q.unsqueeze(-1) * w1).sum(-2) + b1)
        return (hidden * w_final).sum(-1) + v

    def mixing_weights(
        self, state: MixerState, n: int, *, group_masks: tuple[torch.Tensor, torch.Tensor] | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(w1 [.., n or 2n, embed], b1 [.., embed], w_final [.., embed], V [..])`` of :meth:`forward`
        (``w1`` and ``w_final`` after the activation) for ``n`` agent rows."""
        if state.mask.shape[-1] < n:
            raise ValueError(f"state has {state.mask.shape[-1]} rows, fewer than the {n} agents")
        if group_masks is None:
            w1 = self.hyper_w_1(state, n)
        else:
            w1 = torch.cat([self.hyper_w_1(state, n, attend) for attend in group_masks], dim=-2)
        b1 = self.hyper_b_1(state, n, agent_sum=True) / self.n_agents  # the mean over N slots (absent: 0)
        w_final = self.hyper_w_final(state, n, agent_sum=True) / self.n_agents
        v = self.V(state, n, agent_sum=True).sum(-1) / (self.n_agents * self.embed_dim)
        return self._weights(w1), b1, self._weights(w_final), v
