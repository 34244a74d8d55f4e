"""
``QMIXConfig().environment(env_id).env_runners(...).training(...)``, then ``config.build_algo()``,
``algo.train()``, ``algo.evaluate()``, for any env that follows the env contract of
:mod:`rllib_ff.contract` (``env_id`` registered with ``ray.tune.register_env``, or the env class;
``import rllib_ff`` registers the benchmark's envs).

One shared agent RLModule (``AGENT_MODULE``: MLP or attention backbone with a GRU) acts for
every agent; the mixer (``MIXER_MODULE``) is a learner-only module. Each ``training_step``:

1. samples whole episodes on the env runner(s) with epsilon-greedy exploration, converts each
   finished ``MultiAgentEpisode`` once into time-aligned joint arrays *on the runner* and ships
   only numpy arrays back;
2. adds them to the episode replay (capacity in episodes);
3. once the replay holds ``train_batch_size`` episodes, runs ``num_updates_per_iteration``
   (default 8, the reference's ``training_iters``) updates on batches of ``train_batch_size``
   episodes (rewards z-scored over the batch when ``reward_standardization``, double-Q 1-step TD,
   the time limit terminal unless ``bootstrap_truncation``, RMSprop, gradient clipping), then
   calls the learner's ``after_gradient_based_update``, which copies the target networks every
   ``target_network_update_freq`` episodes;
4. broadcasts the new weights and the scheduled epsilon.

The knobs, their defaults and checks: :mod:`rllib_ff.qmix.config` (RLlib's DQN names where one
exists; ``train_batch_size``, ``target_network_update_freq`` and the replay capacity count whole
episodes). Evaluation (:meth:`QMIX.evaluate`) plays whole greedy episodes on the learner's agent
module with :func:`rllib_ff.rollout.run_episodes`; ``evaluate(domain=...)`` sets the env-config key
``"domain"``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from ray.rllib.algorithms.algorithm import Algorithm
from ray.rllib.algorithms.algorithm_config import AlgorithmConfig
from ray.rllib.core import COMPONENT_ENV_RUNNER
from ray.rllib.utils.annotations import override
from ray.rllib.utils.metrics import (
    ENV_RUNNER_RESULTS,
    ENV_RUNNER_SAMPLING_TIMER,
    EPISODE_RETURN_MEAN,
    LEARNER_RESULTS,
    LEARNER_UPDATE_TIMER,
    NUM_ENV_STEPS_SAMPLED_LIFETIME,
    NUM_EPISODES,
    NUM_EPISODES_LIFETIME,
    SYNCH_WORKER_WEIGHTS_TIMER,
    TIMERS,
)

from rllib_ff.contract import DOMAIN_KEY, make_env
from rllib_ff.env_runner import sync_reset_seeds
from rllib_ff.qmix.config import BACKBONE_MIXERS, MIXER_ACTIVATIONS, QMIXBaseConfig, policy_mapping_fn
from rllib_ff.qmix.constants import (
    AGENT_MODULE,
    EPSILON,
    LEARNER_TIME_S,
    LEARNER_UPDATE_TIMES_S,
    NUM_GRADIENT_UPDATES_LIFETIME,
    NUM_TARGET_UPDATES,
    REPLAY_EPISODES,
    REPLAY_SAMPLE_TIME_S,
    SAMPLE_WAIT_TIME_S,
    TEAM_RETURN_MEAN,
    TEAM_RETURN_STD,
    WEIGHT_SYNC_TIME_S,
)
from rllib_ff.qmix.episodes import episode_to_arrays, team_return
from rllib_ff.qmix.replay import EpisodeReplayBuffer
from rllib_ff.rollout import EVAL_SEED_OFFSET, RecurrentModulePolicy, evaluation_seed, run_episodes

QMIX_STATE = "qmix"
TEAM_RETURNS = "team_returns"
SAMPLE_TAG = "qmix_sample"
RESTORE_SYNC_TIMEOUT_S = 60.0


def piecewise_linear(schedule: Sequence[Sequence[float]], t: float) -> float:
    """Value of a ``[[t0, v0], [t1, v1], ...]`` schedule at ``t`` (held constant outside)."""
    ts, vs = zip(*schedule)
    return float(np.interp(t, ts, vs))


class QMIXConfig(QMIXBaseConfig):
    """Configuration of :class:`QMIX` (knobs and defaults: :class:`rllib_ff.qmix.config.QMIXBaseConfig`,
    the reference code's)."""

    def __init__(self, algo_class: type | None = None) -> None:
        super().__init__(algo_class=algo_class or QMIX)


def _sample_arrays(runner: Any, *, num_episodes: int, explore: bool, epsilon: float, agent_ids: Sequence[str]):
    """Runs on an env runner: sample whole episodes, convert each once, return numpy only."""
    runner.module[AGENT_MODULE].epsilon = epsilon
    episodes = runner.sample(num_episodes=num_episodes, explore=explore)
    arrays = [episode_to_arrays(ep, agent_ids=agent_ids) for ep in episodes if ep.is_done]
    return arrays, runner.get_metrics()


class QMIX(Algorithm):
    """QMIX over a dynamic agent set (see the module docstring)."""

    @classmethod
    @override(Algorithm)
    def get_default_config(cls) -> QMIXConfig:
        return QMIXConfig()

    @override(Algorithm)
    def setup(self, config: AlgorithmConfig) -> None:
        super().setup(config)
        cfg: QMIXConfig = self.config
        self.env_info = cfg.env_info()
        self.replay = EpisodeReplayBuffer(cfg.replay_buffer_config["capacity"], seed=cfg.seed)
        self._sample_in_flight = False

    @override(Algorithm)
    def _create_local_replay_buffer_if_necessary(self, config: Any) -> None:
        # Our replay of whole joint episodes lives in setup(); RLlib's would fail on our config.
        return None

    # ------------------------------------------------------------------ training
    def _on_learners(self, fn: Any) -> list[Any]:
        """Run ``fn(learner)`` on every learner; return the values (raise on failure)."""
        return [r.get() for r in self.learner_group.foreach_learner(fn)]

    def current_epsilon(self) -> float:
        t = self.metrics.peek((ENV_RUNNER_RESULTS, NUM_ENV_STEPS_SAMPLED_LIFETIME), default=0)
        return piecewise_linear(self.config.epsilon, t)

    def _sample(self, *, explore: bool = True) -> list[dict[str, np.ndarray]]:
        """Episodes (as joint arrays) from the env runner(s); see ``overlap_sampling``."""
        cfg: QMIXConfig = self.config
        kwargs = dict(
            num_episodes=cfg.episodes_per_sample,
            explore=explore,
            epsilon=self.current_epsilon(),
            agent_ids=self.env_info.agent_ids,
        )
        group = self.env_runner_group
        if group.num_remote_env_runners() == 0:
            results = [_sample_arrays(self.env_runner, **kwargs)]
        elif not cfg.overlap_sampling:
            results = group.foreach_env_runner(lambda r: _sample_arrays(r, **kwargs), local_env_runner=False)
        else:
            # Remote runners sample the next episodes while the learner updates on these ones
            # (their weights are then one update behind): the two cores stay busy.
            if not self._sample_in_flight:
                group.foreach_env_runner_async(lambda r: _sample_arrays(r, **kwargs), tag=SAMPLE_TAG)
            results = [r for _, r in group.fetch_ready_async_reqs(tags=SAMPLE_TAG, timeout_seconds=None)]
            group.foreach_env_runner_async(lambda r: _sample_arrays(r, **kwargs), tag=SAMPLE_TAG)
            self._sample_in_flight = True
        arrays = [a for res, _ in results for a in res]
        self.metrics.aggregate([m for _, m in results], key=ENV_RUNNER_RESULTS)
        return arrays

    @override(Algorithm)
    def training_step(self) -> None:
        cfg: QMIXConfig = self.config
        with (
            self.metrics.log_time((TIMERS, ENV_RUNNER_SAMPLING_TIMER)),
            self.metrics.log_time((TIMERS, SAMPLE_WAIT_TIME_S), reduce="lifetime_sum"),
        ):
            arrays = self._sample()
        self.replay.add(arrays)
        for ep in arrays:
            self.metrics.log_value(TEAM_RETURN_MEAN, team_return(ep), window=100)
        self.metrics.log_value(EPSILON, self.current_epsilon(), window=1)
        self.metrics.log_value(REPLAY_EPISODES, len(self.replay), window=1)
        if len(self.replay) < cfg.train_batch_size:
            return
        timesteps = {
            NUM_EPISODES_LIFETIME: self.replay.num_episodes_added,
            NUM_ENV_STEPS_SAMPLED_LIFETIME: self.metrics.peek(
                (ENV_RUNNER_RESULTS, NUM_ENV_STEPS_SAMPLED_LIFETIME), default=0
            ),
        }
        with (
            self.metrics.log_time((TIMERS, LEARNER_UPDATE_TIMER)),
            self.metrics.log_time((TIMERS, LEARNER_TIME_S), reduce="lifetime_sum"),
        ):
            for _ in range(cfg.num_updates_per_iteration):
                with self.metrics.log_time((TIMERS, REPLAY_SAMPLE_TIME_S), reduce="lifetime_sum"):
                    batch = self.replay.sample(cfg.train_batch_size)
                with self.metrics.log_time((TIMERS, LEARNER_UPDATE_TIMES_S), reduce="item_series"):
                    results = self._on_learners(lambda learner, b=batch: learner.update_from_arrays(b))
                self.metrics.log_value(NUM_GRADIENT_UPDATES_LIFETIME, 1, reduce="lifetime_sum")
                self.metrics.aggregate(results, key=LEARNER_RESULTS)
            # RLlib's hook after the step's updates: the learner copies its targets when due.
            (num_target_updates,) = self._on_learners(
                lambda learner: learner.after_gradient_based_update(timesteps=timesteps) or learner.num_target_updates
            )
        self.metrics.log_value(NUM_TARGET_UPDATES, num_target_updates, window=1)
        with (
            self.metrics.log_time((TIMERS, SYNCH_WORKER_WEIGHTS_TIMER)),
            self.metrics.log_time((TIMERS, WEIGHT_SYNC_TIME_S), reduce="lifetime_sum"),
        ):
            self.env_runner_group.sync_weights(
                from_worker_or_learner_group=self.learner_group, policies=[AGENT_MODULE], inference_only=True
            )

    # ------------------------------------------------------------------ evaluation
    def evaluation_env_factory(self, *, domain: Any = None):
        """A factory of evaluation envs: the evaluation config's env and ``env_config`` (see the module
        docstring), with ``env_config["domain"] = domain`` when given."""
        cfg = self.config.get_evaluation_config_object()
        env_config = dict(cfg.env_config or {})
        if domain is not None:
            env_config[DOMAIN_KEY] = domain
        return lambda: make_env(cfg.env, env_config, where="QMIXConfig.env")

    @classmethod
    @override(Algorithm)
    def _should_create_evaluation_env_runners(cls, eval_config: Any) -> bool:
        # evaluate() plays on the learner's module; RLlib's evaluation runners would never be used.
        return False

    @override(Algorithm)
    def evaluate(
        self, parallel_train_future: Any = None, *, domain: Any = None, seed: int | None = None
    ) -> dict[str, Any]:
        """Greedy team returns over ``evaluation_duration`` episodes with fixed seeds.

        Returns RLlib's layout, ``{"env_runners": stats}`` (``algo.train()`` with
        ``evaluation_interval`` puts it under ``result["evaluation"]``, as RLlib's own algorithms do);
        ``stats``: ``team_return_mean`` / ``team_return_std`` / ``team_returns`` (per episode),
        ``episode_return_mean`` (here equal to ``team_return_mean``: the team return, not RLlib's
        training-side sum over agents, see :mod:`rllib_ff.metrics`) and ``num_episodes``.

        Runs on the learner's agent module (the latest weights) with :func:`rllib_ff.rollout.run_episodes`;
        episode ``i`` is reset with ``seed + i``; ``seed`` defaults to
        :func:`rllib_ff.rollout.evaluation_seed` of the config's seed (``config.seed + EVAL_SEED_OFFSET``), which
        ``rllib_ff.evaluate`` uses too, so that both play the same episodes and never a training one.
        """
        cfg: QMIXConfig = self.config
        factory = self.evaluation_env_factory(domain=domain)
        episodes = int(cfg.evaluation_duration)
        seed = evaluation_seed(cfg.seed) if seed is None else int(seed)

        def play(learner: Any) -> list[float]:
            env = factory()
            try:
                policy = RecurrentModulePolicy(learner.module[AGENT_MODULE])
                transform = cfg.evaluation_obs_transform(env)
                return run_episodes(policy, env, episodes=episodes, seed=seed, obs_transform=transform)
            finally:
                if hasattr(env, "close"):
                    env.close()

        (returns,) = self._on_learners(play)
        stats = {
            TEAM_RETURN_MEAN: float(np.mean(returns)),
            TEAM_RETURN_STD: float(np.std(returns)),
            EPISODE_RETURN_MEAN: float(np.mean(returns)),
            NUM_EPISODES: len(returns),
            TEAM_RETURNS: returns,
        }
        return {ENV_RUNNER_RESULTS: stats}

    # ------------------------------------------------------------------ checkpoints
    @override(Algorithm)
    def restore_from_path(self, path: Any, *args: Any, **kwargs: Any) -> None:
        super().restore_from_path(path, *args, **kwargs)
        # RLlib checkpoints only the local runner: move every runner on to the restored reset
        # generation, so that the restored run does not replay the saved run's episodes.
        sync_reset_seeds(self)
        # RLlib's own sync after a restore does not wait and can be dropped while setup()'s sync
        # is in flight: push the restored weights to the runners and wait for it.
        self.env_runner_group.sync_weights(
            from_worker_or_learner_group=self.learner_group,
            policies=[AGENT_MODULE],
            inference_only=True,
            timeout_seconds=RESTORE_SYNC_TIMEOUT_S,
        )

    @override(Algorithm)
    def get_state(self, *args: Any, **kwargs: Any) -> dict[str, Any]:
        state = super().get_state(*args, **kwargs)
        ((last, count),) = self._on_learners(
            lambda learner: (learner.episodes_at_last_target_update, learner.num_target_updates)
        )
        own = {
            "episodes_at_last_target_update": last,
            "num_target_updates": count,
            # The target-update clock counts episodes added to the replay: keep it across restores.
            "num_episodes_added": self.replay.num_episodes_added,
            "num_env_steps_added": self.replay.num_env_steps_added,
        }
        if self.config.store_buffer_in_checkpoints:
            own["replay"] = self.replay.get_state()
        state[QMIX_STATE] = own
        return state

    @override(Algorithm)
    def set_state(self, state: dict[str, Any]) -> None:
        super().set_state(state)
        if COMPONENT_ENV_RUNNER in state:
            sync_reset_seeds(self)
        own = state.get(QMIX_STATE)
        if own:
            if "replay" in own:
                self.replay.set_state(own["replay"])
            else:
                self.replay.num_episodes_added = own.get("num_episodes_added", own["episodes_at_last_target_update"])
                self.replay.num_env_steps_added = own.get("num_env_steps_added", 0)
            last, count = own["episodes_at_last_target_update"], own["num_target_updates"]

            def set_clock(learner: Any) -> None:
                learner.episodes_at_last_target_update, learner.num_target_updates = last, count

            self._on_learners(set_clock)


# BACKBONE_MIXERS, MIXER_ACTIVATIONS and policy_mapping_fn are re-exported: checkpoints made before
# the config moved to config.py pickle the mapping function by its old home, this module.
__all__ = [
    "BACKBONE_MIXERS",
    "EVAL_SEED_OFFSET",
    "MIXER_ACTIVATIONS",
    "QMIX",
    "QMIXConfig",
    "piecewise_linear",
    "policy_mapping_fn",
]
