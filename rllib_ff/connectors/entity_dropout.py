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
  droppable rows are dropped. (Sampled without sorting: a droppable row is dropped iff its
  ``U(0, 1)`` key is below a ``U(0, 1)`` threshold drawn per agent and type, which gives exactly this
  distribution; see :func:`_drop`.)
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
from mpev2 import Keys
from ray.rllib.connectors.connector_v2 import ConnectorV2
from ray.rllib.env.single_agent_episode import SingleAgentEpisode

MODES = ("domain_aware", "uniform")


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


class DropoutLayout:
    """Per-row lookup tables for a validated ``(type_caps, n_train, mode)``, built once.

    The kernel works on all type blocks at once: for the domain-aware count a row's block index
    orders a composite sort key ahead of the random key, so one ``argsort`` ranks droppable rows
    inside every block; packing sorts on (block, not kept) the same way.
    """

    def __init__(self, type_caps: Sequence[int], n_train: Sequence[int], mode: str = "domain_aware") -> None:
        caps, ntr = _check_layout(type_caps, n_train, mode)
        self.type_caps, self.n_train, self.mode = caps, ntr, mode
        self.n_rows = sum(caps)
        self.block_starts = np.cumsum((0, *caps[:-1]))  # [L]
        self.block = np.repeat(np.arange(len(caps)), caps)  # [E] type block of every row
        self.pos_in_block = np.arange(self.n_rows) - self.block_starts[self.block]  # [E]
        self.not_self = np.ones(self.n_rows, dtype=bool)
        self.not_self[0] = False  # row 0 = the observing agent, never dropped
        # Sort-key offsets: block l's keys lie in [3l, 3l + 2], droppable rows' in [3l, 3l + 1).
        self.key_offset = 3.0 * self.block
        self.pack_offset = 2 * self.block

    def sampled(self, explore: bool | None) -> bool:
        """Whether a call draws counts (Algorithm 1, or the "uniform" ablation) rather than using
        the domain-aware count; ``explore=None`` counts as training (RLlib's default)."""
        return self.mode == "uniform" or explore is None or bool(explore)


def _drop(
    entities: np.ndarray, entity_mask: np.ndarray, layout: DropoutLayout, *, sampled: bool, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """The kernel of :func:`drop_entities` on validated ``[B, E, F]`` / ``[B, E]`` inputs."""
    n_rows = entities.shape[0]
    if n_rows == 0:
        return np.zeros_like(entities), np.zeros_like(entity_mask)
    present = entity_mask != 0  # [B, E]
    droppable = present & layout.not_self
    batch_rows = np.arange(n_rows)[:, None]  # fancy indexing: cheaper than take/put_along_axis here
    if sampled:
        # Training draw (Algorithm 1) without sorting: every droppable row gets a key u ~ U(0, 1), each
        # (row, type) a threshold t ~ U(0, 1), and rows with u < t are dropped. Given t the count is
        # Binomial(n, t); over t ~ U(0, 1) that is exactly uniform on 0..n (the Beta(1, 1)-binomial), and
        # given the count the dropped subset is uniform by symmetry: Delta ~ Uniform(0..n), then a
        # uniform subset of that size, as the paper samples it.
        u = rng.random((n_rows, layout.n_rows + len(layout.type_caps)))
        drop = droppable & (u[:, : layout.n_rows] < u[:, layout.n_rows :][:, layout.block])
    else:
        # Domain-aware count: exactly max(0, n_l - n_train[l]) droppable rows, the ones with the smallest
        # random keys. Keys are offset per block so one argsort ranks every block's rows separately.
        n_droppable = np.add.reduceat(droppable, layout.block_starts, axis=1)  # [B, L]
        n_present = np.add.reduceat(present, layout.block_starts, axis=1)
        n_drop = np.minimum(np.maximum(n_present - layout.n_train, 0), n_droppable)
        keys = np.where(droppable, rng.random(present.shape), 2.0) + layout.key_offset
        order = np.argsort(keys, axis=1)
        # Sorted position j lies in its row's block at pos_in_block[j]: the first n_drop are dropped.
        drop = np.empty_like(present)
        drop[batch_rows, order] = layout.pos_in_block < n_drop[:, layout.block]
    keep = present & ~drop
    # Pack every block's kept rows first, in their original order (stable sort on block, then "not kept").
    src = np.argsort(layout.pack_offset + ~keep, axis=1, kind="stable")
    n_keep = np.add.reduceat(keep, layout.block_starts, axis=1)
    filled = layout.pos_in_block < n_keep[:, layout.block]  # [B, E]
    packed = entities[batch_rows, src]  # a copy: the inputs stay untouched
    packed[~filled] = 0
    return packed, filled.astype(entity_mask.dtype)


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
    layout = DropoutLayout(type_caps, n_train, mode)
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    entities = np.asarray(entities)
    entity_mask = np.asarray(entity_mask)
    if entities.ndim != 3:
        raise ValueError(f"entities must have shape [B, E, F], got shape {entities.shape}")
    if entity_mask.shape != entities.shape[:2]:
        raise ValueError(f"entity_mask must have shape [B, E] = {entities.shape[:2]}, got {entity_mask.shape}")
    if layout.n_rows != entities.shape[1]:
        raise ValueError(
            f"sum(type_caps) = {layout.n_rows} must equal the number of entity rows E = {entities.shape[1]}"
        )
    return _drop(entities, entity_mask, layout, sampled=layout.sampled(explore), rng=rng)


def entity_dropout_obs_transform(
    type_caps: Sequence[int], n_train: Sequence[int], mode: str = "domain_aware", *, explore: bool = False
) -> Callable[[Mapping[str, np.ndarray], np.random.Generator], dict[str, np.ndarray]]:
    """An ``obs_transform(stacked_obs, rng)`` for :func:`rllib_ff.evaluation.run_episodes`."""
    layout = DropoutLayout(type_caps, n_train, mode)
    sampled = layout.sampled(explore)

    def transform(obs: Mapping[str, np.ndarray], rng: np.random.Generator) -> dict[str, np.ndarray]:
        ent, mask = _drop(
            np.asarray(obs[Keys.ENTITIES]), np.asarray(obs[Keys.ENTITY_MASK]), layout, sampled=sampled, rng=rng
        )
        return {**obs, Keys.ENTITIES: ent, Keys.ENTITY_MASK: mask}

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
        self._layout = DropoutLayout(type_caps, n_train, mode)
        self._rng = np.random.default_rng(seed)
        #: (episode id, agent id) -> id() of the observation this piece last wrote back there.
        self._written: dict[tuple[Any, Any], int] = {}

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
        # Which agents have an observation this piece has not yet seen: each agent episode's latest
        # observation, unless it is the very object this piece wrote back at an earlier call (the
        # agent did not step since, e.g. it left). Cheaper than RLlib's env-step lookup
        # (``MultiAgentEpisode.get_observations(-1)``), and a left agent's final observation is
        # dropped once, not again at every later step.
        seen: dict[tuple[Any, Any], int] = {}
        agent_episodes, observations, keys = [], [], []
        for episode in episodes:
            pairs = [(None, episode)] if isinstance(episode, SingleAgentEpisode) else episode.agent_episodes.items()
            for agent_id, sa in pairs:
                obs = sa.get_observations(-1)
                key = (episode.id_, agent_id)
                if self._written.get(key) == id(obs):
                    seen[key] = id(obs)
                    continue
                agent_episodes.append(sa)
                observations.append(obs)
                keys.append(key)
        self._written = seen  # only the current episodes: finished ones drop out here
        if not agent_episodes:
            return batch
        ent, mask = _drop(
            np.stack([o[Keys.ENTITIES] for o in observations]),
            np.stack([o[Keys.ENTITY_MASK] for o in observations]),
            self._layout,
            sampled=self._layout.sampled(explore),
            rng=self._rng,
        )
        for i, (sa, obs, key) in enumerate(zip(agent_episodes, observations, keys)):
            new = {**obs, Keys.ENTITIES: ent[i], Keys.ENTITY_MASK: mask[i]}
            sa.set_observations(new_data=new, at_indices=-1)
            # The episode holds ``new`` from now on, so no other object can have its id meanwhile.
            seen[key] = id(new)
        # RLlib's default pieces build the OBS column from the episodes' (now dropped) observations.
        return batch
