"""MPEv2 core: entity arrays, physics, spawning, padding and masks, shared by all six envs.

A changing entity set = fixed slot capacity + presence masks
-----------------------------------------------------------------
Every entity type ``l`` owns a fixed block of ``cap[l]`` slots in the world arrays, blocks in
the env's type order (type 0 = the learning agents). An entity takes the next unused slot of
its type when it is spawned and keeps it until it leaves; a slot is never reused, so a slot
index is a stable identity for the episode (agent slot ``k`` <-> agent id ``"agent_k"``).
``present[i]`` says whether slot ``i`` currently holds an entity. Capacities are fixed for the
whole run (default: the maximum over the env's domains), so every array and every observation
space has one shape for the whole run, whatever enters or leaves.

Observation layout (the env <-> algorithm contract)
---------------------------------------------------
Each agent observes a dict with ``E = sum(cap)`` entity rows and ``F = L + 4`` features:

- ``entities`` ``(E, F)`` float32: per row ``type one-hot (L) ++ abs pos (2) ++ abs vel (2)``.
  Rows are grouped by type in the env's type order, block ``l`` has ``cap[l]`` rows, present
  entities packed first in slot order; the agent's own row is row 0 (first of the agent
  block), the other agents follow. Padding rows are zero.
- ``entity_type`` ``(E,)`` int8: the type index of every row (fixed: block ``l`` holds ``l``).
- ``entity_mask`` ``(E,)`` int8: 1 where the row holds a present entity.
- ``last_action`` ``(5,)`` float32: one-hot of the agent's previous action (zeros at its
  first step).
- ``entity_last_action`` ``(E,)`` int8: per row of ``entities``, the previous action index of the
  agent in that row (the own row's equals ``last_action``); -1 for rows of other types, padding
  rows, and an agent at its first step. Attention networks append it (one-hot) to the agents'
  rows, so an agent sees its teammates' last actions (as the FlickerFusion reference code's
  ``entity_last_action``).
- ``state`` ``(E, F)`` float32 and ``state_mask`` ``(E,)`` int8: the global state for a mixer,
  the same rows in world order (no agent first; per type block the present entities in slot
  order, then padding); never dropped out, never for agent networks.
- ``state_last_action`` ``(E,)`` int8: ``entity_last_action`` for the rows of ``state``.

Physics
-------
Per step, for movable present entities, in this order: ``p += v dt; v *= 1 - damping;
v += F / m dt``, then ``|v|`` is clipped to the entity's ``max_speed`` (``dt = 0.1``,
``damping = 0.25``, ``m = 2``). ``F`` = action force + soft contact forces between colliding
entities, ``contact_force * logaddexp(0, -(dist - r_i - r_j) / margin) * margin`` along the
centre line (``contact_force = 100``, ``margin = 1e-3``). Everything is vectorised over entities.

Action forces: a learning agent's is the unit direction of its discrete action x its type's
``accel``. A scripted entity (the scenario's ``scripted`` types) is steered by the one-step
velocity controller :func:`velocity_control`: with ``d`` the vector from the entity to the goal
point its scenario names (:meth:`Scenario.scripted_goals`) and ``v`` its velocity,
``u = (d - v dt) / dt - v (1 - damping)``, scaled to norm 1 if ``|u| > 1``; the force is ``u``
(no ``accel`` factor). Near the goal, or when moving fast, it brakes instead of pushing on.

Reset placement
---------------
The entities present at reset are drawn from :meth:`Scenario.init_positions`. For every group
of types in :attr:`Scenario.overlap_free`, entities are then visited in type order (as the group
lists them) and slot order, and each one's position is re-drawn (from the same distribution),
up to ``PLACEMENT_TRIES = 100`` draws in all, until it overlaps (``|p_i - p_j| <= r_i + r_j``)
no entity of the group visited before it; after 100 draws the last one is kept.

Mid-episode entries and leaves
------------------------------
Every added (or leaving) entity gets its own event step ``s``, drawn uniformly from ``[0, t_max)``
in training and ``[10, t_max - 10)`` at evaluation. The event happens right after the physics
and the reward of the step that brings the step count ``world.t`` to ``s`` (the observation that
step returns shows it), so an event drawn at ``s = 0`` never happens: the reference
implementation (``flickerfusion305/FlickerFusion``, ``src/envs/mpe_fluid``) compares its step
counter, incremented before its entries are processed, with the drawn steps. An entering entity
takes part in the physics and the reward from the next step on; a leaving one is seen for the
last time in that observation and is removed before the next physics.

Entering entities appear on the square ``|x| = s_e B`` or ``|y| = s_e B`` (one of the four sides
uniformly, then a uniform point along it), with ``s_e`` = :attr:`Scenario.entry_scale`, 0.98 by
default as in the reference implementation; a scenario may place some types elsewhere
(:meth:`Scenario.entry_positions`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from mpev2.domains import Domain

DT = 0.1
DAMPING = 0.25
CONTACT_FORCE = 1e2
CONTACT_MARGIN = 1e-3
MASS = 2.0
DEFAULT_RADIUS = 0.05

#: ``[no_action, move_left, move_right, move_down, move_up]`` as unit force directions.
ACTION_DIRECTIONS = np.array([[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]], dtype=np.float64)
N_ACTIONS = len(ACTION_DIRECTIONS)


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


#: At evaluation, mid-episode entries happen at steps uniform in ``[10, t_max - 10)``.
EVAL_WINDOW_MARGIN = 10
#: Draws per entity in the overlap-free reset placement (see the module docstring).
PLACEMENT_TRIES = 100
#: Entering entities appear on the square ``|x| = 0.98 B or |y| = 0.98 B`` (module docstring).
ENTRY_SCALE = 0.98


@dataclass(frozen=True)
class EntityType:
    """Static description of one entity type.

    Args:
        name: type name, e.g. ``"agent"``.
        radius: body radius, used by distances ``d(i, j) = |p_i - p_j| - r_i - r_j``.
        movable: False for static landmarks (never integrated).
        collide: whether it takes part in soft contacts.
        max_speed: speed clip; ``inf`` for none.
        accel: action force scale (learning agents only).
    """

    name: str
    radius: float = DEFAULT_RADIUS
    movable: bool = True
    collide: bool = False
    max_speed: float = math.inf
    accel: float = 1.5


class Scenario:
    """What differs between envs: entity types, reset placement, scripted bots' goals and reward.

    Subclasses set the class attributes and override the hooks; they never touch physics,
    spawning or padding (the controller that moves scripted entities is the core's).
    ``types[0]`` must be the learning agents.
    """

    name: str = ""
    t_max: int = 100
    bound: float = 1.0
    types: tuple[EntityType, ...] = ()
    #: Types whose entities are steered towards :meth:`scripted_goals` by :func:`velocity_control`.
    scripted: tuple[str, ...] = ()
    #: Groups of types whose reset positions are re-drawn until free of overlaps (module docstring).
    overlap_free: tuple[tuple[str, ...], ...] = ()
    #: Entering entities appear on the square of half-side ``entry_scale * bound``.
    entry_scale: float = ENTRY_SCALE

    def reset(self, world: World, rng: np.random.Generator) -> None:
        """Called after the initial entities are placed (scenario-owned state lives here)."""

    def init_positions(self, type_name: str, n: int, rng: np.random.Generator) -> np.ndarray:
        """Positions ``(n, 2)`` of the entities of a type present at reset (default: uniform)."""
        return rng.uniform(-self.bound, self.bound, size=(n, 2))

    def entry_positions(self, type_name: str, n: int, rng: np.random.Generator) -> np.ndarray:
        """Positions ``(n, 2)`` of entities added mid-episode (default: on the entry square)."""
        return boundary_positions(self.entry_scale * self.bound, n, rng)

    def on_spawn(self, world: World, slots: np.ndarray, rng: np.random.Generator) -> None:
        """Called after entities enter mid-episode (e.g. to give a new target a goal)."""

    def scripted_goals(self, world: World, rng: np.random.Generator) -> np.ndarray | None:
        """Goal points ``(C, 2)``: row ``i`` is where scripted slot ``i`` heads now, or None.

        Rows of other slots are ignored. Called once per step before the physics, on the state
        the agents observed; ``world.t`` is the number of steps taken.
        """
        return None

    def reward(self, world: World) -> float:
        """The global team reward for the current state (after the physics step)."""
        raise NotImplementedError


def boundary_positions(bound: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """Uniform points on the square ``|x| = bound or |y| = bound`` (paper ``x_intra``).

    Edge ``e``: 0 top (y = B), 1 right (x = B), 2 bottom (y = -B), 3 left (x = -B).
    """
    edge = rng.integers(0, 4, size=n)
    along = rng.uniform(-1.0, 1.0, size=n)
    horizontal = (edge == 0) | (edge == 2)
    x = np.where(horizontal, along, (edge == 1).astype(float) - (edge == 3))
    y = np.where(horizontal, (edge == 0).astype(float) - (edge == 2), along)
    return bound * np.stack([x, y], axis=1)


def boundary_penalty(pos: np.ndarray, bound: float) -> np.ndarray:
    """Per-entity penalty outside ``[-B, B]^2``: ``max(-25, min(-5^(|x|-2), -5^(|y|-2)))``.

    The literal 2 (not ``B``) is the paper's and the reference implementation's, for every env.
    """
    a = np.abs(pos)
    pen = np.maximum(-25.0, np.minimum(-(5.0 ** (a[:, 0] - 2.0)), -(5.0 ** (a[:, 1] - 2.0))))
    outside = (a > bound).any(axis=1)
    return np.where(outside, pen, 0.0)


class World:
    """Entity arrays for a fixed slot capacity, presence masks, physics and observations."""

    def __init__(self, types: tuple[EntityType, ...], capacity: Mapping[str, int]) -> None:
        self.types = types
        self.type_names = tuple(t.name for t in types)
        self.n_types = len(types)
        self.caps = np.array([capacity[t.name] for t in types], dtype=np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(self.caps)[:-1]]).astype(np.int64)
        self.n_slots = int(self.caps.sum())
        self.n_features = self.n_types + 4
        c = self.n_slots
        self.type_of = np.repeat(np.arange(self.n_types), self.caps)
        self.radius = np.array([types[l].radius for l in self.type_of], dtype=np.float64)
        self.movable = np.array([types[l].movable for l in self.type_of])
        self.collide = np.array([types[l].collide for l in self.type_of])
        self.max_speed = np.array([types[l].max_speed for l in self.type_of], dtype=np.float64)
        self.accel = np.array([types[l].accel for l in self.type_of], dtype=np.float64)
        self.onehot = np.eye(self.n_types, dtype=np.float32)[self.type_of]
        #: Fixed per-row type index of every observation (read-only, shared).
        self.entity_type = self.type_of.astype(np.int8)
        self.entity_type.flags.writeable = False
        # Row c of the feature table is all zeros: the padding row gathered for empty slots.
        self._features = np.zeros((c + 1, self.n_features), dtype=np.float32)
        self._features[:c, : self.n_types] = self.onehot
        # _self_first[n][i] = [i, 0..i-1, i+1..n-1]: agent i's own row first, then the others.
        cap_a = int(self.caps[0])
        self._self_first = [np.zeros((0, 0), dtype=np.int64)] + [
            np.array([[i] + [j for j in range(n) if j != i] for i in range(n)], dtype=np.int64)
            for n in range(1, cap_a + 1)
        ]
        self.clear()

    # ------------------------------------------------------------------ composition
    def clear(self) -> None:
        c = self.n_slots
        self.pos = np.zeros((c, 2))
        self.vel = np.zeros((c, 2))
        self.present = np.zeros(c, dtype=bool)
        self.spawn_step = np.full(c, -1, dtype=np.int64)
        self.n_spawned = np.zeros(self.n_types, dtype=np.int64)
        #: Physics steps taken this episode.
        self.t = 0
        self._refresh()

    def spawn(self, type_index: int, positions: np.ndarray, step: int = -1) -> np.ndarray:
        """Place ``len(positions)`` new entities of a type in its next unused slots."""
        n = len(positions)
        first = int(self.n_spawned[type_index])
        if first + n > self.caps[type_index]:
            raise ValueError(
                f"Capacity exceeded for type {self.type_names[type_index]!r}: {first + n} entities "
                f"spawned in one episode but max_entities gives {int(self.caps[type_index])} slots"
            )
        slots = self.offsets[type_index] + np.arange(first, first + n)
        self.pos[slots] = positions
        self.vel[slots] = 0.0
        self.present[slots] = True
        self.spawn_step[slots] = step
        self.n_spawned[type_index] += n
        self._refresh()
        return slots

    def remove(self, slots: np.ndarray) -> None:
        """Entities leave for good: their slots stay empty for the rest of the episode."""
        self.present[slots] = False
        self.vel[slots] = 0.0
        self._refresh()

    def _refresh(self) -> None:
        """Recompute the cached index arrays; composition changes are rare, steps are not."""
        c = self.n_slots
        self.by_type = [np.flatnonzero(self.present[o : o + k]) + o for o, k in zip(self.offsets, self.caps)]
        self.counts = np.array([len(s) for s in self.by_type], dtype=np.int64)
        self._moving = np.flatnonzero(self.present & self.movable)
        self._colliding = np.flatnonzero(self.present & self.collide)
        # Gather index of the state rows: per type block, present slots first, then padding (c).
        gather = np.full(c, c, dtype=np.int64)
        for l, slots in enumerate(self.by_type):
            o = self.offsets[l]
            gather[o : o + len(slots)] = slots
        self._state_gather = gather
        agents = self.by_type[0]
        n = len(agents)
        view = np.broadcast_to(gather, (n, c)).copy()
        view[:, :n] = agents[self._self_first[n]]
        self._agent_gather = view
        self._agent_mask = (view != c).astype(np.int8)
        self._state_mask = (gather != c).astype(np.int8)

    def slots(self, type_index: int) -> np.ndarray:
        """Slot indices of the present entities of a type, in slot order."""
        return self.by_type[type_index]

    # ------------------------------------------------------------------ geometry
    def distance(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """``d(i, j) = |p_i - p_j| - r_i - r_j`` for slot arrays ``a`` x ``b`` -> ``(|a|, |b|)``."""
        delta = self.pos[a][:, None, :] - self.pos[b][None, :, :]
        centre = np.sqrt((delta**2).sum(-1))
        return centre - self.radius[a][:, None] - self.radius[b][None, :]

    # ------------------------------------------------------------------ physics
    def step(self, force: np.ndarray) -> None:
        """Advance one ``DT``; ``force`` ``(C, 2)`` is the action/scripted force per slot."""
        col = self._colliding
        if len(col) > 1:
            delta = self.pos[col][:, None, :] - self.pos[col][None, :, :]
            dist = np.sqrt((delta**2).sum(-1))
            dmin = self.radius[col][:, None] + self.radius[col][None, :]
            pen = np.logaddexp(0.0, -(dist - dmin) / CONTACT_MARGIN) * CONTACT_MARGIN
            np.fill_diagonal(pen, 0.0)
            # Coincident centres have no direction: no force rather than NaN.
            scale = CONTACT_FORCE * pen / np.where(dist > 0, dist, np.inf)
            force = force.copy()
            force[col] += (scale[:, :, None] * delta).sum(1)
        m = self._moving
        v = self.vel[m]
        self.pos[m] += v * DT
        v = v * (1.0 - DAMPING) + force[m] / MASS * DT
        speed = np.sqrt((v**2).sum(-1))
        limit = self.max_speed[m]
        too_fast = speed > limit
        if too_fast.any():
            v[too_fast] *= (limit[too_fast] / speed[too_fast])[:, None]
        self.vel[m] = v
        self.t += 1

    # ------------------------------------------------------------------ observations
    def features(self) -> np.ndarray:
        """Feature table ``(C + 1, F)``; the last row is the zero padding row."""
        f = self._features
        f[: self.n_slots, self.n_types : self.n_types + 2] = self.pos
        f[: self.n_slots, self.n_types + 2 :] = self.vel
        return f

    def observe(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(entities (n, E, F), entity_mask (n, E), state (E, F), state_mask (E,))``.

        ``n`` = present agents in slot order. Fresh arrays each call.
        """
        f = self.features()
        return f[self._agent_gather], self._agent_mask.copy(), f[self._state_gather], self._state_mask.copy()

    def observe_rows(self, per_slot: np.ndarray, fill: int) -> tuple[np.ndarray, np.ndarray]:
        """A per-slot value in the rows of :meth:`observe`: ``(agents' views (n, E), state rows (E,))``.

        ``per_slot`` holds the values of the first ``len(per_slot)`` slots; every other row (other
        slots, padding) gets ``fill``. Fresh arrays each call.
        """
        table = np.full(self.n_slots + 1, fill, dtype=per_slot.dtype)
        table[: len(per_slot)] = per_slot
        return table[self._agent_gather], table[self._state_gather]


def velocity_control(offset: np.ndarray, vel: np.ndarray) -> np.ndarray:
    """The scripted entities' force ``(n, 2)`` from the offset to their goal and their velocity.

    ``u = (offset - vel dt) / dt - vel (1 - damping)``: the velocity that would cover the
    remaining offset in the next step (the position update uses the current velocity), less
    what damping leaves of the current one; scaled to norm 1 where ``|u| > 1``.
    """
    u = (offset - vel * DT) / DT - vel * (1.0 - DAMPING)
    norm = np.sqrt((u**2).sum(-1, keepdims=True))
    return u / np.maximum(norm, 1.0)


@dataclass
class StepResult:
    reward: float
    entered: list[int]  # agent slots that entered at this step (seen first now)
    left: list[int]  # agent slots that left at this step (seen last now)
    truncated: bool


class Simulation:
    """One env instance's episodes: domain sampling, entry/leave schedule, stepping.

    Args:
        scenario: the env's :class:`Scenario`.
        domain: the validated :class:`Domain`.
        capacity: slots per type name (>= what ``domain`` can spawn).
        evaluation: use the evaluation entry window ``[10, t_max - 10)`` instead of
            ``[0, t_max)`` (an event drawn at step 0 never happens, see the module docstring).
    """

    def __init__(self, scenario: Scenario, domain: Domain, capacity: Mapping[str, int], *, evaluation: bool) -> None:
        self.scenario = scenario
        self.domain = domain
        self.evaluation = evaluation
        self.world = World(scenario.types, capacity)
        self.t_max = scenario.t_max
        names = self.world.type_names
        for t in scenario.scripted:  # agents act by their actions, never by the controller
            if t not in names[1:]:
                raise ValueError(f"Scenario {scenario.name!r}: scripted {t!r} is not one of {list(names[1:])}")
        for t in (t for group in scenario.overlap_free for t in group):
            if t not in names:
                raise ValueError(f"Scenario {scenario.name!r}: overlap_free {t!r} is not one of {list(names)}")
        self._scripted_types = [names.index(t) for t in scenario.scripted]
        self._overlap_free = [[names.index(t) for t in group] for group in scenario.overlap_free]
        self.team_return = 0.0
        self.last_action = np.zeros((int(self.world.caps[0]), N_ACTIONS), dtype=np.float32)

    def last_action_index(self) -> np.ndarray:
        """int8 ``(cap_agents,)``: every agent slot's previous action, :data:`NO_LAST_ACTION` before
        its first action (the index form of :attr:`last_action`)."""
        acted = self.last_action.any(axis=1)
        return np.where(acted, self.last_action.argmax(axis=1), NO_LAST_ACTION).astype(np.int8)

    # ------------------------------------------------------------------ episode
    def reset(self, rng: np.random.Generator) -> None:
        self.rng = rng
        w, sc, dom = self.world, self.scenario, self.domain
        w.clear()
        self.team_return = 0.0
        self.last_action[:] = 0.0
        if self.evaluation:
            lo, hi = EVAL_WINDOW_MARGIN, self.t_max - EVAL_WINDOW_MARGIN
        else:
            lo, hi = 0, self.t_max
        events = []  # (step, order, type index, +1 add / -1 leave)
        for l, name in enumerate(w.type_names):
            n0 = dom.sample_init(name, rng)
            w.spawn(l, sc.init_positions(name, n0, rng), step=-1)
            n_in = int(rng.integers(dom.intra[name][0], dom.intra[name][1] + 1))
            n_out = int(rng.integers(dom.leave[name][0], dom.leave[name][1] + 1))
            for s in rng.integers(lo, hi, size=n_in):
                events.append((int(s), len(events), l, 1))
            for s in rng.integers(lo, hi, size=n_out):
                events.append((int(s), len(events), l, -1))
        # An event at step s happens when world.t == s; world.t is never 0 after a step.
        self.events = sorted(e for e in events if e[0] > 0)
        self._next_event = 0
        self._leaving: list[int] = []
        for group in self._overlap_free:
            self._place_without_overlap(group, rng)
        sc.reset(w, rng)

    def _place_without_overlap(self, group: list[int], rng: np.random.Generator) -> None:
        """Re-draw reset positions of the group's entities until each overlaps none before it."""
        w, sc = self.world, self.scenario
        placed = np.zeros(0, dtype=np.int64)
        for l in group:
            for s in w.slots(l):
                one = np.array([s])
                for _ in range(PLACEMENT_TRIES - 1):  # the position drawn at spawn was the first try
                    if not (w.distance(one, placed) <= 0.0).any():
                        break
                    w.pos[s] = sc.init_positions(w.type_names[l], 1, rng)[0]
                placed = np.append(placed, s)

    def _scripted_slots(self) -> np.ndarray:
        """Present slots of the scripted types."""
        slots = [self.world.slots(l) for l in self._scripted_types]
        return slots[0] if len(slots) == 1 else np.concatenate(slots)

    def acting_agents(self) -> np.ndarray:
        """Agent slots that act in the next step (present and not leaving), in slot order."""
        agents = self.world.slots(0)
        return np.setdiff1d(agents, self._leaving) if self._leaving else agents

    def step(self, actions: np.ndarray) -> StepResult:
        """Apply actions of :meth:`acting_agents` (in that order), advance, add/remove entities.

        Events drawn at step ``s`` happen after the physics and the reward of the step that makes
        ``world.t == s``: entering entities are in the observation that step returns, leaving
        ones are seen for the last time there and are removed before the next physics.
        """
        w, sc, rng = self.world, self.scenario, self.rng
        if self._leaving:
            w.remove(np.array(self._leaving))
            self._leaving = []
        agents = w.slots(0)
        force = np.zeros((w.n_slots, 2))
        force[agents] = ACTION_DIRECTIONS[actions] * w.accel[agents][:, None]
        goals = sc.scripted_goals(w, rng)
        if goals is not None:
            bots = self._scripted_slots()
            force[bots] = velocity_control(goals[bots] - w.pos[bots], w.vel[bots])
        w.step(force)
        self.last_action[agents - w.offsets[0]] = _ONE_HOT[actions]
        reward = float(sc.reward(w))
        self.team_return += reward
        entered: list[int] = []
        t = w.t  # steps taken, the reference implementation's counter
        while self._next_event < len(self.events) and self.events[self._next_event][0] == t:
            _, _, l, kind = self.events[self._next_event]
            self._next_event += 1
            name = w.type_names[l]
            if kind > 0:
                slots = w.spawn(l, sc.entry_positions(name, 1, rng), step=t)
                sc.on_spawn(w, slots, rng)
                if l == 0:
                    entered.extend(slots.tolist())
            else:
                staying = np.setdiff1d(w.slots(l), self._leaving)
                self._leaving.append(int(rng.choice(staying)))
        left = sorted(s for s in self._leaving if w.type_of[s] == 0)
        return StepResult(reward, entered, left, w.t >= self.t_max)


_ONE_HOT = np.eye(N_ACTIONS, dtype=np.float32)
