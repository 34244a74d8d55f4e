"""MPEv2 as a PettingZoo ``ParallelEnv`` with a dynamic agent set.

``mpev2.parallel_env(env, domain="in_domain", *, evaluation=False, render_mode=None,
max_entities=None, composition_weights="uniform")``:

- ``env``: one of ``mpev2.ENVS``; ``domain``: one of ``mpev2.DOMAINS`` or a custom
  :class:`mpev2.Domain` (e.g. with entities that leave).
- ``evaluation``: entry steps drawn from ``[10, t_max - 10)`` instead of ``[0, t_max)``.
- ``render_mode``: ``None`` or ``"rgb_array"``.
- ``max_entities``: slot capacity, ``None`` (maximum over the env's domains, so one run can be
  trained in-domain and evaluated OOD with the same shapes), an int for every type, or a
  mapping ``{type_name: slots}`` (types left out keep the default).
- ``composition_weights``: ``"uniform"`` (every reset count equally likely) or
  ``"flicker_fusion"`` (the reset count ``n`` of every type weighted by ``(c_init + 1) *
  (c_intra + 1)`` of FlickerFusion's cap table, as the reference code samples FlickerFusion's
  training episodes; see :mod:`mpev2.domains`).

Agents are ``"agent_0" ... "agent_{cap-1}"`` (``possible_agents``), numbered in order of
appearance; ids are never reused. An agent whose entry is drawn at step ``s`` appears in the
observations that the ``s``-th step returns and acts from the next step (one drawn at ``s = 0``
never enters); an agent that leaves is ``terminated`` in its last step and removed from
``agents``. All agents are truncated at ``t_max``. Every present
agent gets the same team reward. Per step, every agent's info is one shared dict
``{"team_return": <episode team return so far>, "entity_counts": {type_name: n}}``.
Actions must be given only for agents in ``agents``; a missing agent's action is ``no_action``.

``reset(seed=s)`` re-seeds the env's single ``numpy`` generator (composition, positions, entry
steps, scripted bots); ``reset()`` continues it.
"""

from __future__ import annotations

import operator
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from pettingzoo import ParallelEnv

from mpev2.core import N_ACTIONS, NO_LAST_ACTION, Keys, Simulation
from mpev2.domains import (
    DOMAINS,
    ENTITY_TYPES,
    Domain,
    check_env,
    default_capacity,
    ff_count_caps,
    get_domain,
    intra_max,
    n_train,
)
from mpev2.scenarios import SCENARIOS
from mpev2.spaces import entity_observation_space

RENDER_MODES = ("rgb_array",)
TEAM_RETURN = "team_return"
ENTITY_COUNTS = "entity_counts"


def resolve_capacity(env: str, domain: Domain, max_entities: int | Mapping[str, int] | None) -> dict[str, int]:
    """Slots per type for ``max_entities`` (see module docstring), checked against ``domain``."""
    types = ENTITY_TYPES[env]
    cap = default_capacity(env)
    if isinstance(max_entities, Mapping):
        unknown = set(max_entities) - set(types)
        if unknown:
            raise ValueError(f"max_entities: unknown entity type(s) {sorted(unknown)}; allowed: {list(types)}")
        cap.update(max_entities)
    elif max_entities is not None:
        if isinstance(max_entities, bool) or not isinstance(max_entities, int):
            raise ValueError(f"max_entities must be None, an int or a mapping type -> int, got {max_entities!r}")
        cap = dict.fromkeys(types, max_entities)
    for t in types:
        need = domain.max_spawned(t)
        if not isinstance(cap[t], int) or cap[t] < need:
            raise ValueError(
                f"max_entities[{t!r}]={cap[t]!r} is too small: domain {domain.name!r} can spawn {need} "
                f"{t} entities in one episode; allowed: an int >= {need}"
            )
    return cap


class MPEv2ParallelEnv(ParallelEnv):
    """PettingZoo parallel MPEv2 env (see the module docstring for the arguments)."""

    metadata = {"render_modes": list(RENDER_MODES), "name": "mpev2", "is_parallelizable": True, "render_fps": 10}

    def __init__(
        self,
        env: str,
        domain: str | Domain = "in_domain",
        *,
        evaluation: bool = False,
        render_mode: str | None = None,
        max_entities: int | Mapping[str, int] | None = None,
        composition_weights: str = "uniform",
    ) -> None:
        check_env(env)
        dom = get_domain(env, domain).with_composition_weights(env, composition_weights)
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(f"Unknown render_mode {render_mode!r}; allowed: {[None, *RENDER_MODES]}")
        if not isinstance(evaluation, bool):
            raise ValueError(f"evaluation must be a bool, got {evaluation!r}")
        self.env_name = env
        self.domain = dom
        self.evaluation = evaluation
        self.render_mode = render_mode
        self.scenario = SCENARIOS[env]()
        self.capacity = resolve_capacity(env, dom, max_entities)
        self.sim = Simulation(self.scenario, dom, self.capacity, evaluation=evaluation)
        w = self.sim.world
        self.metadata = {**self.metadata, "name": f"mpev2_{env}"}
        self.possible_agents = [f"agent_{k}" for k in range(int(w.caps[0]))]
        self.agents: list[str] = []
        self._obs_space = entity_observation_space(w.n_slots, w.n_features, n_types=w.n_types, n_actions=N_ACTIONS)
        self._act_space = gym.spaces.Discrete(N_ACTIONS)
        self.observation_spaces = dict.fromkeys(self.possible_agents, self._obs_space)
        self.action_spaces = dict.fromkeys(self.possible_agents, self._act_space)
        self._rng: np.random.Generator | None = None

    # ------------------------------------------------------------------ spaces
    def observation_space(self, agent: str) -> gym.spaces.Dict:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> gym.spaces.Discrete:
        return self.action_spaces[agent]

    @property
    def n_train(self) -> dict[str, int]:
        """In-domain maximum per entity type (FlickerFusion's ``N_train``)."""
        return n_train(self.env_name)

    @property
    def ff_count_caps(self) -> dict[str, dict[int, tuple[int, int]] | None]:
        """FlickerFusion's cap table per type, ``n_reset -> (c_init, c_intra)``; None: never dropped."""
        # Plain dicts: they travel with checkpoints, which pickle them (a mappingproxy does not).
        return {t: None if table is None else dict(table) for t, table in ff_count_caps(self.env_name).items()}

    @property
    def intra_max(self) -> dict[str, int]:
        """Most entities of every type this env's domain adds during an episode."""
        return intra_max(self.env_name, self.domain)

    # ------------------------------------------------------------------ API
    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0):
            raise ValueError(f"reset(seed=...) must be None or an int >= 0, got {seed!r}")
        if seed is not None or self._rng is None:
            self._rng = np.random.default_rng(seed)
        self.sim.reset(self._rng)
        obs, info = self._observe()
        self.agents = list(obs)
        return obs, dict.fromkeys(obs, info)

    def step(self, actions: Mapping[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        index = self._index
        acts = np.zeros(len(index), dtype=np.int64)
        for aid, a in actions.items():
            i = index.get(aid)
            if i is None:
                raise ValueError(f"Action for agent {aid!r}, which is not present; present agents: {self.agents}")
            try:
                ai = operator.index(a)
            except TypeError:
                raise ValueError(f"Action for {aid!r} must be an int in [0, {N_ACTIONS}), got {a!r}") from None
            if not 0 <= ai < N_ACTIONS:
                raise ValueError(f"Action for {aid!r} must be an int in [0, {N_ACTIONS}), got {a!r}")
            acts[i] = ai
        res = self.sim.step(acts)
        obs, info = self._observe()
        ids = list(obs)
        left = {self.possible_agents[s] for s in res.left}
        rewards = dict.fromkeys(ids, res.reward)
        terminations = {aid: aid in left for aid in ids} if left else dict.fromkeys(ids, False)
        truncations = dict.fromkeys(ids, res.truncated)
        self.agents = [] if res.truncated else [a for a in ids if a not in left]
        return obs, rewards, terminations, truncations, dict.fromkeys(ids, info)

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            return None
        from mpev2.render import render_world

        return render_world(self.sim.world, self.scenario)

    def close(self) -> None:
        pass

    # ------------------------------------------------------------------ helpers
    def _observe(self) -> tuple[dict[str, dict], dict]:
        w, sim = self.sim.world, self.sim
        ents, mask, state, smask = w.observe()
        ent_last, state_last = w.observe_rows(sim.last_action_index(), NO_LAST_ACTION)
        slots = w.slots(0)
        last = sim.last_action[slots - w.offsets[0]]
        ids = [self.possible_agents[s] for s in slots]
        # Position of each acting agent in the action array of the next step.
        self._index = {self.possible_agents[s]: i for i, s in enumerate(sim.acting_agents())}
        et = w.entity_type
        obs = {
            aid: {
                Keys.ENTITIES: ents[i],
                Keys.ENTITY_TYPE: et,
                Keys.ENTITY_MASK: mask[i],
                Keys.LAST_ACTION: last[i],
                Keys.ENTITY_LAST_ACTION: ent_last[i],
                Keys.STATE: state,
                Keys.STATE_MASK: smask,
                Keys.STATE_LAST_ACTION: state_last,
            }
            for i, aid in enumerate(ids)
        }
        counts = dict(zip(w.type_names, w.counts.tolist()))
        return obs, {TEAM_RETURN: sim.team_return, ENTITY_COUNTS: counts}


#: Keyword arguments of :func:`parallel_env` (and config keys of the RLlib env, with ``seed``).
ENV_KWARGS = ("evaluation", "render_mode", "max_entities", "composition_weights")


def parallel_env(env: str, domain: str | Domain = "in_domain", **kwargs: Any) -> MPEv2ParallelEnv:
    """Make a PettingZoo ``ParallelEnv`` for ``env`` in ``domain`` (see module docstring).

    Keyword arguments: ``evaluation``, ``render_mode``, ``max_entities``, ``composition_weights``;
    anything else is a ``ValueError`` that names it.
    """
    unknown = sorted(set(kwargs) - set(ENV_KWARGS))
    if unknown:
        raise ValueError(f"Unknown keyword argument(s) {unknown}; allowed: {list(ENV_KWARGS)}")
    return MPEv2ParallelEnv(env, domain, **kwargs)


__all__ = ["DOMAINS", "ENTITY_COUNTS", "ENV_KWARGS", "TEAM_RETURN", "MPEv2ParallelEnv", "parallel_env"]
