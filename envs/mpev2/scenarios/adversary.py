"""Adversary: agents cover the targets while luring adversaries to decoys.

Entity types (L = 4): ``agent`` (learners, accel 1.5, no max speed, non-colliding),
``adversary`` (scripted, max speed 1.0, non-colliding), ``target`` and ``decoy`` (static
landmarks, non-colliding). ``t_max = 150``, ``B = 1.3``.

Adversaries cannot tell targets from decoys: all of them head for the landmark (target or
decoy) with the smallest summed distance ``sum_a d(a, landmark)`` to the agents; that landmark is
their goal point, and the core's one-step velocity controller (``mpev2.core.velocity_control``)
steers them there.

Reset: everything uniform in ``[-B, B]^2``. Mid-episode: agents and adversaries enter on the
boundary square ``|x| = B or |y| = B`` itself (not at ``0.98 B`` as in the other envs: the
reference implementation's rule), targets and decoys uniformly in ``[-B, B]^2``.

Reward per step (paper A6): ``-sum_tar min_a d(a, tar) + sum_tar min_adv d(adv, tar)``.

Run ``python -m mpev2.scenarios.adversary`` to write a GIF of a random rollout.
"""

from __future__ import annotations

import numpy as np

from mpev2.core import EntityType, Scenario, World


class Adversary(Scenario):
    name = "adversary"
    t_max = 150
    bound = 1.3
    types = (
        EntityType("agent", accel=1.5),
        EntityType("adversary", max_speed=1.0),
        EntityType("target", movable=False),
        EntityType("decoy", movable=False),
    )
    scripted = ("adversary",)
    entry_scale = 1.0

    def entry_positions(self, type_name: str, n: int, rng: np.random.Generator) -> np.ndarray:
        if type_name in ("target", "decoy"):
            return self.init_positions(type_name, n, rng)
        return super().entry_positions(type_name, n, rng)

    def scripted_goals(self, world: World, rng: np.random.Generator) -> np.ndarray:
        landmarks = np.concatenate([world.slots(2), world.slots(3)])
        lure = landmarks[world.distance(world.slots(0), landmarks).sum(axis=0).argmin()]
        goals = np.zeros((world.n_slots, 2))
        goals[world.slots(1)] = world.pos[lure]
        return goals

    def reward(self, world: World) -> float:
        targets = world.slots(2)
        agents_near = world.distance(world.slots(0), targets).min(axis=0).sum()
        adversaries_near = world.distance(world.slots(1), targets).min(axis=0).sum()
        return float(adversaries_near - agents_near)


if __name__ == "__main__":
    from mpev2.demo import demo

    demo("adversary")
