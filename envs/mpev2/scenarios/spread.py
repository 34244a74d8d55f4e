"""Spread: agents cover static targets (MPE ``simple_spread`` with a changing composition).

Entity types: ``agent`` (learners, accel 1.5, no max speed, no collisions, radius 0.04) and
``target`` (static, non-colliding, radius 0.04). ``t_max = 100``, ``B = 1``.

Reset: agents and targets uniform in ``[-B, B]^2``; the targets' positions are re-drawn (up to
100 draws) until each overlaps no target placed before it, and so are the agents' among the
agents. Mid-episode: agents enter on the square ``|x| = 0.98 B or |y| = 0.98 B``, targets
uniformly in the disk of radius 0.8 (the reference implementation's rule).

Reward per step (paper A3): ``-sum_tar min_a d(a, tar)``.

Run ``python -m mpev2.scenarios.spread`` to write a GIF of a random rollout.
"""

from __future__ import annotations

import numpy as np

from mpev2.core import EntityType, Scenario, World

TARGET_DISK_RADIUS = 0.8


class Spread(Scenario):
    name = "spread"
    t_max = 100
    bound = 1.0
    types = (EntityType("agent", radius=0.04, accel=1.5), EntityType("target", radius=0.04, movable=False))
    overlap_free = (("agent",), ("target",))

    def entry_positions(self, type_name: str, n: int, rng: np.random.Generator) -> np.ndarray:
        if type_name == "target":
            r = TARGET_DISK_RADIUS * np.sqrt(rng.uniform(0.0, 1.0, n))
            phi = rng.uniform(0.0, 2 * np.pi, n)
            return np.stack([r * np.cos(phi), r * np.sin(phi)], axis=1)
        return super().entry_positions(type_name, n, rng)

    def reward(self, world: World) -> float:
        return -float(world.distance(world.slots(0), world.slots(1)).min(axis=0).sum())


if __name__ == "__main__":
    from mpev2.demo import demo

    demo("spread")
