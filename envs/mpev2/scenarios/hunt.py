"""Hunt: agents run down adversaries that flee the nearest agent and otherwise wander.

Entity types: ``agent`` (learners, accel 3.0, max speed 1.3, colliding) and ``adversary``
(scripted, max speed 1.0, colliding). ``t_max = 200``, ``B = 2``.

Adversaries: when the nearest agent is within ``d < 1.0`` they move straight away from it;
otherwise they wander (a heading that turns by ``U(-0.5, 0.5)`` rad per step, at half
strength). Beyond ``0.8 B`` on an axis they are steered back towards the centre, so they stay
in the play area.

Reset: agents with ``|x|, |y|`` in ``[0.25B, B]`` (random signs, i.e. the four corner regions);
adversaries ``U(-0.25B, 0.25B)^2``. Mid-episode entries of both types on the boundary square.

Reward per step (paper A7): ``-(mean_adv min_a d(a, adv) + mean_a min_adv d(a, adv))``.

Run ``python -m mpev2.scenarios.hunt`` to write a GIF of a random rollout.
"""

from __future__ import annotations

import numpy as np

from mpev2.core import EntityType, Scenario, World

FLEE_RADIUS = 1.0
WANDER_TURN = 0.5
WANDER_STRENGTH = 0.5
STEER_START = 0.8  # fraction of B where the pull back to the centre starts
STEER_GAIN = 2.0


class Hunt(Scenario):
    name = "hunt"
    t_max = 200
    bound = 2.0
    types = (
        EntityType("agent", accel=3.0, max_speed=1.3, collide=True),
        EntityType("adversary", max_speed=1.0, collide=True),
    )
    scripted = ("adversary",)

    def init_positions(self, type_name: str, n: int, rng: np.random.Generator) -> np.ndarray:
        b = self.bound
        if type_name == "agent":
            mag = rng.uniform(0.25 * b, b, size=(n, 2))
            return mag * rng.choice([-1.0, 1.0], size=(n, 2))
        return rng.uniform(-0.25 * b, 0.25 * b, size=(n, 2))

    def reset(self, world: World, rng: np.random.Generator) -> None:
        self.heading = rng.uniform(0.0, 2 * np.pi, size=world.n_slots)

    def scripted_directions(self, world: World, rng: np.random.Generator) -> np.ndarray:
        agents, adv = world.slots(0), world.slots(1)
        d = world.distance(adv, agents)
        nearest = agents[d.argmin(axis=1)]
        away = world.pos[adv] - world.pos[nearest]
        away /= np.maximum(np.sqrt((away**2).sum(-1, keepdims=True)), 1e-9)
        self.heading[adv] += rng.uniform(-WANDER_TURN, WANDER_TURN, size=len(adv))
        wander = WANDER_STRENGTH * np.stack([np.cos(self.heading[adv]), np.sin(self.heading[adv])], 1)
        fleeing = (d.min(axis=1) < FLEE_RADIUS)[:, None]
        direction = np.where(fleeing, away, wander)
        pos = world.pos[adv]
        excess = np.maximum(np.abs(pos) - STEER_START * self.bound, 0.0) / ((1 - STEER_START) * self.bound)
        direction -= STEER_GAIN * np.sign(pos) * excess
        desired = np.zeros((world.n_slots, 2))
        desired[adv] = direction
        return desired

    def reward(self, world: World) -> float:
        d = world.distance(world.slots(0), world.slots(1))  # (n_a, n_adv)
        return -float(d.min(axis=0).mean() + d.min(axis=1).mean())


if __name__ == "__main__":
    from mpev2.render import demo

    demo("hunt")
