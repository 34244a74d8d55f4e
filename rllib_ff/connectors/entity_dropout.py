"""FlickerFusion's entity dropout (SPEC.md section 5): a numpy core and an env-to-module connector.

Observation layout (``mpev2.core``, ``rllib_ff.contract``): ``entities`` ``(E, F)`` and
``entity_mask`` ``(E,)`` hold the entity rows grouped by type in fixed blocks of ``type_caps[l]``
rows, present entities first; type 0 is the learning agents and row 0 is the observing agent.

What is dropped, per agent (one row of the batch), freshly at every call (= every step); ``n_l`` is
the number of present rows in the type-``l`` block of that agent's observation, and the
*droppable* rows are the present rows except row 0 (the agent itself is never dropped):

- evaluation (``explore=False``), ``mode="domain_aware"`` (DAED, paper Algorithm 2): exactly
  ``max(0, n_l - n_train[l])`` droppable rows of every type, chosen uniformly without replacement.
  In-domain (``n_l <= n_train[l]``) nothing is dropped.
- training (``explore=True``, paper Algorithm 1, any ``mode``): ``Delta_l`` is drawn uniformly from
  the integers ``0..(number of droppable rows of type l)``, i.e. ``0..n_l`` for every other type
  and ``0..n_0 - 1`` for the agent's own type (so at least one own-type entity, the agent itself,
  always remains; the own-type count is drawn uniformly over the allowed values, not clipped).
  ``n_l`` is the count the agent observes, which equals the episode's in-domain composition
  ``N_hat`` of Algorithm 1 when every entity is visible. Then ``Delta_l`` uniformly chosen
  droppable rows are dropped.
- ``mode="uniform"`` (the "without DA" ablation): the training draw above at evaluation too.

Output: per type block the kept rows are packed, in their original order, into the first rows of
the block, the rest of the block is zero, and ``entity_mask`` is 1 exactly on the kept rows. The
MLP backbone (reading the first ``n_train[l]`` rows of every block) thus sees exactly the kept
entities; attention masks the dropped ones out. Nothing else (``entity_type``, ``last_action``,
``state``, ``state_mask``) is changed, and nothing has parameters.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from ray.rllib.connectors.connector_v2 import ConnectorV2

MODES = ("domain_aware", "uniform")
ENTITIES = "entities"
ENTITY_MASK = "entity_mask"


def _check_layout(type_caps: Sequence[int], n_train: Sequence[int], mode: str) -> tuple[tuple[int, ...], np.ndarray]:
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    try:
        caps = tuple(int(c) for c in type_caps)
        ntr = np.asarray([int(n) for n in n_train], dtype=np.int64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"type_caps and n_train must be sequences of ints, got {type_caps!r}, {n_train!r}") from err
    if not caps or any(c < 1 for c in caps):
        raise ValueError(f"type_caps must be a non-empty sequence of ints >= 1 (rows per type block), got {caps}")
    if len(ntr) != len(caps):
        raise ValueError(f"n_train must have one entry per type ({len(caps)}, like type_caps={caps}), got {list(ntr)}")
    if np.any(ntr < 0) or np.any(ntr > np.asarray(caps)):
        raise ValueError(f"n_train must satisfy 0 <= n_train[l] <= type_caps[l] = {caps}, got {list(ntr)}")
    return caps, ntr


def drop_entities(
    entities: np.ndarray,
    entity_mask: np.ndarray,
    *,
    type_caps: Sequence[int],
    n_train: Sequence[int],
    mode: str = "domain_aware",
    explore: bool,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Entity dropout on a batch of agent observations (see the module docstring for the rule).

    Args:
        entities: ``[B, E, F]`` entity rows of ``B`` agent observations (row 0 = the agent itself).
        entity_mask: ``[B, E]``, nonzero where a row holds a present entity.
        type_caps: rows per type block, ``sum(type_caps) == E``; type 0 is the agents' own type.
        n_train: in-domain maximum per type, ``0 <= n_train[l] <= type_caps[l]``.
        mode: ``"domain_aware"`` (DAED) or ``"uniform"`` (the "without DA" ablation).
        explore: True = training draw (Algorithm 1), False = evaluation (``mode`` decides).
        rng: the generator for all draws (every row and every call draws independently).

    Returns:
        New ``(entities, entity_mask)`` arrays with the inputs' shapes and dtypes (inputs untouched).
    """
    caps, ntr = _check_layout(type_caps, n_train, mode)
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    entities = np.asarray(entities)
    entity_mask = np.asarray(entity_mask)
    if entities.ndim != 3:
        raise ValueError(f"entities must have shape [B, E, F], got shape {entities.shape}")
    if entity_mask.shape != entities.shape[:2]:
        raise ValueError(f"entity_mask must have shape [B, E] = {entities.shape[:2]}, got {entity_mask.shape}")
    if sum(caps) != entities.shape[1]:
        raise ValueError(f"sum(type_caps) = {sum(caps)} must equal the number of entity rows E = {entities.shape[1]}")

    n_rows = entities.shape[0]
    out_ent = np.zeros_like(entities)
    out_mask = np.zeros_like(entity_mask)
    if n_rows == 0:
        return out_ent, out_mask
    sampled = explore or mode == "uniform"
    start = 0
    for l, cap in enumerate(caps):
        block = slice(start, start + cap)
        start += cap
        present = entity_mask[:, block] != 0  # [B, cap]
        droppable = present.copy()
        if l == 0:
            droppable[:, 0] = False  # the agent itself
        n_droppable = droppable.sum(axis=1)  # [B]
        if sampled:
            n_drop = rng.integers(0, n_droppable + 1)  # uniform over 0..n_droppable, per row
        else:
            n_drop = np.clip(present.sum(axis=1) - ntr[l], 0, n_droppable)
        # Uniform subset of size n_drop among the droppable rows: the n_drop smallest random keys.
        keys = np.where(droppable, rng.random(present.shape), np.inf)
        ranks = np.argsort(np.argsort(keys, axis=1, kind="stable"), axis=1, kind="stable")
        keep = present & ~(droppable & (ranks < n_drop[:, None]))
        # Pack the kept rows first, in their original order (stable sort on "not kept").
        src = np.argsort(~keep, axis=1, kind="stable")
        filled = np.arange(cap)[None, :] < keep.sum(axis=1)[:, None]
        packed = np.take_along_axis(entities[:, block], src[:, :, None], axis=1)
        out_ent[:, block] = np.where(filled[:, :, None], packed, 0)
        out_mask[:, block] = filled
    return out_ent, out_mask


def entity_dropout_obs_transform(
    type_caps: Sequence[int], n_train: Sequence[int], mode: str = "domain_aware", *, explore: bool = False
) -> Callable[[Mapping[str, np.ndarray], np.random.Generator], dict[str, np.ndarray]]:
    """An ``obs_transform(stacked_obs, rng)`` for :func:`rllib_ff.evaluation.run_episodes`."""
    _check_layout(type_caps, n_train, mode)

    def transform(obs: Mapping[str, np.ndarray], rng: np.random.Generator) -> dict[str, np.ndarray]:
        ent, mask = drop_entities(
            obs[ENTITIES], obs[ENTITY_MASK], type_caps=type_caps, n_train=n_train, mode=mode, explore=explore, rng=rng
        )
        return {**obs, ENTITIES: ent, ENTITY_MASK: mask}

    return transform


class EntityDropout(ConnectorV2):
    """Env-to-module piece applying :func:`drop_entities` to every agent's latest observation.

    The dropped view is written back into the episodes (as RLlib's ``MeanStdFilter`` does), so the
    module and the replayed training data see exactly the same observation; ``state`` and
    ``state_mask`` are untouched. Use it as a user env-to-module connector, which RLlib places
    before its default pieces::

        config.env_runners(env_to_module_connector=lambda env, spaces, device: EntityDropout(
            type_caps=(7, 7), n_train=(4, 4)))

    ``explore`` from the env runner selects training (True) or evaluation (False) dropout; ``None``
    is taken as True (RLlib's default ``explore``). ``seed=None`` seeds from OS entropy (give
    different seeds to different env runners if you seed them).
    """

    def __init__(
        self,
        input_observation_space: Any = None,
        input_action_space: Any = None,
        *,
        type_caps: Sequence[int],
        n_train: Sequence[int],
        mode: str = "domain_aware",
        seed: int | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(input_observation_space, input_action_space, **kwargs)
        caps, ntr = _check_layout(type_caps, n_train, mode)
        self.type_caps = caps
        self.n_train = tuple(int(n) for n in ntr)
        self.mode = mode
        self._rng = np.random.default_rng(seed)

    def __call__(
        self,
        *,
        rl_module: Any,
        batch: dict[str, Any],
        episodes: list[Any],
        explore: bool | None = None,
        shared_data: dict | None = None,
        metrics: Any = None,
        **kwargs: Any,
    ) -> Any:
        sa_episodes = list(self.single_agent_episode_iterator(episodes, agents_that_stepped_only=True))
        if not sa_episodes:
            return batch
        observations = [sa.get_observations(indices=-1) for sa in sa_episodes]
        ent, mask = drop_entities(
            np.stack([o[ENTITIES] for o in observations]),
            np.stack([o[ENTITY_MASK] for o in observations]),
            type_caps=self.type_caps,
            n_train=self.n_train,
            mode=self.mode,
            explore=True if explore is None else bool(explore),
            rng=self._rng,
        )
        for i, (sa, obs) in enumerate(zip(sa_episodes, observations)):
            sa.set_observations(new_data={**obs, ENTITIES: ent[i], ENTITY_MASK: mask[i]}, at_indices=-1)
        # RLlib's default pieces build the OBS column from the episodes' (now dropped) observations.
        return batch
