"""One finished RLlib ``MultiAgentEpisode`` -> time-aligned joint numpy arrays (QMIX's replay unit).

QMIX needs, per env step, the joint observation / action / presence of every agent slot plus the
global state and the team reward. RLlib stores a ``MultiAgentEpisode`` as one
``SingleAgentEpisode`` per agent on that agent's own clock; :func:`episode_to_arrays` converts it
ONCE (on the env runner) into dense arrays on the env clock, so the replay buffer and the learner
never touch episode objects again.

Layout
------
With ``T`` env steps (``len(episode)``), ``N = len(agent_ids)`` agent slots (``agent_ids[k]`` owns
slot ``k``; for MPEv2 ``"agent_k"`` <-> slot ``k``), ``E`` entity rows, ``F`` features and ``A``
actions, the keys (:class:`EpisodeCols`) are:

==========================  ==================  =======  ==================================================
key                         shape               dtype    meaning
==========================  ==================  =======  ==================================================
``obs_entities``            ``[T+1, N, E, F]``  float32  agent ``k``'s ``entities`` observation at env t
``obs_entity_mask``         ``[T+1, N, E]``     int8     agent ``k``'s ``entity_mask`` at env t
``obs_last_action``         ``[T+1, N, A]``     float32  agent ``k``'s ``last_action`` at env t
``obs_entity_last_action``  ``[T+1, N, E]``     int8     agent ``k``'s ``entity_last_action`` at env t
                                                         (-1 where the agent has no observation)
``state``                   ``[T+1, E, F]``     float32  global state at env t (from any present agent)
``state_mask``              ``[T+1, E]``        int8     global state mask at env t
``state_last_action``       ``[T+1, E]``        int8     global ``state_last_action`` at env t
``present``                 ``[T+1, N]``        bool     agent ``k`` has an observation at env t
``active``                  ``[T+1, N]``        bool     present and acts at t (not its terminal obs);
                                                         at ``t=T``: present and truncated (not terminated)
``actions``                 ``[T, N]``          int64    action agent ``k`` took at env t (0 if none)
``reward``                  ``[T]``             float32  team reward of env step ``t -> t+1``
``terminated``              ``[T]``             bool     True only at ``T-1`` and only if the episode
                                                         ended by termination (not truncation)
``truncated``               ``[T]``             bool     True only at ``T-1`` and only if the episode
                                                         ended by truncation (the env's time limit)
``filled``                  ``[T]``             bool     all True (the replay pads with False)
``entity_type``             ``[E]``             int8     type index per entity row (constant)
==========================  ==================  =======  ==================================================

``t = 0`` is the reset observation, ``t = T`` the final one. Observation entries are zero where
the agent has no observation at ``t``.

RLlib ``MultiAgentEpisode`` semantics this relies on (ray 2.60, verified in ``tests/test_episodes.py``)
----------------------------------------------------------------------------------------------------
- ``episode.env_t_to_agent_t[aid]`` is an ``InfiniteLookbackBuffer`` whose ``data`` has one entry
  per env t (``T+1`` entries for every agent that ever appeared, terminated agents included): the
  agent's own step index, or ``"S"`` (``MultiAgentEpisode.SKIP_ENV_TS_TAG``) where the agent has no
  observation. An agent entering at env t starts with ``t`` skip tags. It is a ``defaultdict``:
  never index it with an id that is not in ``agent_episodes``.
- ``agent_episodes[aid].get_rewards()[j]`` is the reward after the agent's ``j``-th action, i.e.
  of env step ``t -> t+1`` where ``t`` maps to agent step ``j``. The reward an agent receives in
  the step that first shows it (before it ever acted) goes to the episode's
  ``_hanging_rewards_begin`` and is DISCARDED when the episode ends; so the team reward of env
  step ``t`` is read from an agent that acted at ``t`` and observed ``t+1``.
- When the episode is truncated, RLlib also sets ``episode.is_terminated = True`` (every agent is
  "done") and marks every remaining ``SingleAgentEpisode`` terminated AND truncated. Hence
  ``terminated`` here is ``is_terminated and not is_truncated``, and an agent present at ``T`` is
  active there iff its ``SingleAgentEpisode.is_truncated``. (An agent that leaves exactly in the
  truncation step therefore counts as truncated: RLlib does not keep the difference.)
- An agent whose first observation comes in the episode's last step is not stored by RLlib at
  all (it never acts), so it is not ``present`` at ``T`` here either.

Assumptions: a finished episode that starts at env t 0 (no ``cut()`` chunk; what
``MultiAgentEnvRunner.sample(num_episodes=...)`` returns), Dict observations with the
``rllib_ff.contract.Keys`` entries, simultaneous moves (every present agent acts every step until it leaves).
Both numpy'ized (``to_numpy()``, the env runner's default) and list-based episodes are accepted.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from ray.rllib.env.multi_agent_episode import MultiAgentEpisode

from rllib_ff.contract import NO_LAST_ACTION, Keys


class EpisodeCols:
    """Keys of :func:`episode_to_arrays`'s dict (see the module docstring for shapes/dtypes)."""

    OBS_ENTITIES = "obs_entities"
    OBS_ENTITY_MASK = "obs_entity_mask"
    OBS_LAST_ACTION = "obs_last_action"
    OBS_ENTITY_LAST_ACTION = "obs_entity_last_action"
    STATE = "state"
    STATE_MASK = "state_mask"
    STATE_LAST_ACTION = "state_last_action"
    PRESENT = "present"
    ACTIVE = "active"
    ACTIONS = "actions"
    REWARD = "reward"
    TERMINATED = "terminated"
    TRUNCATED = "truncated"
    FILLED = "filled"
    ENTITY_TYPE = "entity_type"

    #: Keys with a leading ``T+1`` (observation-time) axis.
    OBS_TIME = (
        OBS_ENTITIES,
        OBS_ENTITY_MASK,
        OBS_LAST_ACTION,
        OBS_ENTITY_LAST_ACTION,
        STATE,
        STATE_MASK,
        STATE_LAST_ACTION,
        PRESENT,
        ACTIVE,
    )
    #: Keys with a leading ``T`` (transition-time) axis.
    STEP_TIME = (ACTIONS, REWARD, TERMINATED, TRUNCATED, FILLED)
    #: Keys without a time axis.
    STATIC = (ENTITY_TYPE,)
    #: Keys with an agent-slot axis (axis 1 of an episode, axis 2 of a replay batch).
    AGENT_AXIS = (OBS_ENTITIES, OBS_ENTITY_MASK, OBS_LAST_ACTION, OBS_ENTITY_LAST_ACTION, PRESENT, ACTIVE, ACTIONS)
    ALL = OBS_TIME + STEP_TIME + STATIC


_SKIP = MultiAgentEpisode.SKIP_ENV_TS_TAG


def _agent_steps(mapping: Any, n: int) -> np.ndarray:
    """``env_t_to_agent_t`` buffer -> int64 ``[n]`` agent step per env t, ``-1`` where skipped."""
    data = mapping.data[mapping.lookback :]
    out = np.full(n, -1, dtype=np.int64)
    m = min(len(data), n)
    out[:m] = [-1 if x == _SKIP else int(x) for x in data[:m]]
    return out


def _as_dict_of_arrays(obs: Any) -> Mapping[str, np.ndarray]:
    """``get_observations()`` of a numpy'ized (dict of arrays) or list-based (list of dicts) episode."""
    if isinstance(obs, Mapping):
        return obs
    return {
        key: np.stack([o[key] for o in obs])
        for key in (
            Keys.ENTITIES,
            Keys.ENTITY_MASK,
            Keys.LAST_ACTION,
            Keys.ENTITY_LAST_ACTION,
            Keys.STATE,
            Keys.STATE_MASK,
            Keys.STATE_LAST_ACTION,
            Keys.ENTITY_TYPE,
        )
    }


def episode_to_arrays(episode: MultiAgentEpisode, *, agent_ids: Sequence[str]) -> dict[str, np.ndarray]:
    """Convert one finished ``MultiAgentEpisode`` into time-aligned joint arrays.

    Args:
        episode: a finished episode starting at env t 0, e.g. from
            ``MultiAgentEnvRunner.sample(num_episodes=...)``.
        agent_ids: every id that can appear (the env's ``possible_agents``); ``agent_ids[k]``
            owns agent slot ``k``.

    Returns:
        ``{EpisodeCols.*: array}`` as in the module docstring.

    Raises:
        ValueError: the episode is not finished, is a ``cut()`` chunk, has an agent id not in
            ``agent_ids``, has no agents, or has an env step without an agent that acted in it
            and observed its outcome (no team reward to read).
    """
    if not episode.is_done:
        raise ValueError("episode_to_arrays needs a finished episode (is_terminated or is_truncated)")
    if episode.env_t_started != 0:
        raise ValueError(
            f"episode_to_arrays needs a whole episode, got a chunk starting at env t {episode.env_t_started}"
        )
    slots = {aid: k for k, aid in enumerate(agent_ids)}
    if len(slots) != len(agent_ids):
        raise ValueError(f"agent_ids has duplicates: {list(agent_ids)}")
    unknown = sorted(set(episode.agent_episodes) - set(slots))
    if unknown:
        raise ValueError(f"episode has agent id(s) {unknown} that are not in agent_ids {list(agent_ids)}")
    if not episode.agent_episodes:
        raise ValueError("episode has no agents")

    t_len = episode.env_t
    n = len(agent_ids)
    per_agent = []
    for aid, sa in episode.agent_episodes.items():
        steps = _agent_steps(episode.env_t_to_agent_t[aid], t_len + 1)
        per_agent.append((slots[aid], sa, steps, _as_dict_of_arrays(sa.get_observations())))

    first_obs = per_agent[0][3]
    e, f = first_obs[Keys.ENTITIES].shape[1:]
    a_dim = first_obs[Keys.LAST_ACTION].shape[1]
    obs_ent = np.zeros((t_len + 1, n, e, f), np.float32)
    obs_mask = np.zeros((t_len + 1, n, e), np.int8)
    obs_last = np.zeros((t_len + 1, n, a_dim), np.float32)
    obs_row_last = np.full((t_len + 1, n, e), NO_LAST_ACTION, np.int8)
    state = np.zeros((t_len + 1, e, f), np.float32)
    state_mask = np.zeros((t_len + 1, e), np.int8)
    state_last = np.full((t_len + 1, e), NO_LAST_ACTION, np.int8)
    have_state = np.zeros(t_len + 1, bool)
    present = np.zeros((t_len + 1, n), bool)
    active = np.zeros((t_len + 1, n), bool)
    actions = np.zeros((t_len, n), np.int64)
    reward = np.zeros(t_len, np.float32)
    have_reward = np.zeros(t_len, bool)

    for k, sa, steps, obs in per_agent:
        pres = steps >= 0
        t_obs = np.flatnonzero(pres)
        j_obs = steps[t_obs]
        present[t_obs, k] = True
        obs_ent[t_obs, k] = obs[Keys.ENTITIES][j_obs]
        obs_mask[t_obs, k] = obs[Keys.ENTITY_MASK][j_obs]
        obs_last[t_obs, k] = obs[Keys.LAST_ACTION][j_obs]
        obs_row_last[t_obs, k] = obs[Keys.ENTITY_LAST_ACTION][j_obs]
        need = pres & ~have_state
        if need.any():
            t_need = np.flatnonzero(need)
            state[t_need] = obs[Keys.STATE][steps[t_need]]
            state_mask[t_need] = obs[Keys.STATE_MASK][steps[t_need]]
            state_last[t_need] = obs[Keys.STATE_LAST_ACTION][steps[t_need]]
            have_state |= need

        n_acts = len(sa)
        acts_at = pres[:-1] & (steps[:-1] < n_acts)
        t_act = np.flatnonzero(acts_at)
        if t_act.size:
            j_act = steps[t_act]
            actions[t_act, k] = np.asarray(sa.get_actions())[j_act]
            active[t_act, k] = True
            # Complete steps (acted at t, observed t+1): their reward is the team reward of step t.
            done_step = steps[t_act + 1] == j_act + 1
            t_rew = t_act[done_step]
            reward[t_rew] = np.asarray(sa.get_rewards(), dtype=np.float32)[j_act[done_step]]
            have_reward[t_rew] = True
        active[t_len, k] = pres[t_len] and sa.is_truncated

    if not have_reward.all():
        missing = np.flatnonzero(~have_reward).tolist()
        raise ValueError(
            f"env step(s) {missing} have no agent that acted in them and observed the next step, so there is "
            "no team reward to read; episode_to_arrays needs simultaneous moves (every present agent acts every step)"
        )
    terminated = np.zeros(t_len, bool)
    truncated = np.zeros(t_len, bool)
    if t_len:
        truncated[-1] = bool(episode.is_truncated)
        terminated[-1] = not truncated[-1]  # a finished episode ends by one or the other
    return {
        EpisodeCols.OBS_ENTITIES: obs_ent,
        EpisodeCols.OBS_ENTITY_MASK: obs_mask,
        EpisodeCols.OBS_LAST_ACTION: obs_last,
        EpisodeCols.OBS_ENTITY_LAST_ACTION: obs_row_last,
        EpisodeCols.STATE: state,
        EpisodeCols.STATE_MASK: state_mask,
        EpisodeCols.STATE_LAST_ACTION: state_last,
        EpisodeCols.PRESENT: present,
        EpisodeCols.ACTIVE: active,
        EpisodeCols.ACTIONS: actions,
        EpisodeCols.REWARD: reward,
        EpisodeCols.TERMINATED: terminated,
        EpisodeCols.TRUNCATED: truncated,
        EpisodeCols.FILLED: np.ones(t_len, bool),
        EpisodeCols.ENTITY_TYPE: np.asarray(first_obs[Keys.ENTITY_TYPE][0], dtype=np.int8).copy(),
    }


def team_return(arrays: Mapping[str, np.ndarray]) -> float:
    """Team return of one converted episode: the sum of its per-step team rewards."""
    return float(np.sum(arrays[EpisodeCols.REWARD], dtype=np.float64))
