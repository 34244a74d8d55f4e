"""Scripted reference policies that act on the entity observations (for tests and demos).

``heuristic_actions(env, obs)`` maps ``{agent_id: observation}`` to ``{agent_id: action}``:

- spread, adversary: go to the nearest target;
- tag, repel: run from the nearest adversary, and back to the centre when near the edge;
- guard: go to the nearest target but stop short of touching it (stand-off 0.25);
- hunt: go to the nearest adversary.

A desired direction becomes the discrete action whose unit force points most along it
(``no_action`` when the direction is shorter than 0.05).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from mpev2.core import ACTION_DIRECTIONS, Keys
from mpev2.domains import ENTITY_TYPES

POLICIES = ("random", "heuristic")
DEADBAND = 0.05
EDGE = {"tag": 2.0, "repel": 2.5}
GUARD_STANDOFF = 0.25


def direction_to_action(direction: np.ndarray) -> np.ndarray:
    """``(n, 2)`` desired directions -> ``(n,)`` discrete actions."""
    act = (direction @ ACTION_DIRECTIONS.T).argmax(axis=1)
    act[np.sqrt((direction**2).sum(-1)) < DEADBAND] = 0
    return act


def _nearest(obs: Mapping, type_index: int, n_types: int) -> tuple[np.ndarray, np.ndarray]:
    """Own position and the offset to the nearest visible entity of a type."""
    ent = obs[Keys.ENTITIES]
    pos = ent[:, n_types : n_types + 2]
    mine = pos[0]
    visible = (obs[Keys.ENTITY_MASK] == 1) & (obs[Keys.ENTITY_TYPE] == type_index)
    visible[0] = False  # never oneself
    if not visible.any():
        return mine, np.zeros(2)
    cand = pos[visible] - mine
    return mine, cand[np.argmin((cand**2).sum(-1))]


def heuristic_direction(env: str, obs: Mapping) -> np.ndarray:
    """The heuristic's desired direction for one agent's observation."""
    n_types = len(ENTITY_TYPES[env])
    if env in ("spread", "adversary", "guard"):
        target = 1 if env != "adversary" else 2
        _, offset = _nearest(obs, target, n_types)
        if env == "guard":
            dist = np.sqrt((offset**2).sum())
            return offset * max(dist - GUARD_STANDOFF, 0.0) / max(dist, 1e-9)
        return offset
    if env == "hunt":
        return _nearest(obs, 1, n_types)[1]
    mine, offset = _nearest(obs, 1, n_types)
    away = -offset / max(float(np.sqrt((offset**2).sum())), 1e-9)
    edge = EDGE[env]
    back = -mine * max(float(np.abs(mine).max()) - 0.7 * edge, 0.0)
    return away + 4.0 * back


def heuristic_actions(env: str, obs: Mapping[str, Mapping]) -> dict[str, int]:
    """Actions of the env's heuristic for every agent in ``obs``."""
    if not obs:
        return {}
    ids = list(obs)
    dirs = np.stack([heuristic_direction(env, obs[a]) for a in ids])
    return dict(zip(ids, direction_to_action(dirs).tolist()))
