"""The shared QMIX agent network as an RLlib (new API stack) ``TorchRLModule``.

One :class:`QMIXAgentModule` is shared by all agents (parameter sharing). It reads the
entity-observation dict of the env <-> algorithm contract (``rllib_ff.contract``: ``entities`` ``(E, F)``
rows grouped in fixed blocks of ``type_caps[l]`` rows per entity type, present entities first,
the agent's own row first, zero padding rows; ``entity_mask``; ``last_action``; the attention
backbone also ``entity_last_action``) and outputs one
Q-value per discrete action, through a GRU cell that carries the agent's memory.

``model_config`` keys (the default of a key not given: :data:`rllib_ff.modules.defaults.AGENT_DEFAULTS`)
---------------------
- ``backbone``: ``"mlp"`` or ``"attention"``.
- ``rnn_input_dim``: int > 0, width of the fc layer in front of the GRU.
- ``rnn_hidden_dim``: int > 0, width of the GRU state.
- ``attn_embed_dim``: int > 0, token and attention width (``"attention"`` only).
- ``hidden_dim``: legacy (checkpoints made before the widths were separate): when none of the
  three widths above is given, all three take this value.
- ``type_caps``: list[int], required: the number of rows of every entity-type block of
  ``entities`` (in type order); must sum to ``E``.
- ``mlp_rows``: list[int], one per type (``"mlp"``): the MLP reads the first ``mlp_rows[l]`` rows
  of block ``l`` (``0 <= mlp_rows[l] <= type_caps[l]``, ``mlp_rows[0] >= 1`` since the agent's own
  row is row 0). FlickerFusion gives ``n_train`` (its packed kept rows, the in-domain size); plain
  QMIX gives ``type_caps`` (every capacity slot, zero rows where absent). Default: ``n_train``.
- ``n_train``: list[int], one per type: the in-domain maximum per type, ``1 <= n_train[l] <=
  type_caps[l]`` (required for ``"mlp"`` when ``mlp_rows`` is not given). Ignored by ``"attention"``.
- ``flicker_fusion``: FlickerFusion's spec (``rllib_ff.flicker_fusion.FlickerFusionSpec.to_dict()``)
  or None. The network ignores it; it is stored here so that the checkpoint of the module says
  which dropout its inputs went through (evaluation rebuilds it from here).
- ``n_heads``: int > 0, attention heads (``"attention"`` only); ``attn_embed_dim`` must
  be divisible by it.
- ``relative_features``: removed (the old attention encoder's); a nonzero value is refused.

Unknown keys (e.g. RLlib's ``DefaultModelConfig`` fields merged in by an algorithm config)
are ignored.

Networks
--------
The encoders in front of the GRU are defined in :mod:`rllib_ff.modules.encoders` (``mlp``: the
first ``mlp_rows[l]`` rows of every block flattened with ``last_action``; ``attention``: the
reference code's entity attention, one query per agent); every backbone ends in
``GRUCell(rnn_hidden_dim) -> Linear(A)``. How the attention rows are computed fast (folded
projections, a native kernel) is :mod:`rllib_ff.modules.attention_rows`.

Batches
-------
- ``compute_q_values(batch)`` / ``forward_train`` / ``forward_target``: ``batch[Columns.OBS]``
  is a dict of tensors ``[B, T, ...]``; ``batch[Columns.STATE_IN] = {HIDDEN_STATE: [B, H]}``
  (``H = rnn_hidden_dim``; optional: missing means the initial state); optional ``batch[RESETS]`` ``[B, T]`` bool:
  where True the hidden state is re-initialised to the initial state *before* step ``t``
  (a newly appearing agent starts fresh). Returns ``{QF_PREDS: [B, T, A],
  Columns.STATE_OUT: {HIDDEN_STATE: [B, H]}}``. The per-row encoding runs batched over all
  ``T``; only the GRU is unrolled step by step.
- ``compute_q_values_packed(obs, batch_sizes, target=...)`` (the learner): sequences that all
  start from the initial (zero) state, in ``torch.nn.utils.rnn.PackedSequence`` order (no time
  axis: obs entries ``[M, ...]``; first step 0 of every sequence, longest first, then step 1 of
  the ``batch_sizes[1]`` sequences still running, ...). Returns ``QF_PREDS [M, A]``. Nothing is
  computed for steps outside a sequence, and at step ``t`` the GRU runs on the ``batch_sizes[t]``
  sequences that last that long, so a learner that packs only the steps agents are present
  skips the absent ones (a third of the GRU work in in-domain MPEv2 batches). With autograd
  recording (the learner's live pass) the GRU cell is stepped by
  :func:`rllib_ff.modules.packed_gru.packed_gru`, whose hand-written backward does a fraction of
  autograd's per-step ops; the target pass (no gradient) steps the cell itself.
- ``compute_q_values_packed_with_target(obs, batch_sizes)`` (the learner): the live and the target
  network's Q-values of the same packed sequences, ``{QF_PREDS, QF_TARGET_PREDS}``, each ``[M, A]``
  (the target's without gradient); the two GRU cells step side by side in one unroll.
- ``compute_q_values_imagined_packed(obs, batch_sizes, in_group)`` (REFIL's learner, attention
  only): packed like the above, plus ``in_group [M, E]`` bool (the row's entity and the agent are in
  the same one of the two random groups). Returns ``{QF_PREDS, QF_PREDS_IN, QF_PREDS_OUT}``, each
  ``[M, A]``: the full view and the two imagined views, which are the same network with the
  attended rows narrowed by :func:`imagined_masks` (in-group: the present rows with ``in_group``,
  the own row among them when the agent has a group; out-group: the other present rows, never the
  own row of an agent with a group). The own token stays the query in every view; a view that
  attends no row gives the attention output ``out_trans``'s bias (the reference's all-masked
  softmax turned to 0). The three run as one stacked batch through the encoder and side by side
  through the GRU, each from the initial state.
- ``forward_inference`` / ``forward_exploration`` (env runners): obs ``[B, 1, ...]`` and
  ``STATE_IN`` ``{HIDDEN_STATE: [B, H]}``; returns ``{Columns.ACTIONS: [B, 1] int64,
  Columns.STATE_OUT: {HIDDEN_STATE: [B, H]}}``. The actions keep the time axis because RLlib's
  default module-to-env piece ``RemoveSingleTsTimeRankFromBatch`` squeezes axis 0 of every
  per-agent item of a stateful module (all columns except ``STATE_OUT``). Obs without a time
  axis (``[B, ...]``: QMIX's env runners, which skip RLlib's ``AddTimeDimToBatchAndZeroPad``)
  give actions ``[B]``.

Attention weights (analysis, attention only): after ``record_attention(True)`` every forward pass
keeps its weights, read with ``attention_weights()``: ``[*lead, n_heads, E]`` (``lead`` = the
batch axes of ``entities``), each head summing to 1 over the attended rows, exactly 0 on the
others. They are the weights of the pass that computed the Q-values (no second code path);
``record_attention(False)`` stops and forgets them.

Exploration is epsilon-greedy with ``self.epsilon``, a plain float attribute (not a buffer,
so RLlib's weight sync never overwrites it); set it from the algorithm's schedule.

Target networks (``TargetNetworkAPI``) are created by ``make_target_networks()``, which the
owning Learner calls after building its optimizers (as RLlib's ``DQNLearner.build`` does), so
the frozen copies are never given to an optimizer. They are excluded from inference-only
modules and from ``get_state(inference_only=True)`` (``InferenceOnlyAPI``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import torch
from ray.rllib.algorithms.dqn.dqn_learner import QF_PREDS
from ray.rllib.core.columns import Columns
from ray.rllib.core.learner.utils import make_target_network
from ray.rllib.core.rl_module.apis import InferenceOnlyAPI, QNetAPI, TargetNetworkAPI
from ray.rllib.core.rl_module.torch import TorchRLModule
from ray.rllib.utils.annotations import override
from ray.rllib.utils.typing import NetworkType
from torch import nn

from rllib_ff.contract import Keys, check_n_train
from rllib_ff.modules.defaults import AGENT_DEFAULTS
from rllib_ff.modules.encoders import ATTEND, AttentionEncoder, MLPEncoder, imagined_masks
from rllib_ff.modules.packed_gru import packed_gru, packed_gru_with_frozen

__all__ = [
    "BACKBONES",
    "HIDDEN_STATE",
    "QF_PREDS",
    "QF_PREDS_IN",
    "QF_PREDS_OUT",
    "QF_TARGET_PREDS",
    "RESETS",
    "QMIXAgentModule",
    "imagined_masks",
]

#: Key of the GRU hidden state in ``STATE_IN`` / ``STATE_OUT`` / ``get_initial_state()``.
HIDDEN_STATE = "h"
#: Optional batch key ``[B, T]`` bool: re-initialise the hidden state before step ``t``.
RESETS = "resets"
#: Key of :meth:`QMIXAgentModule.compute_q_values_packed_with_target`: the target network's Q-values.
QF_TARGET_PREDS = "qf_target_preds"
#: Keys of :meth:`QMIXAgentModule.compute_q_values_imagined_packed`: REFIL's in-group / out-group Q-values.
QF_PREDS_IN = "qf_preds_in_group"
QF_PREDS_OUT = "qf_preds_out_group"
#: Allowed ``model_config["backbone"]`` values.
BACKBONES = ("mlp", "attention")

#: A ``model_config`` key of the old attention encoder; refused when set (see ``setup``).
REMOVED_RELATIVE_FEATURES = "relative_features"


def _int_list(cfg: Mapping[str, Any], key: str, *, length: int | None = None) -> list[int]:
    value = cfg.get(key)
    if value is None:
        raise ValueError(f"model_config[{key!r}] is required: a list of ints, one per entity type")
    try:
        out = [int(v) for v in value]
    except TypeError as e:
        raise ValueError(f"model_config[{key!r}] must be a list of ints, got {value!r}") from e
    if any(o != v for o, v in zip(out, value, strict=True)):
        raise ValueError(f"model_config[{key!r}] must be a list of ints, got {value!r}")
    if not out:
        raise ValueError(f"model_config[{key!r}] must not be empty")
    if length is not None and len(out) != length:
        raise ValueError(f"model_config[{key!r}] must have one entry per entity type ({length}), got {value!r}")
    return out


def _positive_int(cfg: Mapping[str, Any], key: str, default: int) -> int:
    value = cfg.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ValueError(f"model_config[{key!r}] must be an int > 0, got {value!r}")
    return value


class QMIXAgentModule(TorchRLModule, QNetAPI, TargetNetworkAPI, InferenceOnlyAPI):
    """Shared recurrent Q-network over entity observations (see the module docstring)."""

    #: Epsilon of epsilon-greedy exploration; a plain attribute (never synced as a weight).
    epsilon: float = 0.0

    @override(TorchRLModule)
    def setup(self) -> None:
        cfg: Mapping[str, Any] = self.model_config or {}
        obs_space = self.observation_space
        if not isinstance(obs_space, gym.spaces.Dict) or Keys.ENTITIES not in obs_space.spaces:
            raise ValueError(
                f"QMIXAgentModule needs a Dict observation space with keys {list(Keys.ALL)}, got {obs_space}"
            )
        if not isinstance(self.action_space, gym.spaces.Discrete):
            raise ValueError(f"QMIXAgentModule needs a Discrete action space, got {self.action_space}")
        n_rows, n_features = (int(d) for d in obs_space[Keys.ENTITIES].shape)
        n_actions = int(self.action_space.n)
        last_action_shape = tuple(obs_space[Keys.LAST_ACTION].shape)
        if last_action_shape != (n_actions,):
            raise ValueError(f"obs {Keys.LAST_ACTION!r} must have shape ({n_actions},), got {last_action_shape}")

        backbone = cfg.get("backbone", AGENT_DEFAULTS["backbone"])
        if backbone not in BACKBONES:
            raise ValueError(f"model_config['backbone'] must be one of {BACKBONES}, got {backbone!r}")
        widths = ("rnn_input_dim", "rnn_hidden_dim", "attn_embed_dim")
        if "hidden_dim" in cfg and not any(k in cfg for k in widths):
            legacy = _positive_int(cfg, "hidden_dim", AGENT_DEFAULTS["rnn_hidden_dim"])
            cfg = {**cfg, **dict.fromkeys(widths, legacy)}
        rnn_input_dim = _positive_int(cfg, "rnn_input_dim", AGENT_DEFAULTS["rnn_input_dim"])
        rnn_hidden_dim = _positive_int(cfg, "rnn_hidden_dim", AGENT_DEFAULTS["rnn_hidden_dim"])
        type_caps = _int_list(cfg, "type_caps")
        if any(c < 1 for c in type_caps) or sum(type_caps) != n_rows:
            raise ValueError(
                f"model_config['type_caps'] must be ints >= 1 summing to the {n_rows} entity rows of the "
                f"observation space, got {type_caps}"
            )

        self.backbone: str = backbone
        self.rnn_input_dim: int = rnn_input_dim
        #: Width of the GRU state (``rnn_hidden_dim``).
        self.hidden_dim: int = rnn_hidden_dim
        self.n_actions: int = n_actions
        self.type_caps: list[int] = type_caps
        self.epsilon = 0.0

        if backbone == "mlp":
            key = "mlp_rows" if cfg.get("mlp_rows") is not None else "n_train"
            mlp_rows = _int_list(cfg, key, length=len(type_caps))
            if key == "n_train":
                check_n_train(mlp_rows, type_caps, where="model_config['n_train']")
            if any(not 0 <= n <= c for n, c in zip(mlp_rows, type_caps, strict=True)) or mlp_rows[0] < 1:
                raise ValueError(
                    f"model_config[{key!r}] must satisfy 0 <= {key}[l] <= type_caps[l] = {type_caps} and "
                    f"{key}[0] >= 1 (the own row), got {mlp_rows}"
                )
            #: Rows the MLP reads per type block.
            self.mlp_rows: list[int] | None = mlp_rows
            offsets = [sum(type_caps[:l]) for l in range(len(type_caps))]
            rows = [o + i for o, n in zip(offsets, mlp_rows, strict=True) for i in range(n)]
            encoder: nn.Module = MLPEncoder(rows, n_features, n_actions, rnn_input_dim)
        else:
            n_heads = _positive_int(cfg, "n_heads", AGENT_DEFAULTS["n_heads"])
            embed_dim = _positive_int(cfg, "attn_embed_dim", AGENT_DEFAULTS["attn_embed_dim"])
            if embed_dim % n_heads:
                raise ValueError(
                    f"model_config['attn_embed_dim'] ({embed_dim}) must be divisible by model_config['n_heads'] "
                    f"({n_heads})"
                )
            if cfg.get(REMOVED_RELATIVE_FEATURES):
                raise ValueError(
                    f"model_config[{REMOVED_RELATIVE_FEATURES!r}]={cfg[REMOVED_RELATIVE_FEATURES]!r}: the attention "
                    "encoder no longer has relative features (it is now the reference code's network, which has "
                    "none); a checkpoint made with them cannot be loaded into it"
                )
            row_actions_shape = (
                tuple(obs_space[Keys.ENTITY_LAST_ACTION].shape) if Keys.ENTITY_LAST_ACTION in obs_space.spaces else None
            )
            if row_actions_shape != (n_rows,):
                raise ValueError(
                    f"the attention backbone needs obs {Keys.ENTITY_LAST_ACTION!r} of shape ({n_rows},), got "
                    f"{row_actions_shape}"
                )
            self.mlp_rows = None
            encoder = AttentionEncoder(n_features, n_actions, embed_dim, rnn_input_dim, n_heads)

        #: The sub-networks: encoder (per step, batched over T), GRU cell, Q head.
        self.nets = nn.ModuleDict(
            {
                "encoder": encoder,
                "gru": nn.GRUCell(rnn_input_dim, rnn_hidden_dim),
                "head": nn.Linear(rnn_hidden_dim, n_actions),
            }
        )

    # ------------------------------------------------------------------ state
    @override(TorchRLModule)
    def get_initial_state(self) -> dict[str, torch.Tensor]:
        return {HIDDEN_STATE: torch.zeros(self.hidden_dim, dtype=torch.float32)}

    # ------------------------------------------------------------------ core unroll
    def _unroll(self, nets: nn.ModuleDict, batch: Mapping[str, Any]) -> dict[str, Any]:
        obs = batch[Columns.OBS]
        entities = obs[Keys.ENTITIES]
        if entities.dim() != 4:
            raise ValueError(f"obs {Keys.ENTITIES!r} must be [B, T, E, F], got shape {tuple(entities.shape)}")
        b, t = entities.shape[:2]

        x = nets["encoder"](*nets["encoder"].inputs(obs))  # [B, T, H], all steps at once
        h0 = torch.zeros(b, self.hidden_dim, dtype=x.dtype, device=x.device)
        state_in = batch.get(Columns.STATE_IN)
        h = h0 if not state_in else state_in[HIDDEN_STATE].to(dtype=x.dtype, device=x.device)
        resets = batch.get(RESETS)
        if resets is not None:
            resets = (resets != 0).to(x.device).unsqueeze(-1)  # [B, T, 1]
        gru = nets["gru"]
        hs = []
        # unbind, not x[:, i]: each slice's backward would zero-fill a full [B, T, H] gradient.
        steps = x.unbind(1)
        reset_steps = resets.unbind(1) if resets is not None else [None] * t
        for xi, ri in zip(steps, reset_steps):
            if ri is not None:
                h = torch.where(ri, h0, h)
            h = gru(xi, h)
            hs.append(h)
        q = nets["head"](torch.stack(hs, dim=1))  # [B, T, A]
        return {QF_PREDS: q, Columns.STATE_OUT: {HIDDEN_STATE: h}}

    def _unroll_packed(
        self, nets: nn.ModuleDict, obs: Mapping[str, torch.Tensor], batch_sizes: Sequence[int], *, copies: int = 1
    ) -> torch.Tensor:
        """``[copies, M, A]`` Q-values; obs rows ``[copies * M, ...]`` are ``copies`` stacked packed batches
        of the same sequences (REFIL's imagined passes), unrolled side by side through one GRU."""
        x = nets["encoder"](*nets["encoder"].inputs(obs))
        m = sum(batch_sizes)
        if x.shape[0] != copies * m:
            raise ValueError(f"packed obs have {x.shape[0]} rows, {copies} x batch_sizes sum to {copies * m}")
        x = x.reshape(copies, m, x.shape[-1])
        gru = nets["gru"]
        if copies == 1 and torch.is_grad_enabled():
            # The learner's live pass: the hand-written backward of rllib_ff.modules.packed_gru.
            return nets["head"](packed_gru(x[0], batch_sizes, gru)).unsqueeze(0)
        h = x.new_zeros(copies, batch_sizes[0] if batch_sizes else 0, self.hidden_dim)
        hs = []
        # split, not slicing: one backward cat instead of a zero-filled [M, H] per step.
        for xi, bs in zip(x.split(list(batch_sizes), dim=1), batch_sizes, strict=True):
            h = gru(xi.reshape(copies * bs, -1), h[:, :bs].reshape(copies * bs, -1)).reshape(copies, bs, -1)
            hs.append(h)
        return nets["head"](torch.cat(hs, dim=1) if hs else x.new_zeros(copies, 0, self.hidden_dim))

    # ------------------------------------------------------------------ QNetAPI
    @override(QNetAPI)
    def compute_q_values(self, batch: dict[str, Any]) -> dict[str, Any]:
        return self._unroll(self.nets, batch)

    def compute_q_values_packed(
        self, obs: Mapping[str, torch.Tensor], batch_sizes: Sequence[int], *, target: bool = False
    ) -> dict[str, torch.Tensor]:
        """Q-values ``{QF_PREDS: [M, A]}`` of packed sequences (see the module docstring).

        Args:
            obs: ``entities [M, E, F]``, ``entity_mask [M, E]``, ``last_action [M, A]`` (the MLP's),
                ``entity_last_action [M, E]`` (the attention backbone's).
            batch_sizes: sequences still running at each step (non-increasing, summing to ``M``).
            target: use the target networks (no gradient).
        """
        if target:
            nets = self._require_targets()
            with torch.no_grad():
                return {QF_PREDS: self._unroll_packed(nets, obs, batch_sizes)[0]}
        return {QF_PREDS: self._unroll_packed(self.nets, obs, batch_sizes)[0]}

    def compute_q_values_packed_with_target(
        self, obs: Mapping[str, torch.Tensor], batch_sizes: Sequence[int]
    ) -> dict[str, torch.Tensor]:
        """Live and target Q-values of the same packed sequences in one unroll: ``{QF_PREDS: [M, A],
        QF_TARGET_PREDS: [M, A]}``, equal to :meth:`compute_q_values_packed` with ``target=False`` and
        with ``target=True`` (the target's without gradient).

        Each network encodes the rows itself; the two GRU cells step side by side through the same
        per-step ops (:func:`rllib_ff.modules.packed_gru.packed_gru_with_frozen`), so the target's
        unroll adds its GEMMs but no per-step ops.
        """
        target = self._require_targets()
        # The encoders' weight-free part (row selection, packing, layout) once for both networks.
        prepared = self.nets["encoder"].prepare(*self.nets["encoder"].inputs(obs))
        x = self.nets["encoder"].encode(prepared)
        with torch.no_grad():
            x_target = target["encoder"].encode(prepared)
        # packed_gru_with_frozen checks that the rows match batch_sizes.
        h, h_target = packed_gru_with_frozen(x, batch_sizes, self.nets["gru"], x_target, target["gru"])
        with torch.no_grad():
            q_target = target["head"](h_target)
        return {QF_PREDS: self.nets["head"](h), QF_TARGET_PREDS: q_target}

    def compute_q_values_imagined_packed(
        self, obs: Mapping[str, torch.Tensor], batch_sizes: Sequence[int], in_group: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """REFIL: Q-values of the full view and of the two imagined views, ``{QF_PREDS, QF_PREDS_IN,
        QF_PREDS_OUT}``, each ``[M, A]`` (packed order as :meth:`compute_q_values_packed`).

        ``in_group [M, E]`` bool: the row's entity is in the agent's own group. The three views differ
        only in the attention mask (:func:`imagined_masks`); they run as one stacked batch through
        the live networks, each view's GRU from the initial state.
        """
        if self.backbone != "attention":
            raise ValueError(f"imagined Q-values need the attention backbone, this module has {self.backbone!r}")
        mask = obs[Keys.ENTITY_MASK] != 0
        in_mask, out_mask = imagined_masks(mask, in_group)
        full = mask.clone()
        full[:, 0] = True  # the full view: as compute_q_values_packed
        stacked = {
            Keys.ENTITIES: obs[Keys.ENTITIES].repeat(3, 1, 1),
            Keys.ENTITY_MASK: obs[Keys.ENTITY_MASK].repeat(3, 1),
            Keys.ENTITY_LAST_ACTION: obs[Keys.ENTITY_LAST_ACTION].repeat(3, 1),
            ATTEND: torch.cat([full, in_mask, out_mask]),
        }
        q, q_in, q_out = self._unroll_packed(self.nets, stacked, batch_sizes, copies=3)
        return {QF_PREDS: q, QF_PREDS_IN: q_in, QF_PREDS_OUT: q_out}

    def record_attention(self, on: bool = True) -> None:
        """Keep (``on``) or stop keeping the attention weights of every forward pass (analysis only;
        attention backbone); read them with :meth:`attention_weights`."""
        encoder = self._attention_encoder()
        encoder.record_weights = on
        encoder.weights = None

    def attention_weights(self) -> torch.Tensor | None:
        """``[*lead, n_heads, E]`` attention weights of the last forward pass while recording (each head
        sums to 1 over the attended rows, 0 elsewhere); None before one."""
        return self._attention_encoder().weights

    def _attention_encoder(self) -> AttentionEncoder:
        encoder = self.nets["encoder"]
        if not isinstance(encoder, AttentionEncoder):
            raise ValueError(f"attention weights need the attention backbone, this module has {self.backbone!r}")
        return encoder

    # ------------------------------------------------------------------ forward passes
    def _act_q(self, batch: dict[str, Any]) -> tuple[dict[str, Any], bool]:
        """``compute_q_values`` for acting; obs without a time axis (``[B, ...]``) get one of 1."""
        obs = batch[Columns.OBS]
        squeeze = obs[Keys.ENTITIES].dim() == 3
        if squeeze:
            batch = {**batch, Columns.OBS: {k: v.unsqueeze(1) for k, v in obs.items()}}
        return self.compute_q_values(batch), squeeze

    @override(TorchRLModule)
    def _forward_inference(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
        with torch.no_grad():
            out, squeeze = self._act_q(batch)
        actions = out[QF_PREDS].argmax(dim=-1)
        return {Columns.ACTIONS: actions[:, 0] if squeeze else actions, Columns.STATE_OUT: out[Columns.STATE_OUT]}

    @override(TorchRLModule)
    def _forward_exploration(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
        with torch.no_grad():
            out, squeeze = self._act_q(batch)
            q = out[QF_PREDS][:, 0] if squeeze else out[QF_PREDS]
            actions = q.argmax(dim=-1)
            eps = float(self.epsilon)
            if eps > 0.0:
                random_actions = torch.randint(0, self.n_actions, actions.shape, device=q.device)
                explore = torch.rand(actions.shape, device=q.device) < eps
                actions = torch.where(explore, random_actions, actions)
        return {Columns.ACTIONS: actions, Columns.STATE_OUT: out[Columns.STATE_OUT]}

    @override(TorchRLModule)
    def _forward_train(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
        return self.compute_q_values(batch)

    # ------------------------------------------------------------------ TargetNetworkAPI
    @override(TargetNetworkAPI)
    def make_target_networks(self) -> None:
        self._target_nets = nn.ModuleDict({name: make_target_network(net) for name, net in self.nets.items()})

    @override(TargetNetworkAPI)
    def get_target_network_pairs(self) -> list[tuple[NetworkType, NetworkType]]:
        target = self._require_targets()
        return [(self.nets[name], target[name]) for name in self.nets]

    @override(TargetNetworkAPI)
    def forward_target(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
        target = self._require_targets()
        with torch.no_grad():
            return self._unroll(target, batch)

    def _require_targets(self) -> nn.ModuleDict:
        target = getattr(self, "_target_nets", None)
        if target is None:
            raise RuntimeError(
                "QMIXAgentModule has no target networks: call make_target_networks() first (the Learner does "
                "this in build())"
            )
        return target

    # ------------------------------------------------------------------ InferenceOnlyAPI
    @override(InferenceOnlyAPI)
    def get_non_inference_attributes(self) -> list[str]:
        return ["_target_nets"]
