"""QMIX's configuration: every knob, its default, its checks and the modules it builds
(:class:`QMIXBaseConfig`; the config to use is :class:`rllib_ff.qmix.qmix.QMIXConfig`, this class
with the algorithm class: one file importing the other both ways would be an import cycle).

Training knobs follow RLlib's DQN names where one exists: ``lr``, ``gamma``, ``double_q``,
``grad_clip`` and ``grad_clip_by`` (RLlib's ``clip_gradients``: ``"global_norm"``, the default, over
agent and mixer gradients together; ``"norm"`` per tensor; ``"value"`` elementwise), ``epsilon``
(``[[env_step, value], ...]``, piecewise linear),
``target_network_update_freq`` (in episodes here, as in the paper), ``replay_buffer_config``
(``{"capacity": <episodes>}``), ``train_batch_size`` (episodes per update): these three count whole
episodes where RLlib's count timesteps (:meth:`QMIXBaseConfig.training`). Widths are ints in
``[1, MAX_WIDTH]`` (:data:`rllib_ff.qmix.validation.MAX_WIDTH`). Evaluation
(:meth:`rllib_ff.qmix.qmix.QMIX.evaluate`) counts ``evaluation_duration`` in episodes
(``evaluation_duration_unit="episodes"``, the only unit allowed) and runs on the learner
(``evaluation_num_env_runners=0``, the only value allowed); its result has RLlib's layout.

Defaults are the reference code's (the paper's appendix agrees): RMSprop (alpha 0.99, eps 1e-5), lr
3e-4, gamma 0.99, grad-norm clip 10, target copy every 200 episodes, replay 5000 episodes, batch 32
episodes, 8 updates per sampled batch, reward standardization on, absent agents
``absent_agents="masked"`` (:mod:`rllib_ff.modules.absent_agents`; ``"reference"``: the reference's
QMIX-MLP rule, every agent slot from zero observations, which the MPEv2 defaults of
``tune_configs/defaults/`` set for the MLP backbone), the time limit terminal
(``bootstrap_truncation=False``: an episode's last transition has no bootstrap term, whether it
ended by termination or by truncation at the env's time limit; the reference's pymarl runner marks
the time-limit step terminal, since MPEv2's envs report no ``episode_limit``; ``True`` bootstraps
from the final observation at truncation, the textbook treatment of a time limit that is not part of
the task); the networks' widths (``rnn_input_dim``, the fc before the GRU, ``rnn_hidden_dim``,
``attn_embed_dim``, ``n_heads``, ``mixing_embed_dim``, ``hypernet_embed_dim``) default to
:mod:`rllib_ff.modules.defaults`. ``tune_configs/defaults/`` holds the per-(env, method) values. The
mixer follows the backbone unless set (``mixer=None``): QMIX-MLP the MLP-hypernetwork ``"qmix"``,
QMIX-Attention (and REFIL) the reference's attention-hypernetwork ``"flex_qmix"``
(:class:`rllib_ff.modules.FlexQMixer`); its weight activation follows the mixer unless set
(``hypernet_activation=None``): ``"softmax"`` for ``"flex_qmix"`` (the reference's attention
configs' ``softmax_mixing_weights``), ``"abs"`` otherwise. ``mixer_entities`` (``"flex_qmix"``):
``"agents"`` (default) its hypernetworks attend the present agents' rows only, as the reference
computes it (its MPEv2 envs mark only living agents present in the mask its mixer attends with);
``"all"`` every present entity's row.

REFIL (Iqbal et al. 2021; ``refil_lambda``, attention backbone only, default None = off): every
update also computes each agent's Q with attention restricted to a random group of entities and
to the rest, mixes those imagined Qs and minimises ``(1 - refil_lambda) * TD + refil_lambda *
imagined TD`` (see :mod:`rllib_ff.qmix.refil`); acting and evaluation are unchanged.

FlickerFusion (:meth:`QMIXBaseConfig.flicker_fusion`) puts :class:`rllib_ff.connectors.EntityDropout`
first in the env-to-module pipeline, with the training draw ``train_draw`` and the evaluation rule
``mode``, all from one :class:`rllib_ff.flicker_fusion.FlickerFusionSpec`
(:meth:`QMIXBaseConfig.flicker_fusion_spec`), which the agent module's ``model_config`` stores with
every checkpoint. The training env runners also get the env's ``flicker_fusion_env_config``
entries (MPEv2: the reference's reset-composition weights), never the evaluation envs.

Evaluation envs use the evaluation config's ``env_config``: by default the training one, less
FlickerFusion's training entries, plus the env's ``evaluation_env_config`` entries (MPEv2: the
evaluation entry window; :func:`rllib_ff.contract.evaluation_env_config`); entries given in
``.evaluation(evaluation_config={"env_config": {...}})`` win. ``evaluate(domain=...)`` sets the
env-config key ``"domain"``. Episodes are played by :func:`rllib_ff.rollout.run_episodes`.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from types import MappingProxyType
from typing import Any

from ray._common.deprecation import DEPRECATED_VALUE
from ray.rllib.algorithms.algorithm_config import AlgorithmConfig, NotProvided
from ray.rllib.connectors.common.add_states_from_episodes_to_batch import AddStatesFromEpisodesToBatch
from ray.rllib.connectors.module_to_env.unbatch_to_individual_items import UnBatchToIndividualItems
from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
from ray.rllib.core.rl_module.rl_module import RLModuleSpec
from ray.rllib.utils.annotations import override

from rllib_ff.connectors.entry_state import EntryState
from rllib_ff.connectors.unbatch import UnbatchToIndividualItems
from rllib_ff.contract import EnvInfo, check_spaces, evaluation_env_config, read_env_info
from rllib_ff.env_runner import FreshEpisodeEnvRunner
from rllib_ff.flicker_fusion import MODEL_CONFIG_KEY, FlickerFusionSpec
from rllib_ff.modules import FLEX_QMIX, MixerModule, QMIXAgentModule
from rllib_ff.modules.absent_agents import MODEL_CONFIG_KEY as ABSENT_AGENTS_KEY
from rllib_ff.modules.defaults import AGENT_DEFAULTS, MIXER_DEFAULTS
from rllib_ff.qmix.constants import (
    AGENT_MODULE,
    HYPERNET_ACTIVATIONS,
    MIXER_MODULE,
)
from rllib_ff.qmix.validation import FF_MODES, FF_TRAIN_DRAWS, is_number, validate_qmix

#: The mixer of each backbone when ``QMIXConfig.mixer`` is None: the reference code's (its
#: ``qmix.yaml`` and ``qmix_atten.yaml`` / ``refil.yaml``).
BACKBONE_MIXERS: Mapping[str, str] = MappingProxyType({"mlp": "qmix", "attention": FLEX_QMIX})
#: The mixing-weight activation of a mixer when ``QMIXConfig.hypernet_activation`` is None (others: "abs").
MIXER_ACTIVATIONS: Mapping[str, str] = MappingProxyType({FLEX_QMIX: "softmax"})


def policy_mapping_fn(agent_id: Any, episode: Any = None, **kwargs: Any) -> str:
    """Every agent maps to the one shared agent module (parameter sharing)."""
    return AGENT_MODULE


class QMIXBaseConfig(AlgorithmConfig):
    """QMIX's knobs, their checks and the modules they build (see the module docstring); use
    :class:`rllib_ff.qmix.qmix.QMIXConfig`, which adds the algorithm class."""

    def __init__(self, algo_class: type | None = None) -> None:
        super().__init__(algo_class=algo_class)
        # Runs: one remote runner sampling 8 envs; evaluation builds its own runner.
        # RLlib's runner replays the same episodes at every sample(num_episodes=...): ours seeds
        # every sub-env reset afresh from config.seed.
        self.env_runner_cls = FreshEpisodeEnvRunner
        self.num_env_runners = 1
        self.num_envs_per_env_runner = 8
        self.num_episodes_per_sample = None  # None: num_envs_per_env_runner per runner
        self.overlap_sampling = True  # remote runners sample while the learner updates
        # Discrete actions: nothing to unsquash, and RLlib's piece would deep-copy every action batch.
        self.normalize_actions = False
        # QMIX has no stateful connectors to merge; RLlib's per-iteration state sync would wait
        # behind the in-flight sample on the runner and undo the overlap.
        self._dont_auto_sync_env_runner_states = True
        # Training (RLlib DQN names where one exists).
        self.lr = 3e-4
        self.gamma = 0.99
        self.double_q = True
        self.grad_clip = 10.0
        self.grad_clip_by = "global_norm"
        self.epsilon = [[0, 1.0], [500_000, 0.05]]
        self.target_network_update_freq = 200  # episodes
        self.replay_buffer_config = {"capacity": 5000}  # episodes
        self.train_batch_size = 32  # episodes per update
        self.num_updates_per_iteration = 8  # gradient updates per sampled batch (reference: training_iters)
        self.reward_standardization = True  # z-score the batch's rewards before the TD target
        self.bootstrap_truncation = False  # the time limit is terminal (the reference's TD target)
        self.absent_agents = "masked"  # absent agent slots: "masked" or "reference" (modules/absent_agents.py)
        self.rmsprop_alpha = 0.99
        self.rmsprop_eps = 1e-5
        # Model (the networks' defaults have one home: rllib_ff.modules.defaults).
        self.backbone = AGENT_DEFAULTS["backbone"]
        self.rnn_input_dim = AGENT_DEFAULTS["rnn_input_dim"]  # fc width before the GRU
        self.rnn_hidden_dim = AGENT_DEFAULTS["rnn_hidden_dim"]  # GRU state width
        self.attn_embed_dim = AGENT_DEFAULTS["attn_embed_dim"]  # attention: token / attention width
        self.n_heads = AGENT_DEFAULTS["n_heads"]  # the agent's and flex_qmix's attention heads
        self.mixer: str | None = None  # None: the backbone's (BACKBONE_MIXERS)
        self.mixing_embed_dim = MIXER_DEFAULTS["mixing_embed_dim"]
        self.hypernet_embed_dim = MIXER_DEFAULTS["hypernet_embed_dim"]
        self.hypernet_activation: str | None = None  # None: the mixer's (MIXER_ACTIVATIONS)
        self.mixer_entities = MIXER_DEFAULTS["mixer_entities"]  # flex_qmix: the agent rows only, as the reference
        self.n_train: Mapping[str, int] | Sequence[int] | None = None
        # REFIL (attention only): weight of the imagined TD loss; None = off (plain QMIX).
        self.refil_lambda: float | None = None
        # FlickerFusion (entity dropout in front of the agent network); see flicker_fusion().
        self.flicker_fusion_config: dict[str, Any] = {
            "enabled": False,
            "mode": FF_MODES[0],
            "train_draw": FF_TRAIN_DRAWS[0],
            "n_train": None,
        }
        # Checkpoints: like RLlib's DQN, the replay is not stored unless asked (it is large).
        self.store_buffer_in_checkpoints = False
        # Evaluation: greedy, in the env's evaluation entry window.
        self.evaluation_duration = 15
        self.evaluation_duration_unit = "episodes"
        self.evaluation_config = {"explore": False}
        self.policies = {AGENT_MODULE}
        self.policy_mapping_fn = policy_mapping_fn
        self._env_info: EnvInfo | None = None
        self._env_info_key: str | None = None

    @override(AlgorithmConfig)
    def training(
        self,
        *,
        double_q: bool | None = NotProvided,
        replay_buffer_config: Mapping[str, Any] | None = NotProvided,
        epsilon: Sequence[Sequence[float]] | None = NotProvided,
        target_network_update_freq: int | None = NotProvided,
        num_updates_per_iteration: int | None = NotProvided,
        reward_standardization: bool | None = NotProvided,
        bootstrap_truncation: bool | None = NotProvided,
        absent_agents: str | None = NotProvided,
        num_episodes_per_sample: int | None = NotProvided,
        overlap_sampling: bool | None = NotProvided,
        rmsprop_alpha: float | None = NotProvided,
        rmsprop_eps: float | None = NotProvided,
        backbone: str | None = NotProvided,
        rnn_input_dim: int | None = NotProvided,
        rnn_hidden_dim: int | None = NotProvided,
        attn_embed_dim: int | None = NotProvided,
        n_heads: int | None = NotProvided,
        mixer: str | None = NotProvided,
        mixing_embed_dim: int | None = NotProvided,
        hypernet_embed_dim: int | None = NotProvided,
        hypernet_activation: str | None = NotProvided,
        mixer_entities: str | None = NotProvided,
        n_train: Mapping[str, int] | Sequence[int] | None = NotProvided,
        refil_lambda: float | None = NotProvided,
        store_buffer_in_checkpoints: bool | None = NotProvided,
        **kwargs: Any,
    ) -> QMIXBaseConfig:
        """Set QMIX's knobs (and AlgorithmConfig's: ``lr``, ``gamma``, ``grad_clip``, ``train_batch_size``).

        Three knobs keep RLlib's DQN names but count **whole episodes**, as the paper and the reference
        code do (RLlib's count timesteps): ``train_batch_size`` (episodes per update, default 32),
        ``target_network_update_freq`` (episodes added to the replay between target copies, 200) and
        ``replay_buffer_config={"capacity": ...}`` (episodes held, 5000). :meth:`validate` says so in
        every message about them, refuses a batch larger than the replay and RLlib's timestep batch
        ``train_batch_size_per_learner``.
        """
        super().training(**kwargs)
        for name, value in locals().items():
            if name not in ("self", "kwargs", "__class__") and value is not NotProvided:
                setattr(self, name, dict(value) if name == "replay_buffer_config" else value)
        return self

    def flicker_fusion(
        self,
        *,
        enabled: bool | None = NotProvided,
        mode: str | None = NotProvided,
        train_draw: str | None = NotProvided,
        n_train: Mapping[str, int] | Sequence[int] | None = NotProvided,
    ) -> QMIXBaseConfig:
        """FlickerFusion: an ``EntityDropout`` connector in front of the agent network.

        Args:
            enabled: turn it on (default off: plain QMIX).
            mode: the evaluation rule, ``"domain_aware"`` (DAED, the paper's method: drop the
                excess over ``n_train``) or ``"uniform"`` (the reference's "without DA" ablation:
                one count per episode and type, ``U{0..max(0, n_max - n_train)}``).
            train_draw: ``"episode"`` (default, the reference code: counts drawn once per episode
                from the cap table) or ``"step"`` (the paper's Algorithm 1 text, an ablation: a
                fresh ``U{0..n}`` count every step).
            n_train: in-domain maximum per entity type; default: the env's ``n_train`` attribute.
        """
        for name, value in (("enabled", enabled), ("mode", mode), ("train_draw", train_draw), ("n_train", n_train)):
            if value is not NotProvided:
                self.flicker_fusion_config[name] = value
        return self

    def flicker_fusion_spec(self) -> FlickerFusionSpec | None:
        """FlickerFusion's spec on the configured env (its slot layout, ``N_train`` and cap tables, this
        config's ``mode`` / ``train_draw`` / ``n_train``), None when FlickerFusion is off."""
        return FlickerFusionSpec.build(self.env_info(), self.flicker_fusion_config)

    def ff_layout(self) -> tuple[tuple[int, ...], tuple[int, ...]] | None:
        """``(type_caps, n_train)`` of :meth:`flicker_fusion_spec`, None when FlickerFusion is off."""
        spec = self.flicker_fusion_spec()
        return None if spec is None else (spec.type_caps, spec.n_train)

    def evaluation_obs_transform(self, env: Any) -> Any:
        """FlickerFusion's evaluation-mode dropout (``mode``'s rule) in ``env`` (an evaluation env:
        its domain's ``intra_max``) when FlickerFusion is on, else None (plain QMIX)."""
        spec = self.flicker_fusion_spec()
        return None if spec is None else spec.obs_transform(env, type_names=self.env_info().type_names)

    @override(AlgorithmConfig)
    def build_env_to_module_connector(self, env: Any = None, spaces: Any = None, device: Any = None) -> Any:
        pipeline = super().build_env_to_module_connector(env=env, spaces=spaces, device=device)
        # The agent module acts on one step without a time axis: RLlib's time-rank piece (a
        # per-agent, per-column np.expand_dims, ~15% of the runner's step under a profiler)
        # and its inverse on the way out (which then finds nothing to remove) are not needed.
        if any(type(c).__name__ == "AddTimeDimToBatchAndZeroPad" for c in pipeline.connectors):
            pipeline.remove("AddTimeDimToBatchAndZeroPad")
        spec = self.flicker_fusion_spec()
        if spec is not None:
            # First in the pipeline: it rewrites the episode's latest observation, which the
            # default pieces then batch (so replay holds exactly the dropped view).
            # The runner's env gives its domain's intra_max (the "without DA" evaluation rule's range).
            pipeline.prepend(spec.connector(env, seed=self.seed, type_names=self.env_info().type_names))
        if self.absent_agents == "reference":
            # An agent entering mid-episode starts from the state its slot's GRU reached on zero
            # observations (rllib_ff.modules.absent_agents), not from RLlib's initial state.
            pipeline.insert_after(AddStatesFromEpisodesToBatch, EntryState())
        return pipeline

    @override(AlgorithmConfig)
    def build_module_to_env_connector(self, env: Any = None, spaces: Any = None) -> Any:
        pipeline = super().build_module_to_env_connector(env=env, spaces=spaces)
        # RLlib's piece searches the episode list per item and column; ours gives the same batch in
        # linear time (rllib_ff.connectors.unbatch).
        if any(type(c) is UnBatchToIndividualItems for c in pipeline.connectors):
            pipeline.insert_before(UnBatchToIndividualItems, UnbatchToIndividualItems())
            pipeline.remove(UnBatchToIndividualItems)
        return pipeline

    def _add_flicker_fusion_env_config(self) -> None:
        """FlickerFusion's training envs: the env's ``flicker_fusion_env_config`` entries (unless set)."""
        if self.in_evaluation or not self.flicker_fusion_config.get("enabled"):
            return
        extra = self.env_info().flicker_fusion_env_config
        if any(k not in (self.env_config or {}) for k in extra):
            self.env_config = {**extra, **dict(self.env_config or {})}

    @override(AlgorithmConfig)
    def get_evaluation_config_object(self) -> AlgorithmConfig | None:
        cfg = super().get_evaluation_config_object()
        if isinstance(cfg, QMIXBaseConfig) and self.env is not None:
            given = (self.evaluation_config or {}).get("env_config")
            base = self.env_config if given is None else given
            env_config = evaluation_env_config(
                base, self.env_info(), flicker_fusion=bool(self.flicker_fusion_config.get("enabled"))
            )
            frozen = cfg._is_frozen
            cfg._is_frozen = False
            cfg.env_config = {**env_config, **dict(given or {})}
            cfg._is_frozen = frozen
        return cfg

    @override(AlgorithmConfig)
    def get_state(self) -> dict[str, Any]:
        # RLlib drops every value equal to its DEPRECATED_VALUE (-1), meant for its own retired
        # keys, when it copies a config (build_algo, Algorithm.__init__): a user's lr=-1 would
        # silently become the default. Keep such values, so that validate() refuses them.
        state = super().get_state()
        retired = _retired_keys()
        for key, value in vars(self).items():
            if key not in state and key not in retired and _is_deprecated_value(value):
                state[key] = value
        return state

    # ------------------------------------------------------------------ validation
    @override(AlgorithmConfig)
    def validate(self) -> None:
        # Ours first: RLlib's own checks misreport some bad values (lr=nan: "must be a list of tuples").
        validate_qmix(self)
        self._add_flicker_fusion_env_config()
        self.env_info()  # cached for the final env_config
        super().validate()

    def env_info(self) -> EnvInfo:
        """:class:`EnvInfo` of the configured env (built once per env / env_config / n_train)."""
        key = repr((self.env, sorted((self.env_config or {}).items(), key=str), self.n_train))
        if self._env_info is None or self._env_info_key != key:
            info = read_env_info(self.env, self.env_config, n_train=self.n_train, where="QMIXConfig.env")
            # A cache, not a setting: it may be refreshed on a frozen (built) config.
            object.__setattr__(self, "_env_info", info)
            object.__setattr__(self, "_env_info_key", key)
        return self._env_info

    # ------------------------------------------------------------------ modules
    @override(AlgorithmConfig)
    def get_multi_rl_module_spec(
        self, *, env: Any = None, spaces: Mapping | None = None, inference_only: bool = False, **kwargs: Any
    ) -> MultiRLModuleSpec:
        info = self.env_info()
        obs_space, act_space = info.observation_space, info.action_space
        if spaces and AGENT_MODULE in spaces:
            obs_space, act_space = spaces[AGENT_MODULE]
        check_spaces(obs_space, act_space)
        specs = {
            AGENT_MODULE: RLModuleSpec(
                module_class=QMIXAgentModule,
                observation_space=obs_space,
                action_space=act_space,
                inference_only=inference_only,
                model_config=self.agent_model_config(),
            )
        }
        if not inference_only:
            specs[MIXER_MODULE] = RLModuleSpec(
                module_class=MixerModule,
                observation_space=obs_space,
                action_space=act_space,
                learner_only=True,
                model_config=self.mixer_model_config(),
            )
        return MultiRLModuleSpec(rl_module_specs=specs)

    @override(AlgorithmConfig)
    def get_default_rl_module_spec(self) -> RLModuleSpec:
        return RLModuleSpec(module_class=QMIXAgentModule, model_config=self.agent_model_config())

    def agent_model_config(self) -> dict[str, Any]:
        """The agent module's ``model_config``. The MLP reads ``mlp_rows[l]`` rows of every type block:
        with FlickerFusion the spec's :attr:`~rllib_ff.flicker_fusion.FlickerFusionSpec.mlp_rows`
        (``n_train``, its packed kept rows, the in-domain size; the "without DA" ablation: every
        capacity row), without it every capacity slot (plain QMIX-MLP; absent entities are zero rows)."""
        info = self.env_info()
        spec = self.flicker_fusion_spec()
        return {
            "backbone": self.backbone,
            "rnn_input_dim": self.rnn_input_dim,
            "rnn_hidden_dim": self.rnn_hidden_dim,
            "attn_embed_dim": self.attn_embed_dim,
            "n_heads": self.n_heads,
            "type_caps": list(info.type_caps),
            "n_train": list(info.n_train),
            "mlp_rows": list(info.type_caps) if spec is None else list(spec.mlp_rows),
            MODEL_CONFIG_KEY: None if spec is None else spec.to_dict(),
            ABSENT_AGENTS_KEY: self.absent_agents,
        }

    @property
    def resolved_mixer(self) -> str:
        """The mixer: ``mixer``, or when None the backbone's (:data:`BACKBONE_MIXERS`)."""
        return self.mixer if self.mixer is not None else BACKBONE_MIXERS[self.backbone]

    @property
    def resolved_hypernet_activation(self) -> str:
        """The mixing-weight activation: ``hypernet_activation``, or when None the mixer's
        (:data:`MIXER_ACTIVATIONS`)."""
        if self.hypernet_activation is not None:
            return self.hypernet_activation
        return MIXER_ACTIVATIONS.get(self.resolved_mixer, HYPERNET_ACTIVATIONS[0])

    def mixer_model_config(self) -> dict[str, Any]:
        info = self.env_info()
        mixer = self.resolved_mixer
        if mixer == FLEX_QMIX and info.type_caps[0] != info.n_agents:
            raise ValueError(
                f"QMIXConfig.mixer='{FLEX_QMIX}' needs the state's agent block (type 0: {info.type_caps[0]} rows) "
                f"to have one row per agent id ({info.n_agents})"
            )
        return {
            "mixer": mixer,
            "n_agents": info.n_agents,
            "state_dim": info.n_entities * info.n_features,
            "n_features": info.n_features,
            "n_actions": info.n_actions,
            "n_heads": self.n_heads,
            "mixing_embed_dim": self.mixing_embed_dim,
            "hypernet_embed_dim": self.hypernet_embed_dim,
            "hypernet_activation": self.resolved_hypernet_activation,
            "mixer_entities": self.mixer_entities,
        }

    @override(AlgorithmConfig)
    def get_default_learner_class(self) -> type:
        if self.refil_lambda is not None:  # REFIL's learner adds its imagined loss to QMIX's
            from rllib_ff.qmix.torch.refil_torch_learner import REFILTorchLearner

            return REFILTorchLearner
        from rllib_ff.qmix.torch.qmix_torch_learner import QMIXTorchLearner

        return QMIXTorchLearner

    @property
    def episodes_per_sample(self) -> int:
        """Episodes collected per runner per training step."""
        return self.num_episodes_per_sample or self.num_envs_per_env_runner


def _is_deprecated_value(v: Any) -> bool:
    return is_number(v) and v == DEPRECATED_VALUE


@functools.cache
def _retired_keys() -> frozenset[str]:
    """RLlib's own retired config keys: those a default config holds as DEPRECATED_VALUE."""
    return frozenset(k for k, v in vars(AlgorithmConfig()).items() if _is_deprecated_value(v))
