"""Greedy rollouts of a trained team: one loop for every algorithm and every evaluation.

``run_episodes(policy, env, episodes=..., seed=...)`` plays ``episodes`` episodes of a
multi-agent env (RLlib ``MultiAgentEnv`` semantics, the env contract of :mod:`rllib_ff.contract`)
and returns each episode's *team* return, the ``"team_return"`` of the last step's infos (one
shared reward per step, the paper's metric), not a sum over agents.

Seeding, the same for QMIX's ``evaluate()``, ``rllib_ff.evaluate`` and the PPO baseline: episode
``i`` is reset with seed ``seed + i``, and the generator given to ``obs_transform`` is
``numpy.random.default_rng(seed)``, made once per call. So the same ``seed`` means the same
episodes for any algorithm. Where a caller gives no ``seed``, it is
:func:`evaluation_seed` ``(training seed)`` = the training run's ``config.seed`` (0 when None) +
:data:`EVAL_SEED_OFFSET`: QMIX's ``algo.evaluate()`` and ``rllib_ff.evaluate(algo_or_checkpoint,
...)`` then play the same episodes, and never a training episode (training resets draw 63-bit
seeds, :mod:`rllib_ff.env_runner`).

Every step, the observations of the agents present (those not ``terminated`` at an earlier step)
are stacked per key into one batch; ``obs_transform(stacked, rng)`` (e.g. FlickerFusion's
evaluation dropout) rewrites it if given, and its ``start_episode()`` is called after every reset
when it has one (per-episode state); ``policy.act(agent_ids, stacked)`` returns one action per
agent. A :class:`Policy` is anything with ``start_episode()`` and ``act()``:
:class:`RecurrentModulePolicy` drives a stateful RLModule whose ``forward_inference`` returns
greedy ``Columns.ACTIONS`` (QMIX's agent module: every agent's GRU state starts fresh when it
appears); the PPO baseline has its own flat-observation policy; :class:`UniformRandomPolicy` is
the uniform-random team every trained team should beat (its own generator, seeded once per call).

With ``frames`` (a list), ``env.render()`` is appended after the reset and after every step.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol

import numpy as np
import torch
from ray.rllib.core.columns import Columns

from rllib_ff.contract import TEAM_RETURN
from rllib_ff.modules.absent_agents import ABSENT_AGENTS, absent_agents_rule, entry_state

#: RLlib's "every agent" key of terminateds / truncateds.
ALL_AGENTS = "__all__"
#: The default evaluation seed is the training seed plus this (see the module docstring).
EVAL_SEED_OFFSET = 10_000

ObsTransform = Callable[[dict[str, np.ndarray], np.random.Generator], dict[str, np.ndarray]]


class Policy(Protocol):
    """What :func:`run_episodes` asks of a team's policy."""

    def start_episode(self) -> None:
        """A new episode begins (forget every agent's memory)."""

    def act(self, agent_ids: Sequence[Any], obs: Mapping[str, np.ndarray]) -> Sequence[int]:
        """Greedy actions of ``agent_ids``, whose observations are stacked per key in ``obs``."""


class RecurrentModulePolicy:
    """A stateful RLModule as a :class:`Policy`: one batched ``forward_inference`` per step over
    the present agents (observations ``[N, 1, ...]``), each agent's recurrent state kept by id and
    started, when it first appears at the episode's step ``t``, from ``get_initial_state()`` (at
    ``t = 0``, or for a module without the ``absent_agents`` rule of
    :mod:`rllib_ff.modules.absent_agents`) or from that rule's
    :func:`~rllib_ff.modules.absent_agents.entry_state` ``(module, t)``, as on the training runners.
    Observations and states go to the device of the module's parameters (QMIX evaluates on its
    learner's module, which may be on a GPU); the actions come back as Python ints."""

    def __init__(self, module: Any) -> None:
        self.module = module
        self._device = next((p.device for p in module.parameters()), torch.device("cpu"))
        self._init = {k: torch.as_tensor(v, device=self._device) for k, v in module.get_initial_state().items()}
        self._state: dict[Any, dict[str, torch.Tensor]] = {}
        self._t = 0
        self._entry = hasattr(module, "nets") and absent_agents_rule(module.model_config) != ABSENT_AGENTS[0]

    def start_episode(self) -> None:
        self._state = {}
        self._t = 0

    def act(self, agent_ids: Sequence[Any], obs: Mapping[str, np.ndarray]) -> list[int]:
        init = self._init
        if self._entry and self._t > 0 and any(a not in self._state for a in agent_ids):
            init = {k: torch.as_tensor(v, device=self._device) for k, v in entry_state(self.module, self._t).items()}
        self._t += 1
        batch = {
            Columns.OBS: {k: torch.from_numpy(np.asarray(v)).unsqueeze(1).to(self._device) for k, v in obs.items()},
            Columns.STATE_IN: {
                k: torch.stack([self._state.get(a, {}).get(k, init[k]) for a in agent_ids]) for k in init
            },
        }
        with torch.no_grad():
            out = self.module.forward_inference(batch)
        state_out = out[Columns.STATE_OUT]
        self._state = {a: {k: state_out[k][j] for k in state_out} for j, a in enumerate(agent_ids)}
        return out[Columns.ACTIONS].reshape(len(agent_ids)).tolist()


class UniformRandomPolicy:
    """Every agent takes a uniformly random action of its ``Discrete`` action space each step.

    ``action_space(agent_id)`` gives that space (e.g. ``env.get_action_space``); the actions come
    from ``numpy.random.default_rng(seed)``, made once, so the same ``seed`` and episodes give the
    same actions.
    """

    def __init__(self, action_space: Callable[[Any], Any], *, seed: int) -> None:
        self.action_space = action_space
        self.rng = np.random.default_rng(seed)

    def start_episode(self) -> None:
        pass  # no memory

    def act(self, agent_ids: Sequence[Any], obs: Mapping[str, np.ndarray]) -> list[int]:
        sizes = [int(self.action_space(a).n) for a in agent_ids]
        return [int(self.rng.integers(n)) for n in sizes]


def evaluation_seed(training_seed: int | None) -> int:
    """The default first reset seed of a greedy evaluation of a team trained with ``config.seed =
    training_seed``: ``training_seed + EVAL_SEED_OFFSET`` (``None`` counts as 0)."""
    return int(training_seed or 0) + EVAL_SEED_OFFSET


def run_episodes(
    policy: Policy,
    env: Any,
    *,
    episodes: int,
    seed: int,
    obs_transform: ObsTransform | None = None,
    frames: list[np.ndarray] | None = None,
) -> list[float]:
    """Team returns of ``episodes`` greedy episodes of ``env`` (see the module docstring)."""
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes <= 0:
        raise ValueError(f"episodes must be a positive int, got {episodes!r}")
    rng = np.random.default_rng(seed)
    start_transform = getattr(obs_transform, "start_episode", None)
    returns = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        policy.start_episode()
        if start_transform is not None:
            start_transform()
        if frames is not None:
            frames.append(env.render())
        info: Mapping = {}
        while True:
            ids = list(obs)
            stacked = {k: np.stack([obs[a][k] for a in ids]) for k in obs[ids[0]]}
            if obs_transform is not None:
                stacked = obs_transform(stacked, rng)
            actions = policy.act(ids, stacked)
            obs, _, terms, truncs, infos = env.step(dict(zip(ids, actions)))
            if frames is not None:
                frames.append(env.render())
            if infos:
                info = next(iter(infos.values()))
            if terms.get(ALL_AGENTS) or truncs.get(ALL_AGENTS):
                break
            obs = {a: o for a, o in obs.items() if not terms.get(a, False)}  # who left acts no more
        if TEAM_RETURN not in info:
            raise ValueError(
                f"the env's step infos carry no {TEAM_RETURN!r} (the episode's team return so far), which "
                f"evaluation reports; got info keys {sorted(info)}"
            )
        returns.append(float(info[TEAM_RETURN]))
    return returns


__all__ = [
    "EVAL_SEED_OFFSET",
    "TEAM_RETURN",
    "ObsTransform",
    "Policy",
    "RecurrentModulePolicy",
    "UniformRandomPolicy",
    "evaluation_seed",
    "run_episodes",
]
