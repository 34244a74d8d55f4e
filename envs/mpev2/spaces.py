"""The observation space of the entity-observation contract, built in one place.

``entity_observation_space(E, F, n_types=L, n_actions=A)`` is the ``gymnasium.spaces.Dict``
every agent of an MPEv2 env (and of any env that ``rllib_ff`` trains) observes; see
``mpev2.core`` for what the keys hold.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from mpev2.core import NO_LAST_ACTION, Keys


def entity_observation_space(
    n_entities: int,
    n_features: int,
    *,
    n_types: int,
    n_actions: int,
    low: float = -np.inf,
    high: float = np.inf,
) -> gym.spaces.Dict:
    """Dict space with ``entities``/``state`` ``(E, F)`` in ``[low, high]``, int8 ``entity_type``
    in ``[0, n_types - 1]``, int8 masks, a one-hot ``last_action`` ``(A,)`` and int8
    ``entity_last_action``/``state_last_action`` ``(E,)`` in ``[-1, A - 1]``."""
    table = gym.spaces.Box(low, high, (n_entities, n_features), np.float32)
    row_actions = gym.spaces.Box(NO_LAST_ACTION, n_actions - 1, (n_entities,), np.int8)
    return gym.spaces.Dict(
        {
            Keys.ENTITIES: table,
            Keys.ENTITY_TYPE: gym.spaces.Box(0, n_types - 1, (n_entities,), np.int8),
            Keys.ENTITY_MASK: gym.spaces.Box(0, 1, (n_entities,), np.int8),
            Keys.LAST_ACTION: gym.spaces.Box(0.0, 1.0, (n_actions,), np.float32),
            Keys.ENTITY_LAST_ACTION: row_actions,
            Keys.STATE: gym.spaces.Box(low, high, (n_entities, n_features), np.float32),
            Keys.STATE_MASK: gym.spaces.Box(0, 1, (n_entities,), np.int8),
            Keys.STATE_LAST_ACTION: row_actions,
        }
    )
