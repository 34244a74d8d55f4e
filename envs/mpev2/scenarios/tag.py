"""Tag: agents evade adversaries that chase the nearest agent, and stay in the play area.

Entity types: ``agent`` (learners, accel 4.0, max speed 1.3, colliding) and ``adversary``
(scripted, max speed 1.0, colliding). ``t_max = 200``, ``B = 2``.

Adversaries chase: each one's goal point is the position of its nearest agent, and the core's
one-step velocity controller (``mpev2.core.velocity_control``) steers it there.

Reset: agents ``U(-0.25B, 0.25B)^2``; adversaries x ``U(-B, -0.6B)``, y ``U(0.6B, B)``; agents
then adversaries, each position re-drawn (up to 100 draws) until it overlaps no entity placed
before it. Mid-episode entries of both types on the square ``|x| = 0.98 B or |y| = 0.98 B``.

Reward per step (paper A2): ``sum_a [boundary_penalty(a) - 2 * #{adv : d(a, adv) < 0}]``,
with ``boundary_penalty = max(-25, min(-5^(|x|-2), -5^(|y|-2)))`` outside ``[-B, B]^2``.

Run ``python -m mpev2.scenarios.tag`` to write a GIF of a random rollout.
"""

from __future__ import annotations

import numpy as np

from mpev2.core import EntityType, Scenario, World, boundary_penalty

COLLISION_PENALTY = 2.0


def chase_nearest(world: World, chasers: np.ndarray, prey: np.ndarray) -> np.ndarray:
    """Goal points ``(C, 2)``: every chaser's is the position of its nearest prey."""
    goals = np.zeros((world.n_slots, 2))
    goals[chasers] = world.pos[prey[world.distance(chasers, prey).argmin(axis=1)]]
    return goals


class Tag(Scenario):
    name = "tag"
    t_max = 200
    bound = 2.0
    types = (
        EntityType("agent", accel=4.0, max_speed=1.3, collide=True),
        EntityType("adversary", max_speed=1.0, collide=True),
    )
    scripted = ("adversary",)
    overlap_free = (("agent", "adversary"),)

    def init_positions(self, type_name: str, n: int, rng: np.random.Generator) -> np.ndarray:
        b = self.bound
        if type_name == "agent":
            return rng.uniform(-0.25 * b, 0.25 * b, size=(n, 2))
        return np.stack([rng.uniform(-b, -0.6 * b, n), rng.uniform(0.6 * b, b, n)], axis=1)

    def scripted_goals(self, world: World, rng: np.random.Generator) -> np.ndarray:
        return chase_nearest(world, world.slots(1), world.slots(0))

    def reward(self, world: World) -> float:
        agents = world.slots(0)
        hits = (world.distance(agents, world.slots(1)) < 0).sum()
        return float(boundary_penalty(world.pos[agents], self.bound).sum() - COLLISION_PENALTY * hits)


if __name__ == "__main__":
    from mpev2.demo import demo

    demo("tag")
