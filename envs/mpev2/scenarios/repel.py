"""Repel: agents keep away from adversaries that chase the nearest agent, inside the area.

Entity types: ``agent`` (learners, accel 4.0, max speed 1.3, colliding) and ``adversary``
(scripted, max speed 1.0, colliding). ``t_max = 150``, ``B = 2.5``.

Adversaries chase as in Tag: each one's goal point is the position of its nearest agent, and the
core's one-step velocity controller (``mpev2.core.velocity_control``) steers it there.

Reset: agents uniform in ``[-B, B]^2``; adversaries ``U(-0.2, 0.2)^2``; agents then adversaries,
each position re-drawn (up to 100 draws) until it overlaps no entity placed before it.
Mid-episode entries of both types on the square ``|x| = 0.98 B or |y| = 0.98 B``.

Reward per step (paper A5): ``sum_a boundary_penalty(a) + sum_adv min_a d(a, adv)``.
The boundary penalty keeps the paper's literal 2, ``max(-25, min(-5^(|x|-2), -5^(|y|-2)))``,
although ``B = 2.5`` here, so at the edge it already starts near ``-5^0.5 = -2.2``.

Run ``python -m mpev2.scenarios.repel`` to write a GIF of a random rollout.
"""

from __future__ import annotations

import numpy as np

from mpev2.core import EntityType, Scenario, World, boundary_penalty
from mpev2.scenarios.tag import chase_nearest


class Repel(Scenario):
    name = "repel"
    t_max = 150
    bound = 2.5
    types = (
        EntityType("agent", accel=4.0, max_speed=1.3, collide=True),
        EntityType("adversary", max_speed=1.0, collide=True),
    )
    scripted = ("adversary",)
    overlap_free = (("agent", "adversary"),)

    def init_positions(self, type_name: str, n: int, rng: np.random.Generator) -> np.ndarray:
        if type_name == "adversary":
            return rng.uniform(-0.2, 0.2, size=(n, 2))
        return super().init_positions(type_name, n, rng)

    def scripted_goals(self, world: World, rng: np.random.Generator) -> np.ndarray:
        return chase_nearest(world, world.slots(1), world.slots(0))

    def reward(self, world: World) -> float:
        agents, adv = world.slots(0), world.slots(1)
        spread = world.distance(agents, adv).min(axis=0).sum()
        return float(boundary_penalty(world.pos[agents], self.bound).sum() + spread)


if __name__ == "__main__":
    from mpev2.demo import demo

    demo("repel")
