"""End-to-end QMIX training throughput on MPEv2 (in-domain) against the sampler's and the learner's ceilings.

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

Usage: ``.venv/bin/python scripts/bench_train.py [--env spread] [--set KEY=VALUE ...] [--seconds 60]
[--warmup-iters 5] [--methods qmix_mlp qmix_attention] [--repeats 1] [--full-replay]
[--compositions own|uniform|flicker_fusion] [--quick]``.
Use an otherwise idle machine: the header prints the load average at the start.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

SEED = 0
NUM_CPUS = 2
#: (env, backbone) -> (target, stretch) end-to-end env steps/s on 2 CPUs at the project defaults.
TARGETS: dict[tuple[str, str], tuple[float, float]] = {
    ("spread", "mlp"): (1000.0, 1300.0),
    ("spread", "attention"): (500.0, 800.0),
    ("tag", "mlp"): (2000.0, 2500.0),
}
DEFAULT_SECONDS = 60.0
#: ``--compositions`` default: every method's training envs keep the method's own reset weights.
OWN_COMPOSITIONS = "own"
QUICK_SECONDS = 10.0

#: Benchmarked methods, one row each: (method of ``rllib_ff.configs.METHODS``, baseline method or
#: None). A FlickerFusion method is one more row, e.g. ``("ff_qmix_mlp", "qmix_mlp")``: the
#: overhead % of the variant against its baseline is then printed when both run.
METHOD_ROWS: tuple[tuple[str, str | None], ...] = (
    ("qmix_mlp", None),
    ("qmix_attention", None),
    ("ff_mlp", "qmix_mlp"),  # FlickerFusion's overhead is printed against its backbone
    ("ff_attention", "qmix_attention"),
)

# Driver-side phases of one iteration, from the algorithm's timers. With overlapped sampling,
# SAMPLING is mostly a wait for the env runner.
SAMPLING, REPLAY, LEARNER, SYNC, STATE_SYNC = "sampling", "replay batch", "learner", "weight sync", "runner state sync"
PHASES = (SAMPLING, REPLAY, LEARNER, SYNC, STATE_SYNC)
# Env-runner-side work: RLlib's sample() (its timer), episode -> arrays and get_metrics() (timed in
# the sampling-only phase, scaled to the window).
R_SAMPLE, R_CONVERT, R_METRICS = "sample", "episode->arrays", "get_metrics"
RUNNER_PHASES = (R_SAMPLE, R_CONVERT, R_METRICS)
#: Runner phases timed in the window itself (the others: sampling-only per env step, scaled).
EXACT_RUNNER_PHASES = (R_SAMPLE,)
#: FlickerFusion's connector piece, timed on the runner (part of ``sample``, not added to the busy time).
R_DROPOUT = "EntityDropout"
#: The machine probe's work: packed sequences (all ``PROBE_STEPS`` long), GRU input and hidden width
#: (a Spread in-domain learner batch: 32 episodes x ~2.6 agents, 100 steps, 32 -> 64), and passes timed.
PROBE_SEQUENCES, PROBE_STEPS, PROBE_INPUT, PROBE_HIDDEN = 83, 100, 32, 64
PROBE_RUNS = 5
#: Seconds waited after ``algo.stop()`` before the second probe: the env runner's process may still
#: be finishing its in-flight sample or exiting (seen: probes up to 2x slower right after the stop).
PROBE_SETTLE_S = 3.0


def mib_from_kib(kib: float) -> float:
    return kib / 1024.0


def machine_probe() -> float:
    """Median ms of :data:`PROBE_RUNS` forward + backward passes of the learner's packed GRU
    (``rllib_ff.modules.packed_gru``) on fixed synthetic inputs (seed 0, one torch thread, after one
    untimed pass): the same work every call, so its time tracks the machine's speed."""
    import torch

    from rllib_ff.modules.packed_gru import packed_gru
    from rllib_ff.qmix.torch.allocator import keep_freed_memory

    keep_freed_memory()  # as in the learner's process: freed blocks stay in the heap
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        gen = torch.Generator().manual_seed(0)
        with torch.random.fork_rng():
            torch.manual_seed(0)
            cell = torch.nn.GRUCell(PROBE_INPUT, PROBE_HIDDEN)
        sizes = [PROBE_SEQUENCES] * PROBE_STEPS
        x = torch.randn(sum(sizes), PROBE_INPUT, generator=gen, requires_grad=True)
        times = []
        for i in range(PROBE_RUNS + 1):
            t0 = time.perf_counter()
            packed_gru(x, sizes, cell).sum().backward()
            if i:
                times.append(1e3 * (time.perf_counter() - t0))
        return statistics.median(times)
    finally:
        torch.set_num_threads(threads)


def peak_rss_mib() -> float:
    """This process's peak RSS in MiB (``ru_maxrss`` is in KiB on Linux)."""
    return mib_from_kib(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


# ---------------------------------------------------------------------- run on the env runner
def torch_threads(runner: Any = None) -> int:
    """``torch.get_num_threads()`` in the calling process (the driver's learner, or an env runner)."""
    import torch

    return torch.get_num_threads()


def runner_peak_rss_mib(runner: Any) -> float:
    import resource as _resource

    return _resource.getrusage(_resource.RUSAGE_SELF).ru_maxrss / 1024.0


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


def dropout_timer() -> str:
    """The key of ``EntityDropout``'s connector timer (RLlib names it after the piece's class)."""
    from ray.rllib.utils.metrics.utils import to_snake_case

    from rllib_ff.connectors import EntityDropout

    return to_snake_case(EntityDropout.__name__)


def runner_sum_timers(runner: Any) -> bool:
    """On the env runner: make RLlib's ``sample()`` timer and the ``EntityDropout`` piece's connector
    timer lifetime sums (created before RLlib's first ``log_time`` on them, which then adds to them)."""
    from ray.rllib.utils.metrics import CONNECTOR_TIMERS, ENV_TO_MODULE_CONNECTOR, SAMPLE_TIMER, TIMERS

    runner.metrics.log_value(SAMPLE_TIMER, 0.0, reduce="lifetime_sum")
    key = (ENV_TO_MODULE_CONNECTOR, TIMERS, CONNECTOR_TIMERS, dropout_timer())
    runner.metrics.log_value(key, 0.0, reduce="lifetime_sum")
    return True


def driver_sum_timers(algo: Any) -> None:
    """On the driver: RLlib's runner-state-sync timer as a lifetime sum (as :func:`runner_sum_timers`)."""
    from ray.rllib.utils.metrics import SYNCH_ENV_CONNECTOR_STATES_TIMER, TIMERS

    algo.metrics.log_value((TIMERS, SYNCH_ENV_CONNECTOR_STATES_TIMER), 0.0, reduce="lifetime_sum")


# ---------------------------------------------------------------------- reading the results
@dataclass(frozen=True)
class Totals:
    """Lifetime totals read from one ``algo.train()`` result (differences of two give a window's)."""

    steps: int
    updates: int
    target_updates: int
    phase_s: dict[str, float]
    sample_s: float
    dropout_s: float
    agent_steps: int = 0

    def minus(self, earlier: Totals) -> Totals:
        return Totals(
            self.steps - earlier.steps,
            self.updates - earlier.updates,
            self.target_updates - earlier.target_updates,
            {k: v - earlier.phase_s[k] for k, v in self.phase_s.items()},
            self.sample_s - earlier.sample_s,
            self.dropout_s - earlier.dropout_s,
            self.agent_steps - earlier.agent_steps,
        )


def totals(result: dict[str, Any]) -> Totals:
    """The algorithm's lifetime totals in ``result`` (0 where not logged yet, e.g. before learning)."""
    from ray.rllib.utils.metrics import (
        CONNECTOR_TIMERS,
        ENV_RUNNER_RESULTS,
        ENV_TO_MODULE_CONNECTOR,
        NUM_AGENT_STEPS_SAMPLED_LIFETIME,
        NUM_ENV_STEPS_SAMPLED_LIFETIME,
        SAMPLE_TIMER,
        SYNCH_ENV_CONNECTOR_STATES_TIMER,
        TIMERS,
    )

    from rllib_ff.qmix.constants import (
        LEARNER_TIME_S,
        NUM_GRADIENT_UPDATES_LIFETIME,
        NUM_TARGET_UPDATES,
        REPLAY_SAMPLE_TIME_S,
        SAMPLE_WAIT_TIME_S,
        WEIGHT_SYNC_TIME_S,
    )

    timers = result.get(TIMERS, {})
    runner = result.get(ENV_RUNNER_RESULTS, {})
    dropout = runner.get(ENV_TO_MODULE_CONNECTOR, {}).get(TIMERS, {}).get(CONNECTOR_TIMERS, {})
    replay_s = float(timers.get(REPLAY_SAMPLE_TIME_S, 0.0))
    phase_s = {
        SAMPLING: float(timers.get(SAMPLE_WAIT_TIME_S, 0.0)),
        REPLAY: replay_s,
        # QMIX's learner block holds the replay batches too: the learner's own share is the rest.
        LEARNER: float(timers.get(LEARNER_TIME_S, 0.0)) - replay_s,
        SYNC: float(timers.get(WEIGHT_SYNC_TIME_S, 0.0)),
        STATE_SYNC: float(timers.get(SYNCH_ENV_CONNECTOR_STATES_TIMER, 0.0)),
    }
    return Totals(
        steps=int(runner.get(NUM_ENV_STEPS_SAMPLED_LIFETIME, 0)),
        updates=int(result.get(NUM_GRADIENT_UPDATES_LIFETIME, 0)),
        target_updates=int(result.get(NUM_TARGET_UPDATES, 0)),
        phase_s=phase_s,
        sample_s=float(runner.get(SAMPLE_TIMER, 0.0)),
        dropout_s=float(dropout.get(dropout_timer(), 0.0)),
        agent_steps=agent_step_total(runner.get(NUM_AGENT_STEPS_SAMPLED_LIFETIME, 0)),
    )


def agent_step_total(value: Any) -> int:
    """RLlib's ``num_agent_steps_sampled_lifetime``: a per-agent dict on the new API stack (summed), or a number."""
    if isinstance(value, dict):
        return int(sum(float(v) for v in value.values()))
    return int(value or 0)


def update_times_s(result: dict[str, Any]) -> list[float]:
    """Seconds of each gradient update of the iteration whose ``result`` this is."""
    from ray.rllib.utils.metrics import TIMERS

    from rllib_ff.qmix.constants import LEARNER_UPDATE_TIMES_S

    times = result.get(TIMERS, {}).get(LEARNER_UPDATE_TIMES_S, [])
    return [float(t) for t in times] if isinstance(times, list) else []


# ---------------------------------------------------------------------- one method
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


def result_num_updates(result: dict[str, Any]) -> int:
    from rllib_ff.qmix.constants import NUM_UPDATES

    value = result.get("learners", {}).get("__all_modules__", {}).get(NUM_UPDATES, 0)
    try:
        return int(value)
    except (TypeError, ValueError):
        return 0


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
    report_method(res, log)
    return res


# ---------------------------------------------------------------------- output
def verdict(ok: bool) -> str:
    return "MET" if ok else "NOT MET"


def fmt_ms(parts: dict[str, float]) -> str:
    return " + ".join(f"{k} {v:.0f}" for k, v in parts.items())


def report_method(r: Result, log: Callable) -> None:
    m = r.method
    log(
        f"end-to-end {m}: {r.rate:,.0f} env steps/s ({r.steps:,} env steps in {r.wall_s:.1f} s of algo.train(), "
        f"{r.iters} iterations, {r.updates} learner updates in the window "
        f"[result num_updates: {r.result_updates}], {r.target_updates} target copies)"
    )
    inside = r.sample_steps / max(r.sample_inside_s, 1e-9)
    log(
        f"sampling-only {m}: {r.sample_rate:,.0f} env steps/s ({r.sample_steps:,} env steps in "
        f"{r.sample_wall_s:.1f} s, {r.sample_calls} x runner.sample(num_episodes={r.episodes_per_sample}); "
        f"{inside:,.0f} env steps/s inside the runner)"
    )
    log(
        f"learner {m}: median update {r.update_median_ms:.1f} ms ({len(r.update_ms)} updates), "
        f"{1e3 * r.updates_per_step:.2f} updates per 1000 env steps -> learner-bound ceiling "
        f"{r.learner_ceiling:,.0f} env steps/s"
    )
    log(f"ratio end-to-end / sampling-only {m}: {r.ratio:.2f}")
    log(f"fraction of min(sampling-only, learner ceiling) reached {m}: {r.fraction:.2f}")
    total = 1e3 * r.wall_s / max(r.iters, 1)
    log(f"per iteration {m} ({r.steps_per_iter:.0f} env steps), mean ms over the window:")
    log(f"  driver (algo.train()) {total:.0f} = {fmt_ms(r.driver_ms)}")
    runner_ms = {k if k in EXACT_RUNNER_PHASES else f"{k} (est.)": v for k, v in r.runner_ms.items()}
    log(f"  env runner busy {r.runner_busy_ms:.0f} = {fmt_ms(runner_ms)}; idle {total - r.runner_busy_ms:.0f}")
    if r.dropout_s > 0:
        sample_ms = r.runner_ms.get(R_SAMPLE, 0.0)
        log(
            f"  of the runner's sample: {R_DROPOUT} (FlickerFusion) {r.dropout_ms:.1f} ms "
            f"= {100 * r.dropout_ms / max(sample_ms, 1e-9):.1f}% of sample"
        )
    log(
        f"  driver work without waits {r.driver_busy_ms:.0f}; with perfect overlap at best "
        f"~{r.bound_rate:,.0f} env steps/s (estimate: steps / max(driver work, runner work))"
    )
    keys = ("training_iteration", "env_runner_sampling_timer", "learner_update_timer", "synch_weights")
    keys += ("synch_env_connectors",)
    timers = ", ".join(f"{k} {1e3 * r.timers[k]:.0f}" for k in keys if k in r.timers)
    log(f"  result['timers'] (RLlib EMAs, first calls weigh most), ms: {timers}")
    log(
        f"memory {m}: driver peak RSS {r.driver_rss_mib:,.0f} MiB, env runner peak RSS {r.runner_rss_mib:,.0f} MiB, "
        f"total {r.driver_rss_mib + r.runner_rss_mib:,.0f} MiB"
    )
    log(f"  env runner peak RSS after the end-to-end window (before sampling-only): {r.runner_rss_e2e_mib:,.0f} MiB")
    log(f"threads {m}: torch.get_num_threads() driver (learner) {r.threads[0]}, env runner {r.threads[1]}")
    log(
        f"machine probe {m}: {r.probe_ms[0]:.1f} ms before the build, {r.probe_ms[1]:.1f} ms after the stop "
        "(the same fixed work each time; larger = slower machine)"
    )
    full = r.replay_mib / max(r.replay_episodes, 1) * r.replay_capacity
    if r.full_replay_driver_rss_mib:
        log(
            f"memory {m} with a full replay ({r.replay_capacity} episodes): driver peak RSS "
            f"{r.full_replay_driver_rss_mib:,.0f} MiB, env runner peak RSS {r.runner_rss_mib:,.0f} MiB, "
            f"total {r.full_replay_driver_rss_mib + r.runner_rss_mib:,.0f} MiB"
        )
    log(
        f"  replay {r.replay_episodes} episodes = {r.replay_mib:.1f} MiB (~{full:,.0f} MiB at capacity "
        f"{r.replay_capacity}); the driver's peak is process-lifetime (includes earlier methods)"
    )


def overhead_pct(base_rate: float, rate: float) -> float:
    """Extra wall time per env step of ``rate`` over ``base_rate``, in %."""
    return 100.0 * (base_rate / rate - 1.0) if rate > 0 else float("inf")


def median_result(results: Sequence[Result]) -> Result:
    """The repeat with the median end-to-end rate (one method's repeats)."""
    ordered = sorted(results, key=lambda r: r.rate)
    return ordered[(len(ordered) - 1) // 2]


def report_summary(results: Sequence[Result], log: Callable) -> None:
    """One row per method (the median over repeats), FF overheads, targets."""
    by_method: dict[str, list[Result]] = {}
    for r in results:
        by_method.setdefault(r.method, []).append(r)
    repeats = max(len(v) for v in by_method.values())
    log("")
    if repeats > 1:
        log(f"medians over {repeats} repeats (methods run in rotation, each on a fresh algorithm):")
    log(
        f"{'method':<18}{'end-to-end':>12}{'sampling-only':>15}{'update ms':>11}{'upd/1k steps':>14}"
        f"{'learner ceiling':>17}{'fraction':>10}{'updates':>9}{'peak RSS MiB':>14}{'agents/step':>13}"
        f"{'probe ms':>10}"
    )
    rows = {}
    for method, rs in by_method.items():
        rate, sample_rate = statistics.median([r.rate for r in rs]), statistics.median([r.sample_rate for r in rs])
        upd = statistics.median([r.update_median_ms for r in rs])
        per_k = statistics.median([1e3 * r.updates_per_step for r in rs])
        ceiling = statistics.median([r.learner_ceiling for r in rs])
        fraction = statistics.median([r.fraction for r in rs])
        rep = median_result(rs)
        agents = statistics.median([r.agents_per_step for r in rs])
        probe = statistics.median([r.probe_mean_ms for r in rs])
        rows[method] = (rate, sample_rate, rs, agents)
        rss = f"{rep.driver_rss_mib + rep.runner_rss_mib:,.0f}"
        log(
            f"{method:<18}{rate:>12,.0f}{sample_rate:>15,.0f}{upd:>11.1f}{per_k:>14.2f}{ceiling:>17,.0f}"
            f"{fraction:>10.2f}{rep.updates:>9}{rss:>14}{agents:>13.3f}{probe:>10.1f}"
        )
    probes = [x for r in results for x in r.probe_ms]
    log(
        f"machine probe over the run: {min(probes):.1f} to {max(probes):.1f} ms "
        f"(median {statistics.median(probes):.1f}; the same fixed work before and after every method; "
        "larger = slower machine)"
    )
    for method, (rate, sample_rate, rs, agents) in rows.items():
        base = rows.get(rs[0].baseline or "")
        if base is None:
            continue
        line = (
            f"overhead {method} vs {rs[0].baseline} (wall time per env step): "
            f"{overhead_pct(base[0], rate):+.1f}% end-to-end, {overhead_pct(base[1], sample_rate):+.1f}% sampling-only"
        )
        if repeats > 1:
            per = [overhead_pct(b.rate, r.rate) for b, r in zip(base[2], rs)]
            line += " (per repeat, end-to-end: " + ", ".join(f"{x:+.1f}%" for x in per) + ")"
        log(line)
        # The learner's work grows with the agents per env step, and FlickerFusion trains on its own
        # reset compositions (the reference code's weights), so per agent step is the like-for-like cost.
        agent_rate = statistics.median([r.rate * r.agents_per_step for r in rs])
        base_agent_rate = statistics.median([r.rate * r.agents_per_step for r in base[2]])
        more = agents / max(base[3], 1e-9)
        log(
            f"  per agent step: {overhead_pct(base_agent_rate, agent_rate):+.1f}% end-to-end; "
            f"{method}'s training episodes have {100 * (more - 1):+.1f}% agents per env step"
        )
        share = statistics.median([100 * r.dropout_s / max(r.runner_s.get(R_SAMPLE, 0.0), 1e-9) for r in rs])
        log(f"  {R_DROPOUT} itself: {share:.1f}% of the runner's sample time (median; timed on the runner)")
    for method, (rate, _, rs, _) in rows.items():
        target = TARGETS.get((rs[0].env, rs[0].backbone))
        if target is None:
            continue
        log(
            f"target {rs[0].env} {rs[0].backbone} >= {target[0]:,.0f} env steps/s end-to-end, "
            f"stretch {target[1]:,.0f}: "
            f"{method} {verdict(rate >= target[0])}; stretch {verdict(rate >= target[1])}"
        )


def header(log: Callable, env: str, overrides: dict[str, Any], seconds: float, warmup_iters: int) -> None:
    def version(pkg: str) -> str:
        try:
            return metadata.version(pkg)
        except metadata.PackageNotFoundError:
            return "?"

    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    log(
        f"bench_train: MPEv2 {env} in_domain, seed {SEED}, ray.init(num_cpus={NUM_CPUS}), window {seconds:g} s "
        f"per method, warm-up >= {warmup_iters} iterations, overrides {overrides or 'none'}"
    )
    log(
        f"python {platform.python_version()}, ray {version('ray')}, torch {version('torch')}, "
        f"numpy {version('numpy')}, "
        f"{os.cpu_count()} CPUs, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}, load average {load}"
    )


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    import mpev2
    from mpev2.domains import COMPOSITION_WEIGHTS

    from rllib_ff.configs import METHODS, parse_set_items

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="spread", choices=list(mpev2.ENVS), help="MPEv2 env (in-domain)")
    p.add_argument(
        "--set",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="QMIXConfig overrides on top of the env's defaults, values in YAML (as train.py's --set)",
    )
    p.add_argument("--full-replay", action="store_true", help="fill the replay to capacity and print the peak RSS then")
    p.add_argument(
        "--seconds", type=float, default=None, help=f"measured window per method (default {DEFAULT_SECONDS:g})"
    )
    p.add_argument("--warmup-iters", type=int, default=5, help="algo.train() calls before the window (at least)")
    p.add_argument(
        "--methods", nargs="+", default=[m for m, _ in METHOD_ROWS], choices=list(METHODS), help="methods to run"
    )
    p.add_argument("--quick", action="store_true", help=f"tiny run: {QUICK_SECONDS:g} s windows")
    p.add_argument("--repeats", type=int, default=1, help="run the methods this many times in rotation; report medians")
    p.add_argument(
        "--compositions",
        default=OWN_COMPOSITIONS,
        choices=[OWN_COMPOSITIONS, *COMPOSITION_WEIGHTS],
        help="reset-composition weights of every method's training envs (default: each method's own; "
        "FlickerFusion's are the reference's weights)",
    )
    args = p.parse_args(argv)
    if args.seconds is None:
        args.seconds = QUICK_SECONDS if args.quick else DEFAULT_SECONDS
    if args.seconds <= 0 or args.warmup_iters < 0 or args.repeats < 1:
        p.error("--seconds must be > 0, --warmup-iters >= 0 and --repeats >= 1")
    try:
        args.overrides = parse_set_items(args.set)
    except ValueError as e:
        p.error(str(e))
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    import ray
    from ray import cloudpickle

    # Functions of this module run on the env runner: ship them by value (the module may not be
    # importable there, e.g. when loaded from a file by a test).
    module = sys.modules.get(__name__)
    if module is not None and __name__ != "__main__":
        cloudpickle.register_pickle_by_value(module)

    def log(line: str) -> None:
        print(line, flush=True)

    header(log, args.env, args.overrides, args.seconds, args.warmup_iters)
    baselines = dict(METHOD_ROWS)
    started = not ray.is_initialized()
    if started:
        ray.init(address="local", num_cpus=NUM_CPUS, include_dashboard=False)
    results = []
    try:
        for repeat in range(args.repeats):
            for method in dict.fromkeys(args.methods):
                log(f"== {method} ==" + (f" (repeat {repeat + 1}/{args.repeats})" if args.repeats > 1 else ""))
                results.append(
                    bench_method(
                        method,
                        baselines.get(method),
                        env=args.env,
                        overrides=args.overrides,
                        seconds=args.seconds,
                        warmup_iters=args.warmup_iters,
                        full_replay=args.full_replay,
                        compositions=args.compositions,
                        log=log,
                    )
                )
    finally:
        if started:
            ray.shutdown()
    report_summary(results, log)
    return 0


if __name__ == "__main__":
    sys.exit(main())
