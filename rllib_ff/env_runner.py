"""An RLlib env runner whose every sub-env reset starts a new episode, reproducible from the seed.

RLlib 2.60's ``MultiAgentEnvRunner`` resets all its sub-envs at the start of every
``sample(num_episodes=...)`` call (the call QMIX samples with) with the same config-derived
seed, ``config.seed + worker_index`` (sub-env ``i`` gets that ``+ i``): a seeded run replays the
same episodes at every call, two runners overlap (runner 1's sub-env 1 is runner 2's sub-env 0),
and without a seed every forced reset passes ``None``. :class:`FreshEpisodeEnvRunner` replaces
the seed of *every* sub-env reset, forced or automatic (the vector env's autoreset after an
episode ends), by one drawn for exactly that reset::

    numpy.random.SeedSequence(entropy, spawn_key=(role, worker_index, env_index, generation,
                                                  origin, reset_index)) -> a 63-bit int

- ``entropy``: ``config.seed`` (a non-negative int), or, unseeded, fresh OS entropy drawn once
  per runner (so no two sub-envs or runners are clones);
- ``role``: 0 on training runners, 1 on evaluation runners; ``worker_index``: 0 for the local
  runner, 1.. for remote ones; ``env_index``: the sub-env's index in the runner's vector env;
- ``reset_index``: how many times that sub-env has been reset so far (kept across
  ``make_env()`` re-creations of the vector env);
- ``generation`` / ``origin``: 0 / 0 in a fresh run; see "Restored algorithms".

Random connector pieces (an env-to-module piece with a ``reseed(seed)`` method, e.g.
FlickerFusion's ``EntityDropout``) get one stream per runner and generation, restarted with
``SeedSequence(entropy, spawn_key=(CONNECTOR_STREAM, role, worker_index, generation, origin))``
when the runner is built and at every new generation: no two runners draw the same dropout, and
a restored run does not replay its parent's.

So the same ``config.seed`` gives every sub-env the same sequence of episodes, for any
``num_env_runners`` and ``num_envs_per_env_runner``, whatever the policy does; every reset gets
a new seed (distinct episodes for any env that draws its episode from ``reset(seed=...)``, the
gymnasium contract). The seed given to ``reset`` by RLlib or the vector env is ignored.

Restored algorithms
-------------------
RLlib checkpoints only the local env runner's state. That state carries
``RESET_SEEDS_STATE = {generation, origin, reset_counts}``; setting it on a runner (restoring a
checkpoint) starts generation ``saved + 1`` with every reset counter at 0.
:func:`sync_reset_seeds` (called by ``QMIX`` after every restore) then gives every runner of the
algorithm, local and remote, that generation and ``origin`` = the restored lifetime env-step
count. Guaranteed: a restored run never replays the episodes of the run it was restored from
(nor of that run's ancestors: generations only grow along a chain of restores), and restoring
the same checkpoint twice gives the same episodes. Not guaranteed: the restored run is not the
episode-by-episode continuation of the uninterrupted run. A remote runner that RLlib re-creates
after a failure receives the local runner's state, so it starts generation ``local + 1`` and
does not repeat its own earlier episodes (a second re-creation within one generation would
repeat the first one's, as would a restore sharing that generation and origin). Other
algorithms (e.g. RLlib's PPO) restore the local runner's generation by themselves; call
:func:`sync_reset_seeds` after restoring them to move remote runners on too.

Agent order
-----------
RLlib's ``MultiAgentEpisode`` returns the agents to act (and those that stepped, and all its
agents) as Python ``set`` objects, and its connector pieces build the module's batch by
iterating them. A set of string agent ids iterates in an order that depends on the process's
hash seed (``PYTHONHASHSEED``, random per process), so the batch row of each agent, and with it
which epsilon-greedy and dropout draw each agent gets, changed from one process to the next:
two runs with the same ``config.seed`` diverged. This runner's episodes
(:class:`AgentOrderEpisode`) return the same agents as insertion-ordered set views instead (the
order the env reports its observations in), so a seeded run's rows, draws and hence episodes are
the same in every process.

Per-step cost
-------------
RLlib's runner logs six metric values per agent at every env step of every sub-env
(``_increase_sampled_metrics``, ~20% of a Tag sample under a profiler); this runner counts them
in plain dicts and logs each total once at the end of every ``sample()`` (the same sums, so the
same results). An env whose ``fresh_observations`` attribute is true (it returns new arrays at
every step and never changes them afterwards; MPEv2 does) is stepped without the vector env's
defensive deep copy of every observation. RLlib's seeding turns torch's deterministic algorithms
on, and with them a NaN fill of every new tensor; the runner turns that fill off
(:mod:`rllib_ff.torch_settings`).

Use it with ``config.env_runners(env_runner_cls=FreshEpisodeEnvRunner)`` (``QMIXConfig`` and the
PPO baseline set it by default). It needs a multi-agent config, like RLlib's runner.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable, Collection, KeysView
from typing import Any

import gymnasium as gym
import numpy as np
from ray.rllib.env.multi_agent_env_runner import MultiAgentEnvRunner
from ray.rllib.env.multi_agent_episode import MultiAgentEpisode
from ray.rllib.utils.annotations import override
from ray.rllib.utils.metrics import (
    ENV_RUNNER_RESULTS,
    NUM_AGENT_STEPS_SAMPLED,
    NUM_AGENT_STEPS_SAMPLED_LIFETIME,
    NUM_ENV_STEPS_SAMPLED,
    NUM_ENV_STEPS_SAMPLED_LIFETIME,
    NUM_EPISODES,
    NUM_EPISODES_LIFETIME,
    NUM_MODULE_STEPS_SAMPLED,
    NUM_MODULE_STEPS_SAMPLED_LIFETIME,
)

from rllib_ff.torch_settings import skip_empty_tensor_fill

#: Key of the reset-seed state in the runner's ``get_state()`` (and so in checkpoints).
RESET_SEEDS_STATE = "reset_seeds"
GENERATION = "generation"
ORIGIN = "origin"
RESET_COUNTS = "reset_counts"
#: ``role`` entry of the spawn key.
TRAINING_ROLE, EVALUATION_ROLE = 0, 1
#: Reset seeds are non-negative ints below 2**SEED_BITS (fit an int64).
SEED_BITS = 63
#: First spawn-key entry of connector streams (reset keys start with a role, 0 or 1).
CONNECTOR_STREAM = 2


def reset_seed(
    *, entropy: int, role: int, worker_index: int, env_index: int, generation: int, origin: int, reset_index: int
) -> int:
    """The seed of one sub-env reset (see the module docstring)."""
    seq = np.random.SeedSequence(entropy, spawn_key=(role, worker_index, env_index, generation, origin, reset_index))
    return int(seq.generate_state(1, dtype=np.uint64)[0]) >> (64 - SEED_BITS)


def connector_seed(*, entropy: int, role: int, worker_index: int, generation: int, origin: int) -> int:
    """The seed of a runner's random connector pieces in one generation (see the module docstring)."""
    seq = np.random.SeedSequence(entropy, spawn_key=(CONNECTOR_STREAM, role, worker_index, generation, origin))
    return int(seq.generate_state(1, dtype=np.uint64)[0]) >> (64 - SEED_BITS)


def root_entropy(seed: Any) -> int:
    """``seed`` itself (a non-negative int), or fresh OS entropy when ``seed`` is None."""
    if seed is None:
        return int(np.random.SeedSequence().entropy)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"config.seed must be a non-negative int or None, got {seed!r}")
    return int(seed)


class _SeedEveryReset(gym.Wrapper):
    """Sub-env wrapper: every ``reset`` gets ``next_seed()`` instead of the seed it was given."""

    def __init__(self, env: gym.Env, next_seed: Callable[[], int]) -> None:
        super().__init__(env)
        self._next_seed = next_seed

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, Any]:
        return self.env.reset(seed=self._next_seed(), options=options)


class _SampledCounts:
    """What RLlib's runner logs per env step, summed until :meth:`flush` logs the totals."""

    def __init__(self) -> None:
        self.env_steps, self.episodes = 0, 0
        self.agents: dict[str, int] = {}
        self.modules: dict[Any, int] = {}

    def flush(self, metrics: Any) -> None:
        """Log the sums exactly as RLlib's ``_increase_sampled_metrics`` would have, then reset."""
        if self.env_steps:
            metrics.log_value(NUM_ENV_STEPS_SAMPLED, self.env_steps, reduce="sum")
            metrics.log_value(
                NUM_ENV_STEPS_SAMPLED_LIFETIME, self.env_steps, reduce="lifetime_sum", with_throughput=True
            )
        if self.episodes:
            metrics.log_value(NUM_EPISODES, self.episodes, reduce="sum")
            metrics.log_value(NUM_EPISODES_LIFETIME, self.episodes, reduce="lifetime_sum")
        for aid, n in self.agents.items():
            metrics.log_value((NUM_AGENT_STEPS_SAMPLED, aid), n, reduce="sum")
            metrics.log_value((NUM_AGENT_STEPS_SAMPLED_LIFETIME, aid), n, reduce="lifetime_sum")
        for module, n in self.modules.items():
            metrics.log_value((NUM_MODULE_STEPS_SAMPLED, module), n, reduce="sum")
            metrics.log_value((NUM_MODULE_STEPS_SAMPLED_LIFETIME, module), n, reduce="lifetime_sum")
        self.__init__()


#: Set while an :class:`AgentOrderEpisode` adds an env step (per thread: env runners step their
#: episodes in one thread, but nothing here relies on that).
_ADDING_STEP = threading.local()


class AgentOrderEpisode(MultiAgentEpisode):
    """A ``MultiAgentEpisode`` whose agent sets iterate in the env's order, not the hash seed's, and whose
    ``add_env_step`` does not re-validate the agent episodes it did not change.

    The same agents as RLlib's ``set`` results, as ``dict`` key views: these are ``Set`` objects (``in``,
    ``len``, ``-``, ``&``, ``|``) that iterate in insertion order (see "Agent order" in the module
    docstring)."""

    __slots__ = ()  # RLlib's episode has slots; the same layout lets a runner re-class its episodes

    @override(MultiAgentEpisode)
    def get_agents_to_act(self) -> KeysView:
        agents = self.agent_episodes
        return dict.fromkeys(a for a in self._stepped() if not agents[a].is_done).keys()

    @override(MultiAgentEpisode)
    def get_agents_that_stepped(self) -> KeysView:
        return dict.fromkeys(self._stepped()).keys()

    def _stepped(self) -> list:
        """The agents with an observation at the last env step, in ``agent_episodes`` order: the keys of
        RLlib's ``get_observations(-1)``, read from the env-to-agent step map instead of gathering
        every observation (a tenth of a Tag sample). RLlib appends one entry per env step to every
        agent's map, ``SKIP_ENV_TS_TAG`` where the agent has no observation, so the agent stepped
        iff its map's last entry is not that tag."""
        skip, maps = self.SKIP_ENV_TS_TAG, self.env_t_to_agent_t
        stepped = []
        for aid in self.agent_episodes:
            buf = maps.get(aid)  # .get: the map is a defaultdict, indexing would add an entry
            if buf is None or buf.finalized or not len(buf.data):
                return list(self.get_observations(-1))  # not a sampling-time episode: RLlib's way
            if buf.data[-1] != skip:
                stepped.append(aid)
        return stepped

    @property
    @override(MultiAgentEpisode)
    def agent_ids(self) -> KeysView:
        return dict.fromkeys(self.agent_episodes).keys()

    @override(MultiAgentEpisode)
    def add_env_step(self, *args: Any, **kwargs: Any) -> None:
        # RLlib's add_env_step ends by validating every agent's episode, although each agent episode
        # this step changed has just validated itself (SingleAgentEpisode.add_env_step /
        # add_env_reset) and the others did not change: skip that repeat (~6% of a Tag sample).
        _ADDING_STEP.active = True
        try:
            super().add_env_step(*args, **kwargs)
        finally:
            _ADDING_STEP.active = False

    @override(MultiAgentEpisode)
    def validate(self) -> None:
        if not getattr(_ADDING_STEP, "active", False):
            super().validate()

    @override(MultiAgentEpisode)
    def cut(self, len_lookback_buffer: int = 0) -> AgentOrderEpisode:
        successor = super().cut(len_lookback_buffer=len_lookback_buffer)
        successor.__class__ = AgentOrderEpisode  # RLlib builds the successor as a plain MultiAgentEpisode
        return successor


class FreshEpisodeEnvRunner(MultiAgentEnvRunner):
    """``MultiAgentEnvRunner`` that seeds every sub-env reset afresh (see the module docstring)."""

    @override(MultiAgentEnvRunner)
    def __init__(self, config: Any, **kwargs: Any) -> None:
        # Set before the parent's __init__, which builds the envs (make_env).
        self._reset_entropy = root_entropy(config.seed)
        self._reset_role = EVALUATION_ROLE if config.in_evaluation else TRAINING_ROLE
        self._reset_generation = 0
        self._reset_origin = 0
        self._reset_counts: list[int] = []
        self._sampled = _SampledCounts()
        super().__init__(config=config, **kwargs)  # seeds torch: deterministic algorithms on
        skip_empty_tensor_fill()  # but no NaN fill of every new tensor (rllib_ff.torch_settings)
        self._reseed_connectors()

    @override(MultiAgentEnvRunner)
    def sample(self, *args: Any, **kwargs: Any) -> Any:
        try:
            return super().sample(*args, **kwargs)
        finally:
            self._sampled.flush(self.metrics)

    @override(MultiAgentEnvRunner)
    def _increase_sampled_metrics(self, num_steps: int, next_obs: Any, episode: Any) -> int:
        # RLlib logs 2 + 4 * agents values here per env step; count now, log at the end of sample().
        counts = self._sampled
        counts.env_steps += num_steps
        counts.episodes += bool(episode.is_done)
        for aid in next_obs:
            counts.agents[str(aid)] = counts.agents.get(str(aid), 0) + 1
            module = episode.module_for(aid)
            counts.modules[module] = counts.modules.get(module, 0) + 1
        return num_steps

    @override(MultiAgentEnvRunner)
    def _new_episode(self, env_index: int, episodes: list | None = None) -> None:
        super()._new_episode(env_index, episodes)
        ongoing = episodes if episodes is not None else self._ongoing_episodes
        ongoing[env_index].__class__ = AgentOrderEpisode  # same state, ordered agent sets

    def _reseed_connectors(self) -> None:
        """Restart every random env-to-module piece's stream for this runner and generation."""
        pipeline = getattr(self, "_env_to_module", None)
        seed = connector_seed(
            entropy=self._reset_entropy,
            role=self._reset_role,
            worker_index=self.worker_index or 0,
            generation=self._reset_generation,
            origin=self._reset_origin,
        )
        for piece in getattr(pipeline, "connectors", ()):
            if callable(getattr(piece, "reseed", None)):
                piece.reseed(seed)

    @override(MultiAgentEnvRunner)
    def make_env(self) -> None:
        super().make_env()
        if getattr(self.env.envs[0].unwrapped, "fresh_observations", False) and hasattr(self.env, "copy"):
            self.env.copy = False  # the env's observations are new at every step: no defensive copy
        if len(self._reset_counts) != self.num_envs:
            self._reset_counts = [0] * self.num_envs
        envs = self.env.envs
        for i in range(len(envs)):
            envs[i] = _SeedEveryReset(envs[i], functools.partial(self._next_reset_seed, i))

    def _next_reset_seed(self, env_index: int) -> int:
        seed = reset_seed(
            entropy=self._reset_entropy,
            role=self._reset_role,
            worker_index=self.worker_index or 0,
            env_index=env_index,
            generation=self._reset_generation,
            origin=self._reset_origin,
            reset_index=self._reset_counts[env_index],
        )
        self._reset_counts[env_index] += 1
        return seed

    def start_reset_generation(self, *, generation: int, origin: int = 0) -> None:
        """Draw the following resets from ``(generation, origin)``, every counter back at 0."""
        self._reset_generation, self._reset_origin = int(generation), int(origin)
        self._reset_counts = [0] * self.num_envs
        self._reseed_connectors()

    @property
    def reset_generation(self) -> int:
        return self._reset_generation

    @override(MultiAgentEnvRunner)
    def get_state(
        self,
        components: str | Collection[str] | None = None,
        *,
        not_components: str | Collection[str] | None = None,
        **kwargs: Any,
    ) -> dict[str, Any]:
        state = super().get_state(components, not_components=not_components, **kwargs)
        if self._check_component(RESET_SEEDS_STATE, components, not_components):
            state[RESET_SEEDS_STATE] = {
                GENERATION: self._reset_generation,
                ORIGIN: self._reset_origin,
                RESET_COUNTS: list(self._reset_counts),
            }
        return state

    @override(MultiAgentEnvRunner)
    def set_state(self, state: dict[str, Any]) -> None:
        super().set_state(state)
        saved = state.get(RESET_SEEDS_STATE)
        if saved is not None:
            # A restored state: a new generation, so the saved run's episodes are not replayed.
            self.start_reset_generation(generation=int(saved[GENERATION]) + 1, origin=int(saved[ORIGIN]))


def sync_reset_seeds(algorithm: Any) -> None:
    """After a restore: every runner of ``algorithm`` takes the local runner's reset generation.

    ``origin`` becomes the restored lifetime env-step count, so restores of different
    checkpoints of one run draw different episodes. A no-op without a local
    :class:`FreshEpisodeEnvRunner`.
    """
    local = getattr(algorithm, "env_runner", None)
    if not isinstance(local, FreshEpisodeEnvRunner):
        return
    generation = local.reset_generation
    origin = int(algorithm.metrics.peek((ENV_RUNNER_RESULTS, NUM_ENV_STEPS_SAMPLED_LIFETIME), default=0))

    def start(runner: Any) -> None:
        if isinstance(runner, FreshEpisodeEnvRunner):
            runner.start_reset_generation(generation=generation, origin=origin)

    algorithm.env_runner_group.foreach_env_runner(start, local_env_runner=True)


__all__ = [
    "RESET_SEEDS_STATE",
    "FreshEpisodeEnvRunner",
    "connector_seed",
    "reset_seed",
    "root_entropy",
    "sync_reset_seeds",
]
