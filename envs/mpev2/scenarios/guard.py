"""Guard: agents escort scripted targets that wander point-to-point, without touching them.

Entity types: ``agent`` (learners, accel 4.0, max speed 1.3, colliding) and ``target``
(scripted, max speed 1.0, colliding). ``t_max = 200``, ``B = 2``.

Targets head for a goal point, steered by the core's one-step velocity controller
(``mpev2.core.velocity_control``). The goal schedule is the reference implementation's
(``flickerfusion305/FlickerFusion``, ``simple_guard.py``):

- until its first new goal a target's goal is its own current position (so it stands still,
  braking if pushed): at reset, and from the step it enters mid-episode on;
- new goals for all present targets are drawn right after step 1 and then every 51 steps, i.e.
  after the steps ``world.t = 1, 52, 103, 154``, and steered to from the next step on; a target
  that enters at such a step is not among them (it keeps its own position until the next draw);
- drawing: targets in slot order, each goal its position then + ``U(-0.75, 0.75)^2``, clipped
  per axis to ``[-(B - 0.05), B - 0.05]``, and re-drawn until it is at least 0.2 from every goal
  accepted before it in this draw, at most ``50 n`` draws in all for ``n`` targets; if they run
  out (where the reference implementation fails) the targets left take one draw each, unchecked.

Reset: agents uniform in ``[-B, B]^2``; targets ``U(-0.5B, 0.5B)^2``; agents then targets, each
position re-drawn (up to 100 draws) until it overlaps no entity placed before it. Mid-episode
entries of both types on the square ``|x| = 0.98 B or |y| = 0.98 B``.

Reward per step (paper A4): for every target, minus the sum of the distances ``d`` of its
``ceil(n_a / n_tar)`` closest agents, and ``-5`` per agent-target contact (``d < 0``).

Run ``python -m mpev2.scenarios.guard`` to write a GIF of a random rollout.
"""

from __future__ import annotations

import math

import numpy as np

from mpev2.core import EntityType, Scenario, World

GOAL_FIRST = 1  # steps taken when the first new goals are drawn
GOAL_PERIOD = 51  # steps between two draws
GOAL_STEP = 0.75  # half-width of the offset square
GOAL_SPACING = 0.2  # least distance between two goals of one draw
GOAL_EDGE_MARGIN = 0.05  # goals stay this far inside the bound
GOAL_DRAWS_PER_TARGET = 50
CONTACT_PENALTY = 5.0


class Guard(Scenario):
    name = "guard"
    t_max = 200
    bound = 2.0
    types = (
        EntityType("agent", accel=4.0, max_speed=1.3, collide=True),
        EntityType("target", max_speed=1.0, collide=True),
    )
    scripted = ("target",)
    overlap_free = (("agent", "target"),)

    def init_positions(self, type_name: str, n: int, rng: np.random.Generator) -> np.ndarray:
        if type_name == "target":
            return rng.uniform(-0.5 * self.bound, 0.5 * self.bound, size=(n, 2))
        return super().init_positions(type_name, n, rng)

    def reset(self, world: World, rng: np.random.Generator) -> None:
        self.goal = np.zeros((world.n_slots, 2))
        #: Slots whose goal is their own current position (no goal drawn for them yet).
        self.holding = np.zeros(world.n_slots, dtype=bool)
        self.holding[world.slots(1)] = True

    def on_spawn(self, world: World, slots: np.ndarray, rng: np.random.Generator) -> None:
        if world.type_of[slots[0]] == 1:
            self.holding[slots] = True

    def new_goals(self, pos: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One draw of goals ``(n, 2)`` for targets at ``pos`` ``(n, 2)`` (module docstring)."""
        lim = self.bound - GOAL_EDGE_MARGIN
        goals: list[np.ndarray] = []
        for _ in range(GOAL_DRAWS_PER_TARGET * len(pos)):
            if len(goals) == len(pos):
                break
            g = np.clip(pos[len(goals)] + rng.uniform(-GOAL_STEP, GOAL_STEP, 2), -lim, lim)
            if all(np.sqrt(((g - h) ** 2).sum()) >= GOAL_SPACING for h in goals):
                goals.append(g)
        rest = pos[len(goals) :] + rng.uniform(-GOAL_STEP, GOAL_STEP, (len(pos) - len(goals), 2))
        return np.concatenate([np.reshape(goals, (-1, 2)), np.clip(rest, -lim, lim)])

    def scripted_goals(self, world: World, rng: np.random.Generator) -> np.ndarray:
        if world.t >= GOAL_FIRST and (world.t - GOAL_FIRST) % GOAL_PERIOD == 0:
            # Targets that entered at this step are added after the draw in the reference.
            targets = world.slots(1)
            targets = targets[world.spawn_step[targets] < world.t]
            self.goal[targets] = self.new_goals(world.pos[targets], rng)
            self.holding[targets] = False
        self.goal[self.holding] = world.pos[self.holding]
        return self.goal

    def reward(self, world: World) -> float:
        d = world.distance(world.slots(0), world.slots(1))  # (n_a, n_tar)
        n_a, n_tar = d.shape
        k = math.ceil(n_a / n_tar)
        closest = np.partition(d, k - 1, axis=0)[:k] if k < n_a else d
        return float(-closest.sum() - CONTACT_PENALTY * (d < 0).sum())


if __name__ == "__main__":
    from mpev2.demo import demo

    demo("guard")
