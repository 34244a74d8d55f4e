"""FlickerFusion's entity dropout: a numpy core, an env-to-module connector and an evaluation transform.

It follows the authors' reference code (which produced the paper's numbers); the paper's
Algorithm 1 text (a fresh ``Uniform(0, n)`` count every step) stays as the ``train_draw="step"``
ablation.

Observation layout (``rllib_ff.contract``): ``entities`` ``(E, F)`` and
``entity_mask`` ``(E,)`` hold the entity rows grouped by type in fixed blocks of ``type_caps[l]``
rows, present entities first; type 0 is the learning agents and row 0 is the observing agent.

What is dropped
---------------
Dropout acts on each agent's observation alone (one row of a batch), never on ``state``. For an
agent, ``n_l`` is the number of present rows in its type-``l`` block (agents: itself included) and
the *droppable* rows are the present rows except row 0 (an agent never drops itself). Per agent,
type and step a count ``k_l`` is worked out (below), clipped to the droppable rows, and ``k_l``
droppable rows are dropped, chosen uniformly without replacement, freshly for every agent and
every step ("flicker"). Types whose ``count_caps[l]`` is None are never dropped (MPEv2:
Adversary's targets and decoys).

Per episode, at the first observation of the episode the piece sees (its reset observation), it
records ``n_reset[l]`` (the present rows of block ``l`` there, the most over the episode's agents)
and draws, once per episode and type, shared by every agent of the episode:

- ``d0 ~ U{0..c_init}``, ``d1 ~ U{0..c_intra}`` with ``(c_init, c_intra) = count_caps[l][n_reset[l]]``
  (``(0, 0)`` for an ``n_reset`` outside the table);
- ``w ~ U{0..max(0, n_reset[l] + intra_max[l] - n_train[l])}``.

The count ``k_l``:

- training (``explore=True``; ``None`` counts as True, RLlib's default), ``train_draw="episode"``
  (default, the reference code): ``d0`` while ``n_l == n_reset[l]``, ``d0 + d1`` once an entry has
  made it ``n_reset[l] + 1``, 0 for any other ``n_l``. The count never changes within a
  composition; with the default cap table no agent ever sees zero entities of a dropped type, nor
  zero other agents when another one exists.
- training, ``train_draw="step"`` (the paper's Algorithm 1 text, an ablation): ``k_l ~ U{0..number
  of droppable rows}`` drawn afresh every step.
- evaluation (``explore=False``), ``mode="domain_aware"`` (DAED): ``max(0, n_l - n_train[l])``; in-domain
  nothing is dropped, out of domain the excess.
- evaluation, ``mode="uniform"`` (the reference's "without DA" ablation): ``w`` at every step and
  every composition of the episode (in-domain ``w = 0``: nothing is dropped).

``count_caps`` default (None): the reference's table, agents (type 0) ``{1: (0, 0), 2: (0, 1), 3: (1, 1)}``,
every other type ``{1: (0, 0), 2: (1, 1), 3: (2, 1)}``; an env gives its own through the contract
(its ``ff_count_caps`` attribute, ``rllib_ff.contract.EnvInfo.count_caps``). ``intra_max``: the most
entities of every type the episode's domain adds during an episode (default 0; the env's
``intra_max`` attribute, ``rllib_ff.contract.env_intra_max``).

Output: per type block the kept rows are packed, in their original order, into the first rows of
the block, the rest of the block is zero, and ``entity_mask`` is 1 exactly on the kept rows. The
FlickerFusion MLP (reading the first ``n_train[l]`` rows of every block) thus sees exactly the
kept entities; attention masks the dropped ones out. ``entity_last_action`` (the agents' previous
actions per row) moves with its rows and is -1 on the rows left empty; the MLP never reads it.
Nothing else (``entity_type``, ``last_action``, ``state``, ``state_mask``, ``state_last_action``) is
changed, and nothing has parameters.

Not copied from the reference code: its attention dropout with ``dropout_type: random``
(``components/transforms.py``, ``getEntityDropoutAtten``) skips ``if enidx == aidx`` for every
entity type, so agent ``i`` can never drop the entity of index ``i`` of any type (not only itself);
here only the agent's own row is exempt.

Per-episode state
-----------------
:class:`EntityDropout` keeps, per episode id, the episode's draws and which observation it last
wrote back for every agent. An entry is made at the episode's first call and dropped at the first
call without the episode after one that carried its final observation (``episode.is_done``), or
after ``MAX_IDLE_CALLS`` calls without the episode (an episode abandoned by a forced reset). RLlib passes every ongoing
episode of a runner at every step, so this holds with any number of envs per runner, with
episodes that end and restart, agents that enter and leave, and on evaluation runners. The state
is not checkpointed (``get_state()`` is empty and ``set_state()`` leaves the live episodes'
draws alone): a restored algorithm starts new episodes, which get fresh draws.
:class:`EntityDropoutTransform` (``rllib_ff.rollout.run_episodes``) holds the same state for one
episode at a time: ``start_episode()`` at every reset.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from ray.rllib.connectors.connector_v2 import ConnectorV2
from ray.rllib.env.single_agent_episode import SingleAgentEpisode
from ray.rllib.utils.annotations import override

from rllib_ff.contract import NO_LAST_ACTION, Keys, check_n_train

#: Evaluation rules: DAED (the paper's method) and the reference's "without DA" ablation.
MODES = ("domain_aware", "uniform")
#: Training draws: per episode (the reference code, default) and per step (the paper's text, an ablation).
TRAIN_DRAWS = ("episode", "step")
#: The reference code's cap tables ``n_reset -> (c_init, c_intra)``: agents and any other dropped type.
AGENT_COUNT_CAPS: Mapping[int, tuple[int, int]] = {1: (0, 0), 2: (0, 1), 3: (1, 1)}
OTHER_COUNT_CAPS: Mapping[int, tuple[int, int]] = {1: (0, 0), 2: (1, 1), 3: (2, 1)}
#: Calls after which an episode never seen again is forgotten (abandoned by a forced reset).
MAX_IDLE_CALLS = 1000
#: Rows of the per-episode draws array ``[4, L]``.
N_RESET, D0, D1, W = range(4)

CountCaps = Sequence[Mapping[int, Sequence[int]] | None]


def _ints(name: str, value: Any) -> tuple[int, ...]:
    try:
        out = tuple(int(v) for v in value)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be a sequence of ints, got {value!r}") from err
    if any(o != v for o, v in zip(out, value)):
        raise ValueError(f"{name} must be a sequence of ints, got {value!r}")
    return out


def _choice(name: str, value: Any, allowed: Sequence[str]) -> str:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {tuple(allowed)}, got {value!r}")
    return value


class DropoutLayout:
    """The validated rule (see the module docstring) as per-row / per-type lookup tables, built once.

    Args:
        type_caps: rows per type block, ``sum(type_caps) == E``; type 0 is the agents' own type.
        n_train: in-domain maximum per type, ``1 <= n_train[l] <= type_caps[l]``
            (:func:`rllib_ff.contract.check_n_train`).
        mode: evaluation rule, one of :data:`MODES`.
        train_draw: training draw, one of :data:`TRAIN_DRAWS`.
        count_caps: per type ``{n_reset: (c_init, c_intra)}`` or None (never dropped); default: the
            reference's tables (type 0 agents, every other type the other table).
        intra_max: per type, the most entities the episode's domain adds (default 0 everywhere).
    """

    def __init__(
        self,
        type_caps: Sequence[int],
        n_train: Sequence[int],
        mode: str = "domain_aware",
        *,
        train_draw: str = "episode",
        count_caps: CountCaps | None = None,
        intra_max: Sequence[int] | None = None,
    ) -> None:
        self.mode = _choice("mode", mode, MODES)
        self.train_draw = _choice("train_draw", train_draw, TRAIN_DRAWS)
        caps = _ints("type_caps", type_caps)
        if not caps or any(c < 1 for c in caps):
            raise ValueError(f"type_caps must be a non-empty sequence of ints >= 1 (rows per type block), got {caps}")
        n_types = len(caps)
        ntr = check_n_train(_ints("n_train", n_train), caps)
        intra = (0,) * n_types if intra_max is None else _ints("intra_max", intra_max)
        if len(intra) != n_types or any(i < 0 for i in intra):
            raise ValueError(f"intra_max must be {n_types} ints >= 0 (one per type), got {intra_max!r}")
        if count_caps is None:
            count_caps = [AGENT_COUNT_CAPS] + [OTHER_COUNT_CAPS] * (n_types - 1)
        if isinstance(count_caps, Mapping) or len(count_caps) != n_types:
            raise ValueError(
                f"count_caps must have one entry per type ({n_types}): a mapping or None, got {count_caps!r}"
            )
        self.type_caps, self.n_train, self.intra_max = caps, np.asarray(ntr), np.asarray(intra)
        # c_init / c_intra tables [L, max cap + 1] indexed by n_reset; never-dropped types stay 0.
        n_max = max(caps) + 1
        self.c_init = np.zeros((n_types, n_max), dtype=np.int64)
        self.c_intra = np.zeros((n_types, n_max), dtype=np.int64)
        self.dropped_type = np.zeros(n_types, dtype=bool)
        for l, table in enumerate(count_caps):
            if table is None:
                continue
            if not isinstance(table, Mapping):
                raise ValueError(
                    f"count_caps[{l}] must be a mapping n_reset -> (c_init, c_intra) or None, got {table!r}"
                )
            self.dropped_type[l] = True
            for n, pair in table.items():
                c = _ints(f"count_caps[{l}][{n!r}]", pair)
                if not isinstance(n, int) or n < 1 or len(c) != 2 or min(c) < 0:
                    raise ValueError(
                        f"count_caps[{l}] needs entries n_reset (int >= 1) -> (c_init >= 0, c_intra >= 0), "
                        f"got {n!r}: {pair!r}"
                    )
                if n < n_max:
                    self.c_init[l, n], self.c_intra[l, n] = c
        self.n_rows = sum(caps)
        self.block_starts = np.cumsum((0, *caps[:-1]))  # [L]
        self.block = np.repeat(np.arange(n_types), caps)  # [E] type block of every row
        self.pos_in_block = np.arange(self.n_rows) - self.block_starts[self.block]  # [E]
        self.not_self = np.ones(self.n_rows, dtype=bool)
        self.not_self[0] = False  # row 0 = the observing agent, never dropped
        # Sort-key offsets: block l's keys lie in [3l, 3l + 2], droppable rows' in [3l, 3l + 1).
        self.key_offset = 3.0 * self.block
        self.pack_offset = 2 * self.block

    @property
    def n_types(self) -> int:
        return len(self.type_caps)

    def present_counts(self, entity_mask: np.ndarray) -> np.ndarray:
        """``[B, L]`` present rows per type block of every row of ``entity_mask`` ``[B, E]``."""
        return np.add.reduceat(entity_mask != 0, self.block_starts, axis=1)

    def draw_episodes(self, n_reset: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Per-episode draws ``[M, 4, L]`` (rows ``N_RESET, D0, D1, W``) for ``n_reset`` ``[M, L]``."""
        n_reset = np.asarray(n_reset, dtype=np.int64)
        idx = np.clip(n_reset, 0, self.c_init.shape[1] - 1)
        types = np.arange(self.n_types)
        c_init, c_intra = self.c_init[types, idx], self.c_intra[types, idx]
        w_max = np.maximum(0, n_reset + self.intra_max - self.n_train) * self.dropped_type
        u = rng.random((3, *n_reset.shape))
        d0 = np.floor(u[0] * (c_init + 1)).astype(np.int64)
        d1 = np.floor(u[1] * (c_intra + 1)).astype(np.int64)
        w = np.floor(u[2] * (w_max + 1)).astype(np.int64)
        return np.stack([n_reset, d0, d1, w], axis=1)

    def counts(
        self, n_present: np.ndarray, draws: np.ndarray, *, explore: bool | None, rng: np.random.Generator
    ) -> np.ndarray:
        """The counts ``k`` ``[B, L]`` of rows with ``n_present`` ``[B, L]`` and episode draws ``[B, 4, L]``."""
        n_droppable = n_present.copy()
        n_droppable[:, 0] -= n_present[:, 0] > 0  # the observing agent itself
        if explore is None or explore:
            if self.train_draw == "step":
                k = np.floor(rng.random(n_present.shape) * (n_droppable + 1)).astype(np.int64)
            else:
                n_reset, d0, d1 = draws[:, N_RESET], draws[:, D0], draws[:, D1]
                k = np.where(n_present == n_reset, d0, np.where(n_present == n_reset + 1, d0 + d1, 0))
        elif self.mode == "domain_aware":
            k = np.maximum(n_present - self.n_train, 0)
        else:
            k = draws[:, W]
        return np.minimum(k, n_droppable) * self.dropped_type


def _apply(
    entities: np.ndarray,
    entity_mask: np.ndarray,
    layout: DropoutLayout,
    k: np.ndarray,
    rng: np.random.Generator,
    row_actions: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Drop exactly ``k[b, l]`` uniformly chosen droppable rows of every row and block, then pack;
    ``row_actions [B, E]`` (``entity_last_action``, optional) is packed like the rows (``-1`` on
    the emptied ones), else None is returned for it."""
    n_rows = entities.shape[0]
    if n_rows == 0:
        empty = None if row_actions is None else np.full_like(row_actions, NO_LAST_ACTION)
        return np.zeros_like(entities), np.zeros_like(entity_mask), empty
    present = entity_mask != 0  # [B, E]
    droppable = present & layout.not_self
    batch_rows = np.arange(n_rows)[:, None]  # fancy indexing: cheaper than take/put_along_axis here
    # The k droppable rows with the smallest random keys; keys are offset per block so one argsort
    # ranks every block's rows separately, and sorted position j lies in its block at pos_in_block[j].
    keys = np.where(droppable, rng.random(present.shape), 2.0) + layout.key_offset
    order = np.argsort(keys, axis=1)
    drop = np.empty_like(present)
    drop[batch_rows, order] = layout.pos_in_block < k[:, layout.block]
    keep = present & ~drop
    # Pack every block's kept rows first, in their original order (stable sort on block, then "not kept").
    src = np.argsort(layout.pack_offset + ~keep, axis=1, kind="stable")
    n_keep = np.add.reduceat(keep, layout.block_starts, axis=1)
    filled = layout.pos_in_block < n_keep[:, layout.block]  # [B, E]
    packed = entities[batch_rows, src]  # a copy: the inputs stay untouched
    packed[~filled] = 0
    packed_actions = None
    if row_actions is not None:
        packed_actions = row_actions[batch_rows, src]
        packed_actions[~filled] = NO_LAST_ACTION
    return packed, filled.astype(entity_mask.dtype), packed_actions


def drop_entities(
    entities: np.ndarray,
    entity_mask: np.ndarray,
    *,
    type_caps: Sequence[int],
    n_train: Sequence[int],
    mode: str = "domain_aware",
    train_draw: str = "episode",
    count_caps: CountCaps | None = None,
    intra_max: Sequence[int] | None = None,
    explore: bool,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Entity dropout on a batch of agent observations, each row taken as the first observation of
    its own episode (so ``n_reset`` is the row's own count; the per-episode rule of the module
    docstring then gives ``d0`` in training and ``w`` for ``mode="uniform"``).

    Args:
        entities: ``[B, E, F]`` entity rows of ``B`` agent observations (row 0 = the agent itself).
        entity_mask: ``[B, E]``, nonzero where a row holds a present entity.
        type_caps, n_train, mode, train_draw, count_caps, intra_max: as :class:`DropoutLayout`.
        explore: True = training draw, False = evaluation (``mode`` decides).
        rng: the generator for all draws.

    Returns:
        New ``(entities, entity_mask)`` arrays with the inputs' shapes and dtypes (inputs untouched).
    """
    layout = DropoutLayout(type_caps, n_train, mode, train_draw=train_draw, count_caps=count_caps, intra_max=intra_max)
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
    n_present = layout.present_counts(entity_mask)
    draws = layout.draw_episodes(n_present, rng)
    return _apply(entities, entity_mask, layout, layout.counts(n_present, draws, explore=explore, rng=rng), rng)[:2]


class EntityDropoutTransform:
    """An ``obs_transform(stacked_obs, rng)`` for :func:`rllib_ff.rollout.run_episodes` with the
    per-episode state of one episode at a time; call :meth:`start_episode` after every reset
    (``run_episodes`` does). Its first call after that records the episode's ``n_reset``."""

    def __init__(self, layout: DropoutLayout, *, explore: bool = False) -> None:
        self.layout, self.explore = layout, explore
        self._draws: np.ndarray | None = None

    def start_episode(self) -> None:
        """A new episode begins: the next call draws its per-episode counts."""
        self._draws = None

    def __call__(self, obs: Mapping[str, np.ndarray], rng: np.random.Generator) -> dict[str, np.ndarray]:
        ent, mask = np.asarray(obs[Keys.ENTITIES]), np.asarray(obs[Keys.ENTITY_MASK])
        n_present = self.layout.present_counts(mask)
        if self._draws is None:
            self._draws = self.layout.draw_episodes(n_present.max(axis=0, initial=0)[None], rng)[0]
        draws = np.broadcast_to(self._draws, (len(mask), *self._draws.shape))
        k = self.layout.counts(n_present, draws, explore=self.explore, rng=rng)
        actions = obs.get(Keys.ENTITY_LAST_ACTION)
        ent, mask, actions = _apply(ent, mask, self.layout, k, rng, None if actions is None else np.asarray(actions))
        out = {**obs, Keys.ENTITIES: ent, Keys.ENTITY_MASK: mask}
        if actions is not None:
            out[Keys.ENTITY_LAST_ACTION] = actions
        return out


def entity_dropout_obs_transform(
    type_caps: Sequence[int],
    n_train: Sequence[int],
    mode: str = "domain_aware",
    *,
    explore: bool = False,
    train_draw: str = "episode",
    count_caps: CountCaps | None = None,
    intra_max: Sequence[int] | None = None,
) -> EntityDropoutTransform:
    """An :class:`EntityDropoutTransform` (arguments as :class:`DropoutLayout`; ``explore=False``:
    the evaluation rule of ``mode``, True: the training draw)."""
    layout = DropoutLayout(type_caps, n_train, mode, train_draw=train_draw, count_caps=count_caps, intra_max=intra_max)
    return EntityDropoutTransform(layout, explore=explore)


@dataclass
class _Episode:
    """What :class:`EntityDropout` keeps per episode."""

    last_call: int
    draws: np.ndarray | None = None  # [4, L], drawn at the first call with observations
    done: bool = False
    #: agent id -> id() of the observation the piece last wrote back there.
    written: dict[Any, int] = field(default_factory=dict)


class EntityDropout(ConnectorV2):
    """Env-to-module piece applying the dropout rule to every agent's latest observation.

    The dropped view is written back into the episodes (as RLlib's ``MeanStdFilter`` does), so the
    module and the replayed training data see exactly the same observation; ``state`` and
    ``state_mask`` are untouched. Use it as a user env-to-module connector, which RLlib places
    before its default pieces::

        config.env_runners(env_to_module_connector=lambda env, spaces, device: EntityDropout(
            type_caps=(7, 7), n_train=(4, 4), count_caps=[AGENT_COUNT_CAPS, OTHER_COUNT_CAPS]))

    ``explore`` from the env runner selects training (True) or evaluation (False) dropout; ``None``
    is taken as True (RLlib's default ``explore``). ``seed=None`` seeds from OS entropy; on a
    ``FreshEpisodeEnvRunner`` (QMIX's and the PPO baseline's) :meth:`reseed` gives every runner its
    own stream derived from ``config.seed``. Other arguments: as
    :class:`DropoutLayout`. Per-episode state: see the module docstring.
    """

    def __init__(
        self,
        input_observation_space: Any = None,
        input_action_space: Any = None,
        *,
        type_caps: Sequence[int],
        n_train: Sequence[int],
        mode: str = "domain_aware",
        train_draw: str = "episode",
        count_caps: CountCaps | None = None,
        intra_max: Sequence[int] | None = None,
        seed: int | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(input_observation_space, input_action_space, **kwargs)
        self._layout = DropoutLayout(
            type_caps, n_train, mode, train_draw=train_draw, count_caps=count_caps, intra_max=intra_max
        )
        self._rng = np.random.default_rng(seed)
        self._episodes: dict[Any, _Episode] = {}
        self._calls = 0

    def reseed(self, seed: int | None) -> None:
        """Restart the piece's random stream (``rllib_ff.env_runner.FreshEpisodeEnvRunner`` gives
        every runner and restore generation its own)."""
        self._rng = np.random.default_rng(seed)

    @property
    def num_tracked_episodes(self) -> int:
        """Episodes whose per-episode state the piece holds now."""
        return len(self._episodes)

    @override(ConnectorV2)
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
        self._calls += 1
        layout = self._layout
        # Which agents have an observation this piece has not yet seen: each agent episode's latest
        # observation, unless it is the very object this piece wrote back at an earlier call (the
        # agent did not step since, e.g. it left). Cheaper than RLlib's env-step lookup
        # (``MultiAgentEpisode.get_observations(-1)``), and a left agent's final observation is
        # dropped once, not again at every later step.
        records, rows = [], []  # rows: (record index, agent id, agent episode, obs)
        for episode in episodes:
            rec = self._episodes.get(episode.id_)
            if rec is None:
                rec = self._episodes[episode.id_] = _Episode(last_call=0)
            rec.last_call = self._calls
            pairs = [(None, episode)] if isinstance(episode, SingleAgentEpisode) else episode.agent_episodes.items()
            for agent_id, sa in pairs:
                obs = sa.get_observations(-1)
                if rec.written.get(agent_id) != id(obs):
                    rows.append((len(records), agent_id, sa, obs))
            records.append(rec)
        if rows:
            ent = np.stack([r[3][Keys.ENTITIES] for r in rows])
            mask = np.stack([r[3][Keys.ENTITY_MASK] for r in rows])
            with_actions = all(Keys.ENTITY_LAST_ACTION in r[3] for r in rows)
            actions = np.stack([r[3][Keys.ENTITY_LAST_ACTION] for r in rows]) if with_actions else None
            n_present = layout.present_counts(mask)
            of_record = np.array([r[0] for r in rows])
            # An episode's draws are made at its first call with observations (RLlib passes a new
            # episode once empty, before the vector env's reset observation is added to it).
            fresh = sorted({int(i) for i in of_record if records[i].draws is None})
            if fresh:
                # n_reset: the episode's first observation, the most present rows over its agents.
                n_reset = np.zeros((len(records), layout.n_types), dtype=np.int64)
                np.maximum.at(n_reset, of_record, n_present)
                draws = layout.draw_episodes(n_reset[fresh], self._rng)
                for i, d in zip(fresh, draws):
                    records[i].draws = d
            draws = np.stack([records[i].draws for i in of_record])
            k = layout.counts(n_present, draws, explore=explore, rng=self._rng)
            ent, mask, actions = _apply(ent, mask, layout, k, self._rng, actions)
            for i, (ri, agent_id, sa, obs) in enumerate(rows):
                new = {**obs, Keys.ENTITIES: ent[i], Keys.ENTITY_MASK: mask[i]}
                if actions is not None:
                    new[Keys.ENTITY_LAST_ACTION] = actions[i]
                sa.set_observations(new_data=new, at_indices=-1)
                # The episode holds ``new`` from now on, so no other object can have its id meanwhile.
                records[ri].written[agent_id] = id(new)
        # Forget finished episodes at the first call without them (a call carried their final
        # observation; RLlib passes a finished episode once) and abandoned ones after MAX_IDLE_CALLS.
        for episode, rec in zip(episodes, records):
            rec.done = bool(episode.is_done)
        oldest = self._calls - MAX_IDLE_CALLS
        stale = [
            eid
            for eid, rec in self._episodes.items()
            if rec.last_call < oldest or (rec.done and rec.last_call < self._calls)
        ]
        for eid in stale:
            del self._episodes[eid]
        # RLlib's default pieces build the OBS column from the episodes' (now dropped) observations.
        return batch
