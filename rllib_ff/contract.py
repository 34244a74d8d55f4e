"""The env <-> algorithm observation contract, checked once per config.

Any RLlib ``MultiAgentEnv`` can be trained by ``rllib_ff`` if every agent's observation space
is a ``gymnasium.spaces.Dict`` with these keys (:class:`Keys`; MPEv2's envs produce exactly them, tested,
and know nothing of ``rllib_ff``):

- ``entities`` ``Box (E, F)``: one row per entity slot, rows grouped by entity type in fixed
  blocks, present entities packed first within a block, the agent's own row first;
- ``entity_type`` ``Box (E,)`` int: the type index of every row (constant over a run);
- ``entity_mask`` ``Box (E,)``: 1 where the row holds a present entity;
- ``last_action`` ``Box (A,)``: one-hot previous action, ``A`` = the ``Discrete(A)`` actions;
- ``entity_last_action`` ``Box (E,)`` int: per row of ``entities``, the previous action index of
  the agent in that row, -1 (:data:`NO_LAST_ACTION`) for rows of other types, padding, and an agent at its first step
  (the attention backbone appends it one-hot to the row; the MLP never reads it);
- ``state`` ``Box (E, F)`` and ``state_mask`` ``Box (E,)``: global state for the mixer; its agent
  block holds the agents that observe the step, in agent-slot order (``possible_agents``), then
  padding;
- ``state_last_action`` ``Box (E,)`` int: ``entity_last_action`` for the rows of ``state`` (read by
  the attention mixer only).

Rewards and infos: every present agent receives the same team reward each step (the learner
reads it from any agent), and every agent's info carries ``"team_return"`` (:data:`TEAM_RETURN`),
the episode's team return so far (evaluation and all tables report it). Agents that leave are ``terminated``.

Agent ids must be listed in ``possible_agents`` (the joint arrays have one slot per id) and
all agents share one observation and action space. ``N_train`` (FlickerFusion's in-domain
maximum per type, the rows its MLP reads) comes from the config, else from an ``n_train``
attribute of the env (a mapping type name -> int or a sequence per type index), else it is the
full block size of every type; the one rule for it everywhere is :func:`check_n_train`
(``1 <= n_train[l] <= type_caps[l]``).

Optional env attributes (a mapping by type name or a sequence per type index where per type):

- ``entity_type_names``: the type names;
- ``ff_count_caps``: per type, FlickerFusion's cap table ``{n_reset: (c_init, c_intra)}``, or None
  for a type that is never dropped (default: the reference code's tables for every type);
- ``intra_max``: per type, the most entities the env's domain adds during an episode (default 0;
  FlickerFusion's "without DA" evaluation rule reads it from the env being evaluated);
- ``evaluation_env_config``: env-config entries of evaluation envs (MPEv2: its evaluation entry
  window), applied by :func:`evaluation_env_config`;
- ``flicker_fusion_env_config``: env-config entries of FlickerFusion's *training* envs (MPEv2: the
  reference's reset-composition weights); never applied to evaluation envs.
- ``fresh_observations``: true if every step returns new observation arrays that the env never
  changes afterwards; ``rllib_ff``'s env runner then skips the vector env's deep copy of them.

:func:`make_env` builds an env from a registered id or a class, as an env runner would; an env
family whose ids Ray forgets at ``ray.shutdown()`` registers itself again through
:func:`register_env_family` (``import rllib_ff`` does so for MPEv2's ``"mpev2/<env>"``).

This module, like the algorithm packages built on it (``rllib_ff.qmix``, ``.modules``,
``.connectors``, ``.flicker_fusion``), imports nothing of MPEv2.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np


class Keys:
    """Observation keys of the entity-observation contract (use these, not string literals)."""

    ENTITIES = "entities"
    ENTITY_TYPE = "entity_type"
    ENTITY_MASK = "entity_mask"
    LAST_ACTION = "last_action"
    ENTITY_LAST_ACTION = "entity_last_action"
    STATE = "state"
    STATE_MASK = "state_mask"
    STATE_LAST_ACTION = "state_last_action"
    ALL = (ENTITIES, ENTITY_TYPE, ENTITY_MASK, LAST_ACTION, ENTITY_LAST_ACTION, STATE, STATE_MASK, STATE_LAST_ACTION)


#: ``entity_last_action`` / ``state_last_action`` of a row without one (not an agent, padding, or
#: an agent at its first step).
NO_LAST_ACTION = -1
#: The info key of the episode's team return so far (every agent's info carries it).
TEAM_RETURN = "team_return"
#: The env-config key that names an env's domain (``QMIX.evaluate(domain=...)`` and
#: ``rllib_ff.evaluate(team, env, "<name>")`` set it; MPEv2: ``in_domain`` / ``ood1`` / ``ood2``).
DOMAIN_KEY = "domain"

#: Env id prefix -> the function that registers that family's ids again (:func:`register_env_family`).
_ENV_FAMILIES: dict[str, Any] = {}

_REQUIRED_RANK = {
    Keys.ENTITIES: 2,
    Keys.ENTITY_TYPE: 1,
    Keys.ENTITY_MASK: 1,
    Keys.LAST_ACTION: 1,
    Keys.ENTITY_LAST_ACTION: 1,
    Keys.STATE: 2,
    Keys.STATE_MASK: 1,
    Keys.STATE_LAST_ACTION: 1,
}


@dataclass(frozen=True)
class EnvInfo:
    """What the algorithm needs to know about an env that follows the contract."""

    agent_ids: tuple[str, ...]
    observation_space: gym.spaces.Dict
    action_space: gym.spaces.Discrete
    type_caps: tuple[int, ...]
    n_train: tuple[int, ...]
    type_names: tuple[str, ...]
    #: FlickerFusion's cap table per type (None: never dropped); None: the reference's default tables.
    count_caps: tuple[dict[int, tuple[int, int]] | None, ...] | None = None
    #: Env-config entries of evaluation envs and of FlickerFusion's training envs (see the module docstring).
    evaluation_env_config: Mapping[str, Any] = field(default_factory=dict)
    flicker_fusion_env_config: Mapping[str, Any] = field(default_factory=dict)

    @property
    def n_agents(self) -> int:
        return len(self.agent_ids)

    @property
    def n_entities(self) -> int:
        return int(sum(self.type_caps))

    @property
    def n_features(self) -> int:
        return int(self.observation_space[Keys.ENTITIES].shape[1])

    @property
    def n_actions(self) -> int:
        return int(self.action_space.n)


def check_spaces(obs_space: Any, action_space: Any, *, where: str = "env") -> None:
    """Raise ``ValueError`` naming the offending key if the spaces break the contract."""
    if not isinstance(obs_space, gym.spaces.Dict):
        raise ValueError(
            f"{where}: observation space must be a gymnasium Dict with keys {list(Keys.ALL)} "
            f"(the entity-observation contract), got {type(obs_space).__name__}"
        )
    missing = [k for k in Keys.ALL if k not in obs_space.spaces]
    if missing:
        raise ValueError(f"{where}: observation space lacks key(s) {missing}; required: {list(Keys.ALL)}")
    for key, rank in _REQUIRED_RANK.items():
        sp = obs_space[key]
        if not isinstance(sp, gym.spaces.Box) or len(sp.shape) != rank:
            raise ValueError(f"{where}: observation[{key!r}] must be a Box of rank {rank}, got {sp}")
    e, f = obs_space[Keys.ENTITIES].shape
    for key, shape in (
        (Keys.ENTITY_TYPE, (e,)),
        (Keys.ENTITY_MASK, (e,)),
        (Keys.ENTITY_LAST_ACTION, (e,)),
        (Keys.STATE, (e, f)),
        (Keys.STATE_MASK, (e,)),
        (Keys.STATE_LAST_ACTION, (e,)),
    ):
        if obs_space[key].shape != shape:
            raise ValueError(f"{where}: observation[{key!r}] must have shape {shape}, got {obs_space[key].shape}")
    if not isinstance(action_space, gym.spaces.Discrete):
        raise ValueError(f"{where}: action space must be Discrete, got {action_space}")
    if obs_space[Keys.LAST_ACTION].shape != (int(action_space.n),):
        raise ValueError(
            f"{where}: observation['last_action'] must have shape ({int(action_space.n)},) "
            f"(one-hot of Discrete({int(action_space.n)})), got {obs_space[Keys.LAST_ACTION].shape}"
        )


def unwrap_env(env: Any) -> Any:
    """The single env behind ``env``: the first sub-env of an env runner's vector env, unwrapped."""
    if hasattr(env, "envs"):  # a vectorised multi-agent env on an EnvRunner
        env = env.envs[0]
    return getattr(env, "unwrapped", env)


def inspect_env(env: Any, *, n_train: Mapping[str, int] | Sequence[int] | None = None) -> EnvInfo:
    """Check ``env`` against the contract and read its :class:`EnvInfo` (resets it once)."""
    env = unwrap_env(env)
    agent_ids = tuple(getattr(env, "possible_agents", ()) or ())
    if not agent_ids:
        raise ValueError("env: `possible_agents` must list every agent id that can ever appear")
    obs_space = env.get_observation_space(agent_ids[0])
    act_space = env.get_action_space(agent_ids[0])
    for aid in agent_ids:
        if env.get_observation_space(aid) != obs_space or env.get_action_space(aid) != act_space:
            raise ValueError(f"env: agent {aid!r} has other spaces than {agent_ids[0]!r}; all agents must share them")
    check_spaces(obs_space, act_space)
    obs, _ = env.reset(seed=0)
    if not obs:
        raise ValueError("env: reset() returned no agent observations")
    first = next(iter(obs.values()))
    types = np.asarray(first[Keys.ENTITY_TYPE]).astype(np.int64)
    if np.any(np.diff(types) < 0):
        raise ValueError(f"env: observation['entity_type'] rows must be grouped by type in order, got {types.tolist()}")
    caps = tuple(int(c) for c in np.bincount(types))
    names = tuple(getattr(env, "entity_type_names", ())) or tuple(f"type_{l}" for l in range(len(caps)))
    n_train = n_train if n_train is not None else getattr(env, "n_train", None)
    count_caps = getattr(env, "ff_count_caps", None)
    if count_caps is not None:
        count_caps = tuple(None if t is None else dict(t) for t in per_type(count_caps, names, what="ff_count_caps"))
    return EnvInfo(
        agent_ids,
        obs_space,
        act_space,
        caps,
        resolve_n_train(n_train, caps, names),
        names,
        count_caps=count_caps,
        evaluation_env_config=dict(getattr(env, "evaluation_env_config", None) or {}),
        flicker_fusion_env_config=dict(getattr(env, "flicker_fusion_env_config", None) or {}),
    )


def per_type(value: Mapping[str, Any] | Sequence[Any], names: Sequence[str], *, what: str) -> list[Any]:
    """``value`` (a mapping by type name, or a sequence per type index) as a list in type order."""
    if isinstance(value, Mapping):
        unknown = set(value) - set(names)
        missing = [n for n in names if n not in value]
        if unknown or missing:
            raise ValueError(f"env.{what}: needs exactly the entity types {list(names)}, got {sorted(value)}")
        return [value[n] for n in names]
    values = list(value)
    if len(values) != len(names):
        raise ValueError(f"env.{what}: needs {len(names)} values (one per entity type), got {len(values)}")
    return values


def env_intra_max(env: Any, names: Sequence[str]) -> tuple[int, ...]:
    """The env's ``intra_max`` attribute in type order (0 for every type when it has none)."""
    env = unwrap_env(env)
    value = getattr(env, "intra_max", None)
    if value is None:
        return (0,) * len(names)
    return tuple(int(v) for v in per_type(value, names, what="intra_max"))


def read_env_info(
    env: Any,
    env_config: Mapping | None,
    *,
    n_train: Mapping[str, int] | Sequence[int] | None = None,
    where: str = "env",
) -> EnvInfo:
    """The :class:`EnvInfo` of ``env`` (a registered id or a class, :func:`make_env`) built with
    ``env_config``: one env made, checked (:func:`inspect_env`) and closed."""
    made = make_env(env, env_config, where=where)
    try:
        return inspect_env(made, n_train=n_train)
    finally:
        if hasattr(made, "close"):
            made.close()


def evaluation_env_config(
    env_config: Mapping[str, Any] | None, info: EnvInfo, *, flicker_fusion: bool = False
) -> dict[str, Any]:
    """The env config of evaluation envs for a run trained with ``env_config``: the run's entries,
    less those FlickerFusion's training envs added (``flicker_fusion``), plus the env's
    ``evaluation_env_config`` entries."""
    config = dict(env_config or {})
    if flicker_fusion:
        for key, value in info.flicker_fusion_env_config.items():
            if config.get(key) == value:
                del config[key]
    return {**config, **info.evaluation_env_config}


def register_env_family(prefix: str, register: Any) -> None:
    """Let :func:`make_env` call ``register()`` when an id starting with ``prefix`` is not (or no
    longer: Ray's registry forgets ids at ``ray.shutdown()``) registered."""
    _ENV_FAMILIES[prefix] = register


def make_env(env: Any, env_config: Mapping | None, *, where: str = "env") -> Any:
    """Instantiate ``env`` (a registered id or a class) the way an env runner would; errors name
    the config field ``where``."""
    from ray.rllib.env.env_context import EnvContext
    from ray.tune.registry import ENV_CREATOR, _global_registry

    ctx = EnvContext(dict(env_config or {}), worker_index=0)
    if isinstance(env, str) and not _global_registry.contains(ENV_CREATOR, env):
        for prefix, register in _ENV_FAMILIES.items():
            if env.startswith(prefix):
                register()
    if isinstance(env, str):
        if not _global_registry.contains(ENV_CREATOR, env):
            raise ValueError(
                f"{where}={env!r} is not a registered env id; register it with ray.tune.register_env "
                "(MPEv2 ids 'mpev2/<env>' are registered by `import rllib_ff`) or pass the env class"
            )
        return _global_registry.get(ENV_CREATOR, env)(ctx)
    if callable(env):
        return env(ctx)
    raise ValueError(f"{where} must be a registered env id or a MultiAgentEnv class, got {env!r}")


def resolve_n_train(
    n_train: Mapping[str, int] | Sequence[int] | None, caps: Sequence[int], names: Sequence[str]
) -> tuple[int, ...]:
    """``N_train`` per type index from a mapping by type name, a sequence, or None (= caps)."""
    if n_train is None:
        return tuple(caps)
    if isinstance(n_train, Mapping):
        unknown = set(n_train) - set(names)
        if unknown:
            raise ValueError(f"n_train: unknown entity type(s) {sorted(unknown)}; allowed: {list(names)}")
        values = [int(n_train.get(name, cap)) for name, cap in zip(names, caps)]
    else:
        values = [int(v) for v in n_train]
        if len(values) != len(caps):
            raise ValueError(f"n_train: needs {len(caps)} values (one per entity type), got {len(values)}")
    return check_n_train(values, caps)


def check_n_train(n_train: Sequence[int], type_caps: Sequence[int], *, where: str = "n_train") -> tuple[int, ...]:
    """``n_train`` as a tuple if it holds one int per type with ``1 <= n_train[l] <= type_caps[l]``
    (every type has at least one entity in-domain, and a block holds at most its capacity), else
    ``ValueError`` naming ``where``. The one rule for ``N_train`` (contract, dropout, agent module)."""
    values = list(n_train)
    if len(values) != len(type_caps):
        raise ValueError(
            f"{where} must have one entry per type ({len(type_caps)}, like type_caps={list(type_caps)}), got {values}"
        )
    if any(isinstance(v, bool) or int(v) != v for v in values):
        raise ValueError(f"{where} must be ints, got {values}")
    if any(not 1 <= v <= c for v, c in zip(values, type_caps)):
        raise ValueError(f"{where} must satisfy 1 <= n_train[l] <= type_caps[l] = {list(type_caps)}, got {values}")
    return tuple(int(v) for v in values)


__all__ = [
    "DOMAIN_KEY",
    "NO_LAST_ACTION",
    "TEAM_RETURN",
    "EnvInfo",
    "Keys",
    "check_n_train",
    "check_spaces",
    "env_intra_max",
    "evaluation_env_config",
    "inspect_env",
    "make_env",
    "per_type",
    "read_env_info",
    "register_env_family",
    "resolve_n_train",
    "unwrap_env",
]
