"""One method's training throughput, end to end and sampling-only, with its learner's update
times, where the time goes and the memory held: :func:`bench_method` (printed by
``scripts/bench_train.py``).

What is measured (all in ONE run, one method after the other, each on a fresh algorithm)
-------------------------------------------------------------------------------------
For every method (default: all four QMIX / FF rows) the config is exactly
``rllib_ff.experiment.build_config(env, method, seed=0, overrides=...)`` (``--env``, default
``spread``; ``--set key=value`` overrides, values parsed as YAML scalars, e.g.
``--set num_updates_per_iteration=8 lr=1e-3``): the project defaults of that env (one remote env
runner; Spread 8 envs, Tag 32; batches of 32 episodes; ``num_updates_per_iteration`` updates per
iteration, as configured), on ``ray.init(num_cpus=2, include_dashboard=False)``.

- **end-to-end** (sampling plus learning): the algorithm is built (build time is excluded), then
  warmed up with ``--warmup-iters`` ``algo.train()`` calls, continued until the replay holds at
  least ``train_batch_size`` episodes and the learner has made its first update, so every call of
  the measured window samples AND updates. The window is a run of ``algo.train()`` calls lasting
  ``--seconds`` (summed wall time of the calls only); the rate is the increase of
  ``num_env_steps_sampled_lifetime`` over the window divided by that time. The learner updates in
  the window are QMIX's ``NUM_GRADIENT_UPDATES_LIFETIME`` metric's increase, printed with the
  ``num_updates`` of ``result["learners"]``.
- **learner**: every update of the window is timed on the driver by QMIX itself (the learner call
  of each update, ``result["timers"][LEARNER_UPDATE_TIMES_S]``, one list per iteration); printed:
  the median ms per update, updates per env step, and the learner-bound ceiling they imply,
  ``1 / (median update s * updates per env step)``: the rate if the learner never waited for the
  sampler.
- **sampling-only**: right after, the same algorithm's env runner (same QMIX agent module, same
  weights and epsilon, no learning) runs ``runner.sample(num_episodes=<episodes per iteration>)``,
  then QMIX's conversion of the done episodes and ``get_metrics()`` (results dropped; as the
  training loop does, so that metrics do not pile up on the runner), each timed on the runner,
  through ``foreach_env_runner`` for ``--seconds``; rate = env steps of the returned episodes /
  driver wall time of the calls less the conversion's time (the rate inside ``sample`` alone is
  printed too).
- **ratio** end-to-end / sampling-only, and the **fraction** of ``min(sampling-only, learner
  ceiling)`` reached end-to-end (1.0: the loop overlaps perfectly and runs at the slower side's
  pace); the target per (env, backbone) where one is set (:data:`TARGETS`).
- **where the time goes** per iteration of the window (mean ms), read from the algorithm's
  results (nothing of the algorithm is wrapped or patched). On the driver, QMIX's own lifetime
  totals (``rllib_ff.qmix.constants``: ``SAMPLE_WAIT_TIME_S`` etc., increase over the window):
  sampling (fetching the runner's result; with ``overlap_sampling`` mostly a wait), replay batch,
  learner (updates and target copies), weight sync; runner state sync (RLlib's
  ``SYNCH_ENV_CONNECTOR_STATES_TIMER``; QMIX turns RLlib's automatic sync off, so about 0) and the
  rest of ``algo.train()``. On the env runner: RLlib's ``sample()`` (its ``SAMPLE_TIMER``, timed on
  the runner) exactly; QMIX's episode-to-arrays conversion and ``get_metrics()`` are not timed by
  the library, so they are timed in the sampling-only phase (per env step, on the runner) and
  scaled to the window's env steps (marked "est."). RLlib's timers are EMAs (coefficient 0.01); to
  read exact window totals, this script creates ``SAMPLE_TIMER``, the ``EntityDropout`` connector
  timer and ``SYNCH_ENV_CONNECTOR_STATES_TIMER`` before the first iteration as lifetime sums
  (``MetricsLogger.log_value(key, 0.0, reduce="lifetime_sum")``, public API; RLlib's ``log_time``
  then adds to them). From these: the rate a perfectly overlapped loop could reach (iteration =
  max(driver work without waits, runner work)), an estimate, not a measurement.
  ``result["timers"]`` of the last window iteration is printed beside them (RLlib's EMAs, first
  calls weigh most).
- **memory**: the driver's peak RSS (``resource.getrusage(RUSAGE_SELF).ru_maxrss``; the driver
  holds the local learner and the replay; a process-lifetime peak, so a later method's figure
  includes the earlier ones) and the env runner actor's own peak RSS (asked for through
  ``foreach_env_runner``), in MiB, plus their total; and the replay's size now
  (``EpisodeReplayBuffer.nbytes``) and extrapolated to its capacity. ``--full-replay`` then fills
  the replay to its capacity with copies of its episodes (real shapes, separate arrays) and prints
  the driver's peak RSS after that: the driver + runner peak a long run reaches.

- **machine probe**: the same fixed work (:func:`machine_probe`: a packed-GRU forward and
  backward, the learner's unroll, on synthetic sequences of a Spread learner batch's shape) timed
  on the driver right before each method's algorithm is built and a few seconds after it is
  stopped (no env runner working then). A shared 2-core machine's speed drifts (one Spread
  update has been seen to take 92 ms, then 158 ms two minutes later): the probe, printed per
  method, as a column of the table and as the run's range, says how fast the machine was around
  each figure (larger = slower). It does not catch every drift within a window.

- **FlickerFusion's overhead**: for ``ff_*`` methods, the extra wall time per env step against
  the backbone (``qmix_*``), end-to-end and sampling-only, and the time spent inside the
  ``EntityDropout`` piece on the runner as a share of the runner's ``sample`` time (RLlib's own
  per-piece connector timer, at every env step; not the untimed final pass over done episodes;
  measured directly, so it does not depend on run-to-run noise). ``--repeats N`` runs the methods ``N`` times
  in rotation and reports medians (and each repeat's overhead): single windows vary by a few %.
  FlickerFusion trains on its own reset compositions (the reference code's weights, more agents
  per episode than the uniform draw of the other methods), and the learner's work grows with the
  agent-steps it unrolls, so the overhead is also printed per agent step; ``--compositions
  flicker_fusion`` (or ``uniform``) gives every method's training envs the same weights instead,
  which measures what FlickerFusion itself adds on the same episodes.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from rllib_ff.perf.probe import PROBE_SETTLE_S, machine_probe, peak_rss_mib, runner_peak_rss_mib, torch_threads
from rllib_ff.perf.totals import (
    PHASES,
    R_CONVERT,
    R_METRICS,
    R_SAMPLE,
    RUNNER_PHASES,
    SAMPLING,
    STATE_SYNC,
    driver_sum_timers,
    result_num_updates,
    runner_sum_timers,
    totals,
    update_times_s,
)

#: Seed of every benchmarked config.
SEED = 0
#: ``--compositions`` default: every method's training envs keep the method's own reset weights.
OWN_COMPOSITIONS = "own"


@dataclass
class SampleOnly:
    """One sampling-only call on the runner: env steps, and seconds in each piece of the runner's work."""

    steps: int
    sample_s: float
    convert_s: float
    metrics_s: float


def runner_sample_only(runner: Any, num_episodes: int, agent_ids: Sequence[str]) -> SampleOnly:
    """``runner.sample`` (no learning), then QMIX's conversion of the done episodes and ``get_metrics()``
    (its result dropped), each timed: the runner's work of one training iteration, piece by piece.

    ``get_metrics()`` also keeps the runner's metrics from piling up (~3 MiB of RSS per 800-step
    call measured here without it), which would inflate its peak RSS.
    """
    import time as _time

    from rllib_ff.qmix.episodes import episode_to_arrays

    t0 = _time.perf_counter()
    episodes = runner.sample(num_episodes=num_episodes)
    t1 = _time.perf_counter()
    for ep in episodes:
        if ep.is_done:
            episode_to_arrays(ep, agent_ids=agent_ids)
    t2 = _time.perf_counter()
    runner.get_metrics()
    t3 = _time.perf_counter()
    return SampleOnly(sum(ep.env_steps() for ep in episodes), t1 - t0, t2 - t1, t3 - t2)


@dataclass
class Result:
    method: str
    baseline: str | None
    env: str = "spread"
    backbone: str = "mlp"
    episodes_per_sample: int = 0
    update_ms: list[float] = field(default_factory=list)
    full_replay_driver_rss_mib: float = 0.0
    threads: tuple[int, int] = (0, 0)  # torch threads: driver (learner), env runner
    overlap: Any = None
    build_s: float = 0.0
    warmup_iters: int = 0
    warmup_s: float = 0.0
    replay_at_start: int = 0
    train_batch_size: int = 0
    iters: int = 0
    steps: int = 0
    agent_steps: int = 0
    wall_s: float = 0.0
    updates: int = 0
    result_updates: int = 0
    target_updates: int = 0
    phase_s: dict[str, float] = field(default_factory=dict)
    runner_s: dict[str, float] = field(default_factory=dict)
    dropout_s: float = 0.0  # in the EntityDropout piece on the runner, within the window (part of sample)
    timers: dict[str, float] = field(default_factory=dict)
    sample_steps: int = 0
    sample_wall_s: float = 0.0
    sample_inside_s: float = 0.0
    sample_calls: int = 0
    driver_rss_mib: float = 0.0
    runner_rss_mib: float = 0.0
    runner_rss_e2e_mib: float = 0.0
    replay_episodes: int = 0
    replay_mib: float = 0.0
    replay_capacity: int = 0
    probe_ms: tuple[float, float] = (0.0, 0.0)  # machine_probe() before the build, after the stop

    @property
    def probe_mean_ms(self) -> float:
        return statistics.fmean(self.probe_ms)

    @property
    def rate(self) -> float:
        return self.steps / self.wall_s if self.wall_s > 0 else 0.0

    @property
    def agents_per_step(self) -> float:
        """Agents acting per env step in the window (the learner's work grows with it)."""
        return self.agent_steps / self.steps if self.steps else 0.0

    @property
    def sample_rate(self) -> float:
        return self.sample_steps / self.sample_wall_s if self.sample_wall_s > 0 else 0.0

    @property
    def ratio(self) -> float:
        return self.rate / self.sample_rate if self.sample_rate > 0 else 0.0

    @property
    def update_median_ms(self) -> float:
        return statistics.median(self.update_ms) if self.update_ms else 0.0

    @property
    def updates_per_step(self) -> float:
        return self.updates / self.steps if self.steps else 0.0

    @property
    def learner_ceiling(self) -> float:
        """Env steps/s if the learner never waited: 1 / (median update s * updates per env step)."""
        per_step_s = self.update_median_ms / 1e3 * self.updates_per_step
        return 1.0 / per_step_s if per_step_s > 0 else float("inf")

    @property
    def fraction(self) -> float:
        """End-to-end rate / min(sampling-only, learner ceiling)."""
        bound = min(self.sample_rate, self.learner_ceiling)
        return self.rate / bound if bound > 0 else 0.0

    @property
    def steps_per_iter(self) -> float:
        return self.steps / max(self.iters, 1)

    @property
    def driver_ms(self) -> dict[str, float]:
        """Mean ms per iteration of each driver phase; ``other`` = the rest of ``algo.train()``."""
        n = max(self.iters, 1)
        out = {p: 1e3 * self.phase_s.get(p, 0.0) / n for p in PHASES}
        out["other"] = 1e3 * self.wall_s / n - sum(out.values())
        return out

    @property
    def runner_ms(self) -> dict[str, float]:
        n = max(self.iters, 1)
        return {p: 1e3 * self.runner_s[p] / n for p in RUNNER_PHASES if p in self.runner_s}

    @property
    def dropout_ms(self) -> float:
        return 1e3 * self.dropout_s / max(self.iters, 1)

    @property
    def driver_busy_ms(self) -> float:
        """Driver work per iteration that does not wait for the runner (learning and bookkeeping)."""
        ms = self.driver_ms
        return sum(v for k, v in ms.items() if k not in (SAMPLING, STATE_SYNC))

    @property
    def runner_busy_ms(self) -> float:
        return sum(self.runner_ms.values())

    @property
    def bound_rate(self) -> float:
        """Env steps/s if runner work and driver work overlapped perfectly (the slower one sets the pace)."""
        it_ms = max(self.driver_busy_ms, self.runner_busy_ms)
        return self.steps_per_iter / (it_ms / 1e3) if it_ms > 0 else 0.0


def on_runner(algo: Any, fn: Callable[[Any], Any]) -> Any:
    """``fn(runner)`` on the one remote env runner; its value."""
    (value,) = algo.env_runner_group.foreach_env_runner(fn, local_env_runner=False)
    return value


def fill_replay(replay: Any) -> int:
    """Fill ``replay`` to capacity with copies of its episodes (separate arrays); episodes added."""
    stored = list(replay)
    missing = replay.capacity - len(stored)
    for i in range(missing):
        replay.add([{k: v.copy() for k, v in stored[i % len(stored)].items()}])
    return max(missing, 0)


def training_config(env: str, method: str, overrides: dict[str, Any], compositions: str = OWN_COMPOSITIONS) -> Any:
    """The benchmarked config: ``build_config``'s, with ``compositions`` (unless
    :data:`OWN_COMPOSITIONS`) as every training env's ``composition_weights``."""
    from rllib_ff.experiment import build_config

    config = build_config(env, method, seed=SEED, overrides=overrides)
    if compositions != OWN_COMPOSITIONS:
        # Set explicitly, so FlickerFusion's own training weights (added at validation only when
        # unset) do not apply: every method trains on the same episode distribution.
        config.environment(env_config={**config.env_config, "composition_weights": compositions})
    return config


def bench_method(
    method: str,
    baseline: str | None,
    *,
    env: str,
    overrides: dict[str, Any],
    seconds: float,
    warmup_iters: int,
    full_replay: bool,
    log: Callable,
    compositions: str = OWN_COMPOSITIONS,
) -> Result:
    config = training_config(env, method, overrides, compositions)
    if config.num_env_runners != 1:
        raise RuntimeError(f"expected num_env_runners=1, got {config.num_env_runners}")
    episodes = int(config.episodes_per_sample)
    res = Result(
        method,
        baseline,
        env=env,
        backbone=config.backbone,
        episodes_per_sample=episodes,
        train_batch_size=int(config.train_batch_size),
    )
    res.replay_capacity = int(config.replay_buffer_config["capacity"])
    res.overlap = getattr(config, "overlap_sampling", None)
    log(
        f"config: {env} {config.env_config.get('domain')}, backbone={config.backbone}, "
        f"num_env_runners={config.num_env_runners}, {config.num_envs_per_env_runner} envs/runner, "
        f"{config.episodes_per_sample} episodes/iteration, train_batch_size={config.train_batch_size} episodes, "
        f"{config.num_updates_per_iteration} update(s)/iteration, replay capacity {res.replay_capacity} episodes, "
        f"overlap_sampling={res.overlap}, training compositions "
        f"{config.env_config.get('composition_weights', OWN_COMPOSITIONS)}"
    )
    probe_before = machine_probe()
    t0 = time.perf_counter()
    algo = config.build_algo()
    res.build_s = time.perf_counter() - t0
    try:
        driver_sum_timers(algo)
        on_runner(algo, runner_sum_timers)
        # Warm-up: the asked iterations, then until the replay is full enough and one update happened.
        max_warmup = warmup_iters + -(-res.train_batch_size // max(config.episodes_per_sample, 1)) + 3
        last: dict[str, Any] = {}
        t0 = time.perf_counter()
        while res.warmup_iters < max_warmup:
            done = res.warmup_iters >= warmup_iters
            if done and len(algo.replay) >= res.train_batch_size and totals(last).updates > 0:
                break
            last = algo.train()
            res.warmup_iters += 1
        res.warmup_s = time.perf_counter() - t0
        res.replay_at_start = len(algo.replay)
        if res.replay_at_start < res.train_batch_size or totals(last).updates == 0:
            raise RuntimeError(f"warm-up did not reach learning: replay {res.replay_at_start} episodes")
        log(
            f"build {res.build_s:.1f} s (excluded); warm-up {res.warmup_iters} iterations in {res.warmup_s:.1f} s; "
            f"replay holds {res.replay_at_start} episodes (>= train_batch_size {res.train_batch_size}) "
            "at the start of the window"
        )
        # Measured window: differences of the algorithm's lifetime totals over its train() calls.
        start = totals(last)
        result: dict[str, Any] = {}
        update_s: list[float] = []
        while res.iters == 0 or res.wall_s < seconds:
            t0 = time.perf_counter()
            result = algo.train()
            res.wall_s += time.perf_counter() - t0
            res.iters += 1
            res.result_updates += result_num_updates(result)
            update_s += update_times_s(result)
        window = totals(result).minus(start)
        res.steps, res.updates, res.target_updates = window.steps, window.updates, window.target_updates
        res.agent_steps = window.agent_steps
        res.update_ms = [1e3 * x for x in update_s]
        res.phase_s = window.phase_s
        res.timers = {k: float(v) for k, v in result.get("timers", {}).items() if isinstance(v, (int, float))}
        res.runner_s = {R_SAMPLE: window.sample_s}
        res.dropout_s = window.dropout_s
        res.runner_rss_e2e_mib = on_runner(algo, runner_peak_rss_mib)
        res.threads = (torch_threads(), on_runner(algo, torch_threads))
        # Sampling only: the same env runner, module and weights; no learning (first call not counted).
        agent_ids = list(algo.env_info.agent_ids)
        on_runner(algo, lambda r: runner_sample_only(r, episodes, agent_ids))
        convert_s = metrics_s = 0.0
        while res.sample_calls == 0 or res.sample_wall_s < seconds:
            t0 = time.perf_counter()
            call = on_runner(algo, lambda r: runner_sample_only(r, episodes, agent_ids))
            # The conversion is timed for the breakdown only: the rate stays sample() + get_metrics().
            res.sample_wall_s += time.perf_counter() - t0 - call.convert_s
            res.sample_inside_s += call.sample_s
            res.sample_steps += call.steps
            res.sample_calls += 1
            convert_s, metrics_s = convert_s + call.convert_s, metrics_s + call.metrics_s
        # The runner's work the library does not time, per env step of sampling-only, scaled to the window.
        scale = res.steps / max(res.sample_steps, 1)
        res.runner_s[R_CONVERT], res.runner_s[R_METRICS] = convert_s * scale, metrics_s * scale
        # Memory.
        res.runner_rss_mib = on_runner(algo, runner_peak_rss_mib)
        res.driver_rss_mib = peak_rss_mib()
        res.replay_episodes = len(algo.replay)
        res.replay_mib = algo.replay.nbytes / 2**20
        if full_replay:
            fill_replay(algo.replay)
            res.full_replay_driver_rss_mib = peak_rss_mib()
    finally:
        algo.stop()
    time.sleep(PROBE_SETTLE_S)
    res.probe_ms = (probe_before, machine_probe())
    return res
