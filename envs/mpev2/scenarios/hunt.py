"""Hunt: agents run down adversaries that flee a close agent and otherwise jitter at random.

Entity types: ``agent`` (learners, accel 3.0, max speed 1.3, colliding) and ``adversary``
(scripted, max speed 1.0, colliding). ``t_max = 200``, ``B = 2``.

Adversaries, every step, each with ``p`` its position and ``v`` its velocity:

1. goal vector ``d = p - p_a`` (straight away from ``a``) when its nearest agent ``a`` is
   within ``|p - p_a| < B / 2`` (centre distance); otherwise a fresh ``d ~ U(-1, 1)^2``;
2. per axis, if ``p + v dt`` would leave ``[-B, B]``, that axis of ``d`` becomes
   ``(+-B) - p`` (the goal is the edge it would cross), so adversaries stay in the play area;
3. the goal point ``p + d`` is steered to by the core's one-step velocity controller
   (``mpev2.core.velocity_control``).

Reset: agents with ``|x|, |y|`` in ``[0.25B, B]`` (random signs, i.e. the four corner regions);
adversaries ``U(-0.25B, 0.25B)^2``; agents then adversaries, each position re-drawn (up to 100
draws) until it overlaps no entity placed before it. Mid-episode entries of both types on the
square ``|x| = 0.98 B or |y| = 0.98 B``.

Reward per step (paper A7): ``-(mean_adv min_a d(a, adv) + mean_a min_adv d(a, adv))``.

Run ``python -m mpev2.scenarios.hunt`` to write a GIF of a random rollout.
"""

from __future__ import annotations

import numpy as np

from mpev2.core import DT, EntityType, Scenario, World

FLEE_RADIUS = 0.5  # fraction of B: an agent closer than this (centre distance) is fled from
RANDOM_STEP = 1.0  # half-width of the random goal vector's square


class Hunt(Scenario):
    name = "hunt"
    t_max = 200
    bound = 2.0
    types = (
        EntityType("agent", accel=3.0, max_speed=1.3, collide=True),
        EntityType("adversary", max_speed=1.0, collide=True),
    )
    scripted = ("adversary",)
    overlap_free = (("agent", "adversary"),)

    def init_positions(self, type_name: str, n: int, rng: np.random.Generator) -> np.ndarray:
        b = self.bound
        if type_name == "agent":
            mag = rng.uniform(0.25 * b, b, size=(n, 2))
            return mag * rng.choice([-1.0, 1.0], size=(n, 2))
        return rng.uniform(-0.25 * b, 0.25 * b, size=(n, 2))

    def scripted_goals(self, world: World, rng: np.random.Generator) -> np.ndarray:
        agents, adv = world.slots(0), world.slots(1)
        p, v, b = world.pos[adv], world.vel[adv], self.bound
        away = p[:, None, :] - world.pos[agents][None, :, :]  # (n_adv, n_a, 2)
        centre = np.sqrt((away**2).sum(-1))
        nearest = centre.argmin(axis=1)
        rows = np.arange(len(adv))
        flee = centre[rows, nearest] < FLEE_RADIUS * b
        d = np.where(flee[:, None], away[rows, nearest], rng.uniform(-RANDOM_STEP, RANDOM_STEP, size=p.shape))
        ahead = p + v * DT
        d = np.where(ahead < -b, -b - p, np.where(ahead > b, b - p, d))
        goals = np.zeros((world.n_slots, 2))
        goals[adv] = p + d
        return goals

    def reward(self, world: World) -> float:
        d = world.distance(world.slots(0), world.slots(1))  # (n_a, n_adv)
        return -float(d.min(axis=0).mean() + d.min(axis=1).mean())


if __name__ == "__main__":
    from mpev2.demo import demo

    demo("hunt")
