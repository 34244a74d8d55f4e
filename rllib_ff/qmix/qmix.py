"""QMIX (Rashid et al. 2018) on RLlib's new API stack, over a dynamic agent set.

``QMIXConfig().environment(env_id).env_runners(...).training(...)``, then ``config.build_algo()``,
``algo.train()``, ``algo.evaluate()``, for any env that follows the env contract of
:mod:`rllib_ff.contract` (``env_id`` registered with ``ray.tune.register_env``, or the env class;
``import rllib_ff`` registers the benchmark's envs).

One shared agent RLModule (``AGENT_MODULE``: MLP or attention backbone with a GRU) acts for
every agent; the mixer (``MIXER_MODULE``) is a learner-only module. Each ``training_step``:

1. samples whole episodes on the env runner(s) with epsilon-greedy exploration, converts each
   finished ``MultiAgentEpisode`` once into time-aligned joint arrays *on the runner* and ships
   only numpy arrays back;
2. adds them to the episode replay (capacity in episodes);
3. once the replay holds ``train_batch_size`` episodes, runs ``num_updates_per_iteration``
   (default 8, the reference's ``training_iters``) updates on batches of ``train_batch_size``
   episodes (rewards z-scored over the batch when ``reward_standardization``, double-Q 1-step TD,
   the time limit terminal unless ``bootstrap_truncation``, RMSprop, gradient clipping), then
   calls the learner's ``after_gradient_based_update``, which copies the target networks every
   ``target_network_update_freq`` episodes;
4. broadcasts the new weights and the scheduled epsilon.

Training knobs follow RLlib's DQN names where one exists: ``lr``, ``gamma``, ``double_q``,
``grad_clip`` and ``grad_clip_by`` (RLlib's ``clip_gradients``: ``"global_norm"``, the default, over
agent and mixer gradients together; ``"norm"`` per tensor; ``"value"`` elementwise), ``epsilon``
(``[[env_step, value], ...]``, piecewise linear),
``target_network_update_freq`` (in episodes here, as in the paper), ``replay_buffer_config``
(``{"capacity": <episodes>}``), ``train_batch_size`` (episodes per update): these three count whole
episodes where RLlib's count timesteps (:meth:`QMIXConfig.training`). Widths are ints in ``[1,
MAX_WIDTH]``. Evaluation (:meth:`QMIX.evaluate`) counts ``evaluation_duration`` in episodes
(``evaluation_duration_unit="episodes"``, the only unit allowed) and runs on the learner
(``evaluation_num_env_runners=0``, the only value allowed); its result has RLlib's layout.

Defaults are the reference code's (the paper's appendix agrees): RMSprop (alpha 0.99, eps 1e-5),
lr 3e-4, gamma 0.99, grad-norm clip 10, target copy every 200 episodes, replay 5000 episodes,
batch 32 episodes, 8 updates per sampled batch, reward standardization on, absent agents
``absent_agents="masked"`` (:mod:`rllib_ff.modules.absent_agents`; ``"reference"``: the
reference's QMIX-MLP rule, every agent slot from zero observations, which the MPEv2 defaults of
``tune_configs/defaults/`` set for the MLP backbone), the time limit
terminal (``bootstrap_truncation=False``: an episode's last transition has no bootstrap term,
whether it ended by termination or by truncation at the env's time limit; the reference's
pymarl runner marks the time-limit step terminal, since MPEv2's envs report no
``episode_limit``; ``True`` bootstraps from the final observation at truncation, the textbook
treatment of a time limit that is not part of the task); agent widths
``rnn_input_dim`` (fc before the GRU) and ``rnn_hidden_dim`` (GRU), attention embed 128 with 4
heads; mixer embed 32, hypernet embed 128. ``tune_configs/defaults/`` holds the per-(env, method)
values. The mixer follows the backbone unless set (``mixer=None``): QMIX-MLP the MLP-hypernetwork
``"qmix"``, QMIX-Attention (and REFIL) the reference's attention-hypernetwork ``"flex_qmix"``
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

FlickerFusion (:meth:`QMIXConfig.flicker_fusion`) puts :class:`rllib_ff.connectors.EntityDropout`
first in the env-to-module pipeline, with the training draw ``train_draw`` and the evaluation rule
``mode``, all from one :class:`rllib_ff.flicker_fusion.FlickerFusionSpec`
(:meth:`QMIXConfig.flicker_fusion_spec`), which the agent module's ``model_config`` stores with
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
import math
from collections.abc import Mapping, Sequence
from types import MappingProxyType
from typing import Any

import numpy as np
from ray._common.deprecation import DEPRECATED_VALUE
from ray.rllib.algorithms.algorithm import Algorithm
from ray.rllib.algorithms.algorithm_config import AlgorithmConfig, NotProvided
from ray.rllib.connectors.common.add_states_from_episodes_to_batch import AddStatesFromEpisodesToBatch
from ray.rllib.connectors.module_to_env.unbatch_to_individual_items import UnBatchToIndividualItems
from ray.rllib.core import COMPONENT_ENV_RUNNER
from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
from ray.rllib.core.rl_module.rl_module import RLModuleSpec
from ray.rllib.utils.annotations import override
from ray.rllib.utils.metrics import (
    ENV_RUNNER_RESULTS,
    ENV_RUNNER_SAMPLING_TIMER,
    EPISODE_RETURN_MEAN,
    LEARNER_RESULTS,
    LEARNER_UPDATE_TIMER,
    NUM_ENV_STEPS_SAMPLED_LIFETIME,
    NUM_EPISODES,
    NUM_EPISODES_LIFETIME,
    SYNCH_WORKER_WEIGHTS_TIMER,
    TIMERS,
)

from rllib_ff.connectors.entity_dropout import MODES, TRAIN_DRAWS
from rllib_ff.connectors.entry_state import EntryState
from rllib_ff.connectors.unbatch import UnbatchToIndividualItems
from rllib_ff.contract import EnvInfo, check_spaces, evaluation_env_config, inspect_env, make_env
from rllib_ff.env_runner import FreshEpisodeEnvRunner, root_entropy, sync_reset_seeds
from rllib_ff.flicker_fusion import MODEL_CONFIG_KEY, SETTINGS, FlickerFusionSpec
from rllib_ff.modules import FLEX_QMIX, MixerModule, QMIXAgentModule
from rllib_ff.modules.absent_agents import ABSENT_AGENTS
from rllib_ff.modules.absent_agents import MODEL_CONFIG_KEY as ABSENT_AGENTS_KEY
from rllib_ff.modules.mixer import MIXER_ENTITIES
from rllib_ff.qmix.constants import (
    AGENT_MODULE,
    BACKBONES,
    EPSILON,
    HYPERNET_ACTIVATIONS,
    LEARNER_TIME_S,
    LEARNER_UPDATE_TIMES_S,
    MIXER_MODULE,
    MIXERS,
    NUM_GRADIENT_UPDATES_LIFETIME,
    NUM_TARGET_UPDATES,
    REPLAY_EPISODES,
    REPLAY_SAMPLE_TIME_S,
    SAMPLE_WAIT_TIME_S,
    TEAM_RETURN_MEAN,
    TEAM_RETURN_STD,
    WEIGHT_SYNC_TIME_S,
)
from rllib_ff.qmix.episodes import episode_to_arrays, team_return
from rllib_ff.qmix.refil import LAMBDA_RANGE as REFIL_LAMBDA_RANGE
from rllib_ff.qmix.replay import EpisodeReplayBuffer
from rllib_ff.rollout import EVAL_SEED_OFFSET, RecurrentModulePolicy, evaluation_seed, run_episodes

#: The mixer of each backbone when ``QMIXConfig.mixer`` is None: the reference code's (its
#: ``qmix.yaml`` and ``qmix_atten.yaml`` / ``refil.yaml``).
BACKBONE_MIXERS: Mapping[str, str] = MappingProxyType({"mlp": "qmix", "attention": FLEX_QMIX})
#: The mixing-weight activation of a mixer when ``QMIXConfig.hypernet_activation`` is None (others: "abs").
MIXER_ACTIVATIONS: Mapping[str, str] = MappingProxyType({FLEX_QMIX: "softmax"})
#: FlickerFusion evaluation rules: the paper's domain-aware dropout and its "without DA" ablation.
FF_MODES = MODES
#: FlickerFusion training draws: per episode (the reference code) and per step (the paper's text).
FF_TRAIN_DRAWS = TRAIN_DRAWS
#: RLlib's gradient-clipping modes (``ray.rllib.utils.torch_utils.clip_gradients``).
GRAD_CLIP_BY = ("global_norm", "norm", "value")
#: Keys of ``flicker_fusion_config``.
FF_KEYS = SETTINGS
#: The env-config key ``QMIX.evaluate(domain=...)`` sets (the env's domain, e.g. MPEv2's OOD benchmarks).
DOMAIN_KEY = "domain"
_UNSET = object()
#: Widest layer a width knob (rnn_input_dim, rnn_hidden_dim, attn_embed_dim, mixing_embed_dim,
#: hypernet_embed_dim) may ask for. The GRU alone holds 3 H (I + H) weights: at H = 100_000 that is
#: 120 GB, which no env runner can allocate (RLlib then reports the dead runner later as an
#: IndexError); at 4096 it is 0.4 GB (x4 on the learner with target, gradients and RMSprop).
MAX_WIDTH = 4096
#: Widths of the network (each in [1, MAX_WIDTH]).
WIDTH_FIELDS = ("rnn_input_dim", "rnn_hidden_dim", "attn_embed_dim", "mixing_embed_dim", "hypernet_embed_dim")
#: Counts of whole episodes (RLlib's knobs of the same names count timesteps).
EPISODE_FIELDS = ("train_batch_size", "target_network_update_freq")
#: The one evaluation unit: QMIX evaluates whole greedy episodes.
EVALUATION_DURATION_UNIT = "episodes"
QMIX_STATE = "qmix"
TEAM_RETURNS = "team_returns"
SAMPLE_TAG = "qmix_sample"
RESTORE_SYNC_TIMEOUT_S = 60.0


def policy_mapping_fn(agent_id: Any, episode: Any = None, **kwargs: Any) -> str:
    """Every agent maps to the one shared agent module (parameter sharing)."""
    return AGENT_MODULE


def piecewise_linear(schedule: Sequence[Sequence[float]], t: float) -> float:
    """Value of a ``[[t0, v0], [t1, v1], ...]`` schedule at ``t`` (held constant outside)."""
    ts, vs = zip(*schedule)
    return float(np.interp(t, ts, vs))


class QMIXConfig(AlgorithmConfig):
    """Configuration of :class:`QMIX` (defaults: the reference code's, see the module docstring)."""

    def __init__(self, algo_class: type | None = None) -> None:
        super().__init__(algo_class=algo_class or QMIX)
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
        # Model.
        self.backbone = "mlp"
        self.rnn_input_dim = 64  # fc width before the GRU
        self.rnn_hidden_dim = 64  # GRU state width
        self.attn_embed_dim = 128  # attention: token / attention width
        self.n_heads = 4
        self.mixer: str | None = None  # None: the backbone's (BACKBONE_MIXERS)
        self.mixing_embed_dim = 32
        self.hypernet_embed_dim = 128
        self.hypernet_activation: str | None = None  # None: the mixer's (MIXER_ACTIVATIONS)
        self.mixer_entities = "agents"  # flex_qmix attends the agent rows only, as the reference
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
    ) -> QMIXConfig:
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
    ) -> QMIXConfig:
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
        if isinstance(cfg, QMIXConfig) and self.env is not None:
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
        self._validate_qmix()
        self._add_flicker_fusion_env_config()
        self.env_info()  # cached for the final env_config
        super().validate()

    def _validate_qmix(self) -> None:
        def choice(field: str, allowed: Sequence[str]) -> None:
            if getattr(self, field) not in allowed:
                raise ValueError(
                    f"QMIXConfig.{field}={getattr(self, field)!r} is not allowed; allowed: {list(allowed)}"
                )

        def positive(field: str, value: Any = _UNSET, *, integer: bool = True) -> None:
            v = getattr(self, field) if value is _UNSET else value
            ok = isinstance(v, int) and not isinstance(v, bool) if integer else _is_number(v) and math.isfinite(v)
            if not ok or v <= 0:
                kind = "a positive int" if integer else "a positive number"
                raise ValueError(f"QMIXConfig.{field} must be {kind}, got {v!r}")

        choice("backbone", BACKBONES)
        lam = self.refil_lambda
        if lam is not None:
            lo, hi = REFIL_LAMBDA_RANGE
            if not _is_number(lam) or not lo <= lam <= hi:
                raise ValueError(
                    f"QMIXConfig.refil_lambda={lam!r} is not allowed; allowed: None (REFIL off) or a number in "
                    f"[{lo}, {hi}]"
                )
            if self.backbone != "attention":
                raise ValueError(
                    f"QMIXConfig.refil_lambda needs backbone='attention' (REFIL restricts attention), got "
                    f"backbone={self.backbone!r}"
                )
        ff = self.flicker_fusion_config
        unknown_ff = set(ff) - set(FF_KEYS)
        if unknown_ff:
            raise ValueError(
                f"QMIXConfig.flicker_fusion: unknown key(s) {sorted(unknown_ff)}; allowed: {', '.join(FF_KEYS)}"
            )
        if not isinstance(ff.get("enabled"), bool):
            raise ValueError(f"QMIXConfig.flicker_fusion(enabled=...) must be a bool, got {ff.get('enabled')!r}")
        if ff.get("mode") not in FF_MODES:
            raise ValueError(
                f"QMIXConfig.flicker_fusion(mode={ff.get('mode')!r}) is not allowed; allowed: {list(FF_MODES)}"
            )
        if ff.get("train_draw") not in FF_TRAIN_DRAWS:
            raise ValueError(
                f"QMIXConfig.flicker_fusion(train_draw={ff.get('train_draw')!r}) is not allowed; "
                f"allowed: {list(FF_TRAIN_DRAWS)}"
            )
        if not isinstance(self.reward_standardization, bool):
            raise ValueError(
                f"QMIXConfig.reward_standardization={self.reward_standardization!r} is not allowed; "
                "allowed: [True, False]"
            )
        choice("mixer", (None, *MIXERS))
        choice("absent_agents", ABSENT_AGENTS)
        if self.absent_agents == "reference" and (self.backbone != "mlp" or self.refil_lambda is not None):
            raise ValueError(
                f"QMIXConfig.absent_agents='reference' is the reference's QMIX-MLP rule: it needs backbone='mlp' "
                f"and no REFIL, got backbone={self.backbone!r}, refil_lambda={self.refil_lambda!r}; allowed with "
                "attention: 'masked' (the reference's attention agent masks absent agents too)"
            )
        choice("grad_clip_by", GRAD_CLIP_BY)
        choice("hypernet_activation", (None, *HYPERNET_ACTIVATIONS))
        choice("mixer_entities", MIXER_ENTITIES)
        for field in (*WIDTH_FIELDS, "n_heads", "num_updates_per_iteration"):
            positive(field)
        for field in WIDTH_FIELDS:
            if getattr(self, field) > MAX_WIDTH:
                raise ValueError(
                    f"QMIXConfig.{field}={getattr(self, field)!r} is too wide; allowed: an int in [1, {MAX_WIDTH}] "
                    "(wider layers cannot be allocated on the env runners)"
                )
        for field in EPISODE_FIELDS:
            v = getattr(self, field)
            if not (isinstance(v, int) and not isinstance(v, bool)) or v <= 0:
                raise ValueError(
                    f"QMIXConfig.{field} counts whole episodes (not timesteps, unlike RLlib's) and must be a "
                    f"positive int, got {v!r}"
                )
        own_per_learner = self._train_batch_size_per_learner  # the property derives one from train_batch_size
        if own_per_learner is not None:
            raise ValueError(
                f"QMIXConfig.train_batch_size_per_learner={own_per_learner!r} is RLlib's batch "
                "in timesteps, which QMIX does not read; allowed: None. Set train_batch_size, QMIX's batch in "
                "whole episodes per update"
            )
        self._validate_evaluation()
        if self.num_episodes_per_sample is not None:
            positive("num_episodes_per_sample")
        positive("lr", integer=False)
        if not _is_number(self.gamma) or not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"QMIXConfig.gamma must be a number in [0, 1], got {self.gamma!r}")
        if self.grad_clip is not None:
            positive("grad_clip", integer=False)
        positive("rmsprop_eps", integer=False)
        if not _is_number(self.rmsprop_alpha) or not 0.0 < self.rmsprop_alpha <= 1.0:
            raise ValueError(f"QMIXConfig.rmsprop_alpha must be a number in (0, 1], got {self.rmsprop_alpha!r}")
        for field in ("double_q", "bootstrap_truncation", "overlap_sampling", "store_buffer_in_checkpoints"):
            if not isinstance(getattr(self, field), bool):
                raise ValueError(f"QMIXConfig.{field} must be a bool (true/false), got {getattr(self, field)!r}")
        try:  # the env runner derives every reset's seed from it: fail here, not on the runner
            root_entropy(self.seed)
        except ValueError:
            raise ValueError(
                f"QMIXConfig.seed: config.seed (debugging(seed=...)) must be None or an int >= 0, got {self.seed!r}"
            ) from None
        if self.backbone == "attention" and self.attn_embed_dim % self.n_heads:
            raise ValueError(
                f"QMIXConfig.attn_embed_dim={self.attn_embed_dim} must be divisible by n_heads={self.n_heads}"
            )
        capacity = (self.replay_buffer_config or {}).get("capacity")
        if not (isinstance(capacity, int) and not isinstance(capacity, bool)) or capacity <= 0:  # None: missing
            raise ValueError(
                "QMIXConfig.replay_buffer_config['capacity'] counts whole episodes (not timesteps, unlike "
                f"RLlib's) and must be a positive int, got {capacity!r}"
            )
        extra = set(self.replay_buffer_config) - {"capacity"}
        if extra:
            raise ValueError(
                f"QMIXConfig.replay_buffer_config: unknown key(s) {sorted(extra)}; allowed: ['capacity'] (in "
                "whole episodes)"
            )
        if capacity < self.train_batch_size:  # the replay would never hold a batch: no update, ever
            raise ValueError(
                f"QMIXConfig.replay_buffer_config['capacity']={capacity} episodes must be >= train_batch_size="
                f"{self.train_batch_size} (episodes per update, not timesteps), or no update ever happens"
            )

        def is_point(p: Any) -> bool:
            return isinstance(p, Sequence) and len(p) == 2 and all(_is_number(x) and math.isfinite(x) for x in p)

        if not isinstance(self.epsilon, Sequence) or not self.epsilon or not all(map(is_point, self.epsilon)):
            raise ValueError(f"QMIXConfig.epsilon must be a schedule [[env_step, value], ...], got {self.epsilon!r}")
        steps = [p[0] for p in self.epsilon]
        if steps[0] < 0 or steps != sorted(steps) or any(not 0.0 <= p[1] <= 1.0 for p in self.epsilon):
            raise ValueError(
                "QMIXConfig.epsilon needs env steps >= 0 in increasing order (a repeated step is a jump) and values "
                f"in [0, 1], got {self.epsilon!r}"
            )
        if self.env is None:
            raise ValueError("QMIXConfig.env is not set: call .environment(<registered env id>) or pass an env class")
        if self.num_learners > 0:
            raise ValueError("QMIXConfig.num_learners must be 0 (one local learner) in this version")
        self.env_info()  # checks the observation contract
        self.flicker_fusion_spec()  # checks FlickerFusion's n_train against the env

    def _validate_evaluation(self) -> None:
        """RLlib's evaluation knobs that QMIX's :meth:`QMIX.evaluate` cannot honour are refused, not ignored."""
        if self.evaluation_duration_unit != EVALUATION_DURATION_UNIT:
            raise ValueError(
                f"QMIXConfig.evaluation_duration_unit={self.evaluation_duration_unit!r} is not allowed; allowed: "
                f"[{EVALUATION_DURATION_UNIT!r}] (QMIX evaluates whole greedy episodes: evaluation_duration "
                "counts them)"
            )
        d = self.evaluation_duration
        if not (isinstance(d, int) and not isinstance(d, bool)) or d <= 0:
            raise ValueError(f"QMIXConfig.evaluation_duration must be a positive int (episodes), got {d!r}")
        if self.evaluation_num_env_runners != 0:
            raise ValueError(
                f"QMIXConfig.evaluation_num_env_runners={self.evaluation_num_env_runners!r} is not allowed; "
                "allowed: 0 (QMIX evaluates on the learner's agent module, in the driver, never on RLlib's "
                "evaluation env runners)"
            )

    def env_info(self) -> EnvInfo:
        """:class:`EnvInfo` of the configured env (built once per env / env_config / n_train)."""
        key = repr((self.env, sorted((self.env_config or {}).items(), key=str), self.n_train))
        if self._env_info is None or self._env_info_key != key:
            env = make_env(self.env, self.env_config, where="QMIXConfig.env")
            try:
                info = inspect_env(env, n_train=self.n_train)
            finally:
                if hasattr(env, "close"):
                    env.close()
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
        from rllib_ff.qmix.torch.qmix_torch_learner import QMIXTorchLearner

        return QMIXTorchLearner

    @property
    def episodes_per_sample(self) -> int:
        """Episodes collected per runner per training step."""
        return self.num_episodes_per_sample or self.num_envs_per_env_runner


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _is_deprecated_value(v: Any) -> bool:
    return _is_number(v) and v == DEPRECATED_VALUE


@functools.cache
def _retired_keys() -> frozenset[str]:
    """RLlib's own retired config keys: those a default config holds as DEPRECATED_VALUE."""
    return frozenset(k for k, v in vars(AlgorithmConfig()).items() if _is_deprecated_value(v))


def _sample_arrays(runner: Any, *, num_episodes: int, explore: bool, epsilon: float, agent_ids: Sequence[str]):
    """Runs on an env runner: sample whole episodes, convert each once, return numpy only."""
    runner.module[AGENT_MODULE].epsilon = epsilon
    episodes = runner.sample(num_episodes=num_episodes, explore=explore)
    arrays = [episode_to_arrays(ep, agent_ids=agent_ids) for ep in episodes if ep.is_done]
    return arrays, runner.get_metrics()


class QMIX(Algorithm):
    """QMIX over a dynamic agent set (see the module docstring)."""

    @classmethod
    @override(Algorithm)
    def get_default_config(cls) -> QMIXConfig:
        return QMIXConfig()

    @override(Algorithm)
    def setup(self, config: AlgorithmConfig) -> None:
        super().setup(config)
        cfg: QMIXConfig = self.config
        self.env_info = cfg.env_info()
        self.replay = EpisodeReplayBuffer(cfg.replay_buffer_config["capacity"], seed=cfg.seed)
        self._sample_in_flight = False

    @override(Algorithm)
    def _create_local_replay_buffer_if_necessary(self, config: Any) -> None:
        # Our replay of whole joint episodes lives in setup(); RLlib's would fail on our config.
        return None

    # ------------------------------------------------------------------ training
    def _on_learners(self, fn: Any) -> list[Any]:
        """Run ``fn(learner)`` on every learner; return the values (raise on failure)."""
        return [r.get() for r in self.learner_group.foreach_learner(fn)]

    def current_epsilon(self) -> float:
        t = self.metrics.peek((ENV_RUNNER_RESULTS, NUM_ENV_STEPS_SAMPLED_LIFETIME), default=0)
        return piecewise_linear(self.config.epsilon, t)

    def _sample(self, *, explore: bool = True) -> list[dict[str, np.ndarray]]:
        """Episodes (as joint arrays) from the env runner(s); see ``overlap_sampling``."""
        cfg: QMIXConfig = self.config
        kwargs = dict(
            num_episodes=cfg.episodes_per_sample,
            explore=explore,
            epsilon=self.current_epsilon(),
            agent_ids=self.env_info.agent_ids,
        )
        group = self.env_runner_group
        if group.num_remote_env_runners() == 0:
            results = [_sample_arrays(self.env_runner, **kwargs)]
        elif not cfg.overlap_sampling:
            results = group.foreach_env_runner(lambda r: _sample_arrays(r, **kwargs), local_env_runner=False)
        else:
            # Remote runners sample the next episodes while the learner updates on these ones
            # (their weights are then one update behind): the two cores stay busy.
            if not self._sample_in_flight:
                group.foreach_env_runner_async(lambda r: _sample_arrays(r, **kwargs), tag=SAMPLE_TAG)
            results = [r for _, r in group.fetch_ready_async_reqs(tags=SAMPLE_TAG, timeout_seconds=None)]
            group.foreach_env_runner_async(lambda r: _sample_arrays(r, **kwargs), tag=SAMPLE_TAG)
            self._sample_in_flight = True
        arrays = [a for res, _ in results for a in res]
        self.metrics.aggregate([m for _, m in results], key=ENV_RUNNER_RESULTS)
        return arrays

    @override(Algorithm)
    def training_step(self) -> None:
        cfg: QMIXConfig = self.config
        with (
            self.metrics.log_time((TIMERS, ENV_RUNNER_SAMPLING_TIMER)),
            self.metrics.log_time((TIMERS, SAMPLE_WAIT_TIME_S), reduce="lifetime_sum"),
        ):
            arrays = self._sample()
        self.replay.add(arrays)
        for ep in arrays:
            self.metrics.log_value(TEAM_RETURN_MEAN, team_return(ep), window=100)
        self.metrics.log_value(EPSILON, self.current_epsilon(), window=1)
        self.metrics.log_value(REPLAY_EPISODES, len(self.replay), window=1)
        if len(self.replay) < cfg.train_batch_size:
            return
        timesteps = {
            NUM_EPISODES_LIFETIME: self.replay.num_episodes_added,
            NUM_ENV_STEPS_SAMPLED_LIFETIME: self.metrics.peek(
                (ENV_RUNNER_RESULTS, NUM_ENV_STEPS_SAMPLED_LIFETIME), default=0
            ),
        }
        with (
            self.metrics.log_time((TIMERS, LEARNER_UPDATE_TIMER)),
            self.metrics.log_time((TIMERS, LEARNER_TIME_S), reduce="lifetime_sum"),
        ):
            for _ in range(cfg.num_updates_per_iteration):
                with self.metrics.log_time((TIMERS, REPLAY_SAMPLE_TIME_S), reduce="lifetime_sum"):
                    batch = self.replay.sample(cfg.train_batch_size)
                with self.metrics.log_time((TIMERS, LEARNER_UPDATE_TIMES_S), reduce="item_series"):
                    results = self._on_learners(lambda learner, b=batch: learner.update_from_arrays(b))
                self.metrics.log_value(NUM_GRADIENT_UPDATES_LIFETIME, 1, reduce="lifetime_sum")
                self.metrics.aggregate(results, key=LEARNER_RESULTS)
            # RLlib's hook after the step's updates: the learner copies its targets when due.
            (num_target_updates,) = self._on_learners(
                lambda learner: learner.after_gradient_based_update(timesteps=timesteps) or learner.num_target_updates
            )
        self.metrics.log_value(NUM_TARGET_UPDATES, num_target_updates, window=1)
        with (
            self.metrics.log_time((TIMERS, SYNCH_WORKER_WEIGHTS_TIMER)),
            self.metrics.log_time((TIMERS, WEIGHT_SYNC_TIME_S), reduce="lifetime_sum"),
        ):
            self.env_runner_group.sync_weights(
                from_worker_or_learner_group=self.learner_group, policies=[AGENT_MODULE], inference_only=True
            )

    # ------------------------------------------------------------------ evaluation
    def evaluation_env_factory(self, *, domain: Any = None):
        """A factory of evaluation envs: the evaluation config's env and ``env_config`` (see the module
        docstring), with ``env_config["domain"] = domain`` when given."""
        cfg = self.config.get_evaluation_config_object()
        env_config = dict(cfg.env_config or {})
        if domain is not None:
            env_config[DOMAIN_KEY] = domain
        return lambda: make_env(cfg.env, env_config, where="QMIXConfig.env")

    @classmethod
    @override(Algorithm)
    def _should_create_evaluation_env_runners(cls, eval_config: Any) -> bool:
        # evaluate() plays on the learner's module; RLlib's evaluation runners would never be used.
        return False

    @override(Algorithm)
    def evaluate(
        self, parallel_train_future: Any = None, *, domain: Any = None, seed: int | None = None
    ) -> dict[str, Any]:
        """Greedy team returns over ``evaluation_duration`` episodes with fixed seeds.

        Returns RLlib's layout, ``{"env_runners": stats}`` (``algo.train()`` with
        ``evaluation_interval`` puts it under ``result["evaluation"]``, as RLlib's own algorithms do);
        ``stats``: ``team_return_mean`` / ``team_return_std`` / ``team_returns`` (per episode),
        ``episode_return_mean`` (here equal to ``team_return_mean``: the team return, not RLlib's
        training-side sum over agents, see :mod:`rllib_ff.metrics`) and ``num_episodes``.

        Runs on the learner's agent module (the latest weights) with :func:`rllib_ff.rollout.run_episodes`;
        episode ``i`` is reset with ``seed + i``; ``seed`` defaults to
        :func:`rllib_ff.rollout.evaluation_seed` of the config's seed (``config.seed + 10_000``), which
        ``rllib_ff.evaluate`` uses too, so that both play the same episodes and never a training one.
        """
        cfg: QMIXConfig = self.config
        factory = self.evaluation_env_factory(domain=domain)
        episodes = int(cfg.evaluation_duration)
        seed = evaluation_seed(cfg.seed) if seed is None else int(seed)

        def play(learner: Any) -> list[float]:
            env = factory()
            try:
                policy = RecurrentModulePolicy(learner.module[AGENT_MODULE])
                transform = cfg.evaluation_obs_transform(env)
                return run_episodes(policy, env, episodes=episodes, seed=seed, obs_transform=transform)
            finally:
                if hasattr(env, "close"):
                    env.close()

        (returns,) = self._on_learners(play)
        stats = {
            TEAM_RETURN_MEAN: float(np.mean(returns)),
            TEAM_RETURN_STD: float(np.std(returns)),
            EPISODE_RETURN_MEAN: float(np.mean(returns)),
            NUM_EPISODES: len(returns),
            TEAM_RETURNS: returns,
        }
        return {ENV_RUNNER_RESULTS: stats}

    # ------------------------------------------------------------------ checkpoints
    @override(Algorithm)
    def restore_from_path(self, path: Any, *args: Any, **kwargs: Any) -> None:
        super().restore_from_path(path, *args, **kwargs)
        # RLlib checkpoints only the local runner: move every runner on to the restored reset
        # generation, so that the restored run does not replay the saved run's episodes.
        sync_reset_seeds(self)
        # RLlib's own sync after a restore does not wait and can be dropped while setup()'s sync
        # is in flight: push the restored weights to the runners and wait for it.
        self.env_runner_group.sync_weights(
            from_worker_or_learner_group=self.learner_group,
            policies=[AGENT_MODULE],
            inference_only=True,
            timeout_seconds=RESTORE_SYNC_TIMEOUT_S,
        )

    @override(Algorithm)
    def get_state(self, *args: Any, **kwargs: Any) -> dict[str, Any]:
        state = super().get_state(*args, **kwargs)
        ((last, count),) = self._on_learners(
            lambda learner: (learner.episodes_at_last_target_update, learner.num_target_updates)
        )
        own = {
            "episodes_at_last_target_update": last,
            "num_target_updates": count,
            # The target-update clock counts episodes added to the replay: keep it across restores.
            "num_episodes_added": self.replay.num_episodes_added,
            "num_env_steps_added": self.replay.num_env_steps_added,
        }
        if self.config.store_buffer_in_checkpoints:
            own["replay"] = self.replay.get_state()
        state[QMIX_STATE] = own
        return state

    @override(Algorithm)
    def set_state(self, state: dict[str, Any]) -> None:
        super().set_state(state)
        if COMPONENT_ENV_RUNNER in state:
            sync_reset_seeds(self)
        own = state.get(QMIX_STATE)
        if own:
            if "replay" in own:
                self.replay.set_state(own["replay"])
            else:
                self.replay.num_episodes_added = own.get("num_episodes_added", own["episodes_at_last_target_update"])
                self.replay.num_env_steps_added = own.get("num_env_steps_added", 0)
            last, count = own["episodes_at_last_target_update"], own["num_target_updates"]

            def set_clock(learner: Any) -> None:
                learner.episodes_at_last_target_update, learner.num_target_updates = last, count

            self._on_learners(set_clock)


__all__ = ["EVAL_SEED_OFFSET", "QMIX", "QMIXConfig", "piecewise_linear", "policy_mapping_fn"]
