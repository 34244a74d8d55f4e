"""The env <-> algorithm observation contract, checked once per config.

Any RLlib ``MultiAgentEnv`` can be trained by ``rllib_ff`` if every agent's observation space
is a ``gymnasium.spaces.Dict`` with (see ``mpev2.core`` for MPEv2's layout):

- ``entities`` ``Box (E, F)``: one row per entity slot, rows grouped by entity type in fixed
  blocks, present entities packed first within a block, the agent's own row first;
- ``entity_type`` ``Box (E,)`` int: the type index of every row (constant over a run);
- ``entity_mask`` ``Box (E,)``: 1 where the row holds a present entity;
- ``last_action`` ``Box (A,)``: one-hot previous action, ``A`` = the ``Discrete(A)`` actions;
- ``state`` ``Box (E, F)`` and ``state_mask`` ``Box (E,)``: global state for the mixer.

Rewards and infos: every present agent receives the same team reward each step (the learner
reads it from any agent), and every agent's info carries ``"team_return"``, the episode's team
return so far (evaluation and all tables report it). Agents that leave are ``terminated``.

Agent ids must be listed in ``possible_agents`` (the joint arrays have one slot per id) and
all agents share one observation and action space. ``N_train`` (slots per type read by the MLP
backbone and FlickerFusion's in-domain counts) comes from the config, else from an ``n_train``
attribute of the env (a mapping type name -> int or a sequence per type index), else it is the
full block size of every type. An optional ``entity_type_names`` attribute names the types.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from mpev2 import Keys

_REQUIRED_RANK = {
    Keys.ENTITIES: 2,
    Keys.ENTITY_TYPE: 1,
    Keys.ENTITY_MASK: 1,
    Keys.LAST_ACTION: 1,
    Keys.STATE: 2,
    Keys.STATE_MASK: 1,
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
        (Keys.STATE, (e, f)),
        (Keys.STATE_MASK, (e,)),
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


def _unwrap(env: Any) -> Any:
    if hasattr(env, "envs"):  # a vectorised multi-agent env on an EnvRunner
        env = env.envs[0]
    return getattr(env, "unwrapped", env)


def inspect_env(env: Any, *, n_train: Mapping[str, int] | Sequence[int] | None = None) -> EnvInfo:
    """Check ``env`` against the contract and read its :class:`EnvInfo` (resets it once)."""
    env = _unwrap(env)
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
    return EnvInfo(agent_ids, obs_space, act_space, caps, resolve_n_train(n_train, caps, names), names)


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
    for name, v, cap in zip(names, values, caps):
        if not 1 <= v <= cap:
            raise ValueError(f"n_train[{name!r}]={v} must be in [1, {cap}] (the type's slot capacity)")
    return tuple(values)
