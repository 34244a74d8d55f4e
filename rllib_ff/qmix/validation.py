"""The checks of QMIX's configuration (:class:`rllib_ff.qmix.config.QMIXBaseConfig`) and the
allowed values they check against: every bad value is refused when the config is validated (at
``build_algo``), with a ``ValueError`` that names the field and what is allowed, before RLlib's
own checks (which misreport some bad values) or an env runner (where a bad width or seed would
fail later and elsewhere).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from rllib_ff.connectors.entity_dropout import MODES, TRAIN_DRAWS
from rllib_ff.env_runner import root_entropy
from rllib_ff.flicker_fusion import SETTINGS
from rllib_ff.modules.absent_agents import ABSENT_AGENTS
from rllib_ff.modules.mixer import MIXER_ENTITIES
from rllib_ff.qmix.constants import (
    BACKBONES,
    HYPERNET_ACTIVATIONS,
    MIXERS,
)
from rllib_ff.qmix.refil import LAMBDA_RANGE as REFIL_LAMBDA_RANGE

if TYPE_CHECKING:
    from rllib_ff.qmix.config import QMIXBaseConfig

#: FlickerFusion evaluation rules: the paper's domain-aware dropout and its "without DA" ablation.
FF_MODES = MODES
#: FlickerFusion training draws: per episode (the reference code) and per step (the paper's text).
FF_TRAIN_DRAWS = TRAIN_DRAWS
#: RLlib's gradient-clipping modes (``ray.rllib.utils.torch_utils.clip_gradients``).
GRAD_CLIP_BY = ("global_norm", "norm", "value")
#: Keys of ``flicker_fusion_config``.
FF_KEYS = SETTINGS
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


def is_number(v: Any) -> bool:
    """A real number (an int or float, not a bool)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def validate_qmix(config: QMIXBaseConfig) -> None:
    """Every QMIX knob of ``config`` checked; the first bad one raises a ``ValueError`` naming the
    field and its allowed values (``config``'s env is built to check the observation contract)."""

    def choice(field: str, allowed: Sequence[str]) -> None:
        if getattr(config, field) not in allowed:
            raise ValueError(f"QMIXConfig.{field}={getattr(config, field)!r} is not allowed; allowed: {list(allowed)}")

    def positive(field: str, value: Any = _UNSET, *, integer: bool = True) -> None:
        v = getattr(config, field) if value is _UNSET else value
        ok = isinstance(v, int) and not isinstance(v, bool) if integer else is_number(v) and math.isfinite(v)
        if not ok or v <= 0:
            kind = "a positive int" if integer else "a positive number"
            raise ValueError(f"QMIXConfig.{field} must be {kind}, got {v!r}")

    choice("backbone", BACKBONES)
    lam = config.refil_lambda
    if lam is not None:
        lo, hi = REFIL_LAMBDA_RANGE
        if not is_number(lam) or not lo <= lam <= hi:
            raise ValueError(
                f"QMIXConfig.refil_lambda={lam!r} is not allowed; allowed: None (REFIL off) or a number in [{lo}, {hi}]"
            )
        if config.backbone != "attention":
            raise ValueError(
                f"QMIXConfig.refil_lambda needs backbone='attention' (REFIL restricts attention), got "
                f"backbone={config.backbone!r}"
            )
    ff = config.flicker_fusion_config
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
    if not isinstance(config.reward_standardization, bool):
        raise ValueError(
            f"QMIXConfig.reward_standardization={config.reward_standardization!r} is not allowed; "
            "allowed: [True, False]"
        )
    choice("mixer", (None, *MIXERS))
    choice("absent_agents", ABSENT_AGENTS)
    if config.absent_agents == "reference" and (config.backbone != "mlp" or config.refil_lambda is not None):
        raise ValueError(
            f"QMIXConfig.absent_agents='reference' is the reference's QMIX-MLP rule: it needs backbone='mlp' "
            f"and no REFIL, got backbone={config.backbone!r}, refil_lambda={config.refil_lambda!r}; allowed with "
            "attention: 'masked' (the reference's attention agent masks absent agents too)"
        )
    choice("grad_clip_by", GRAD_CLIP_BY)
    choice("hypernet_activation", (None, *HYPERNET_ACTIVATIONS))
    choice("mixer_entities", MIXER_ENTITIES)
    for field in (*WIDTH_FIELDS, "n_heads", "num_updates_per_iteration"):
        positive(field)
    for field in WIDTH_FIELDS:
        if getattr(config, field) > MAX_WIDTH:
            raise ValueError(
                f"QMIXConfig.{field}={getattr(config, field)!r} is too wide; allowed: an int in [1, {MAX_WIDTH}] "
                "(wider layers cannot be allocated on the env runners)"
            )
    for field in EPISODE_FIELDS:
        v = getattr(config, field)
        if not (isinstance(v, int) and not isinstance(v, bool)) or v <= 0:
            raise ValueError(
                f"QMIXConfig.{field} counts whole episodes (not timesteps, unlike RLlib's) and must be a "
                f"positive int, got {v!r}"
            )
    own_per_learner = config._train_batch_size_per_learner  # the property derives one from train_batch_size
    if own_per_learner is not None:
        raise ValueError(
            f"QMIXConfig.train_batch_size_per_learner={own_per_learner!r} is RLlib's batch "
            "in timesteps, which QMIX does not read; allowed: None. Set train_batch_size, QMIX's batch in "
            "whole episodes per update"
        )
    validate_evaluation(config)
    if config.num_episodes_per_sample is not None:
        positive("num_episodes_per_sample")
    positive("lr", integer=False)
    if not is_number(config.gamma) or not 0.0 <= config.gamma <= 1.0:
        raise ValueError(f"QMIXConfig.gamma must be a number in [0, 1], got {config.gamma!r}")
    if config.grad_clip is not None:
        positive("grad_clip", integer=False)
    positive("rmsprop_eps", integer=False)
    if not is_number(config.rmsprop_alpha) or not 0.0 < config.rmsprop_alpha <= 1.0:
        raise ValueError(f"QMIXConfig.rmsprop_alpha must be a number in (0, 1], got {config.rmsprop_alpha!r}")
    for field in ("double_q", "bootstrap_truncation", "overlap_sampling", "store_buffer_in_checkpoints"):
        if not isinstance(getattr(config, field), bool):
            raise ValueError(f"QMIXConfig.{field} must be a bool (true/false), got {getattr(config, field)!r}")
    try:  # the env runner derives every reset's seed from it: fail here, not on the runner
        root_entropy(config.seed)
    except ValueError:
        raise ValueError(
            f"QMIXConfig.seed: config.seed (debugging(seed=...)) must be None or an int >= 0, got {config.seed!r}"
        ) from None
    if config.backbone == "attention" and config.attn_embed_dim % config.n_heads:
        raise ValueError(
            f"QMIXConfig.attn_embed_dim={config.attn_embed_dim} must be divisible by n_heads={config.n_heads}"
        )
    capacity = (config.replay_buffer_config or {}).get("capacity")
    if not (isinstance(capacity, int) and not isinstance(capacity, bool)) or capacity <= 0:  # None: missing
        raise ValueError(
            "QMIXConfig.replay_buffer_config['capacity'] counts whole episodes (not timesteps, unlike "
            f"RLlib's) and must be a positive int, got {capacity!r}"
        )
    extra = set(config.replay_buffer_config) - {"capacity"}
    if extra:
        raise ValueError(
            f"QMIXConfig.replay_buffer_config: unknown key(s) {sorted(extra)}; allowed: ['capacity'] (in "
            "whole episodes)"
        )
    if capacity < config.train_batch_size:  # the replay would never hold a batch: no update, ever
        raise ValueError(
            f"QMIXConfig.replay_buffer_config['capacity']={capacity} episodes must be >= train_batch_size="
            f"{config.train_batch_size} (episodes per update, not timesteps), or no update ever happens"
        )

    def is_point(p: Any) -> bool:
        return isinstance(p, Sequence) and len(p) == 2 and all(is_number(x) and math.isfinite(x) for x in p)

    if not isinstance(config.epsilon, Sequence) or not config.epsilon or not all(map(is_point, config.epsilon)):
        raise ValueError(f"QMIXConfig.epsilon must be a schedule [[env_step, value], ...], got {config.epsilon!r}")
    steps = [p[0] for p in config.epsilon]
    if steps[0] < 0 or steps != sorted(steps) or any(not 0.0 <= p[1] <= 1.0 for p in config.epsilon):
        raise ValueError(
            "QMIXConfig.epsilon needs env steps >= 0 in increasing order (a repeated step is a jump) and values "
            f"in [0, 1], got {config.epsilon!r}"
        )
    if config.env is None:
        raise ValueError("QMIXConfig.env is not set: call .environment(<registered env id>) or pass an env class")
    if config.num_learners > 0:
        raise ValueError("QMIXConfig.num_learners must be 0 (one local learner) in this version")
    config.env_info()  # checks the observation contract
    config.flicker_fusion_spec()  # checks FlickerFusion's n_train against the env


def validate_evaluation(config: QMIXBaseConfig) -> None:
    """RLlib's evaluation knobs that :meth:`rllib_ff.qmix.qmix.QMIX.evaluate` cannot honour are refused, not ignored."""
    if config.evaluation_duration_unit != EVALUATION_DURATION_UNIT:
        raise ValueError(
            f"QMIXConfig.evaluation_duration_unit={config.evaluation_duration_unit!r} is not allowed; allowed: "
            f"[{EVALUATION_DURATION_UNIT!r}] (QMIX evaluates whole greedy episodes: evaluation_duration "
            "counts them)"
        )
    d = config.evaluation_duration
    if not (isinstance(d, int) and not isinstance(d, bool)) or d <= 0:
        raise ValueError(f"QMIXConfig.evaluation_duration must be a positive int (episodes), got {d!r}")
    if config.evaluation_num_env_runners != 0:
        raise ValueError(
            f"QMIXConfig.evaluation_num_env_runners={config.evaluation_num_env_runners!r} is not allowed; "
            "allowed: 0 (QMIX evaluates on the learner's agent module, in the driver, never on RLlib's "
            "evaluation env runners)"
        )
