"""Reading a QMIX algorithm's lifetime totals from its ``train()`` results, and making RLlib's
timers exact over a window.

A window's figures are differences of two results' lifetime totals (:class:`Totals`,
:func:`totals`): env and agent steps, gradient and target updates, the driver's phases of
``QMIX.training_step`` (QMIX's own lifetime timers in :mod:`rllib_ff.qmix.constants`), the env
runner's ``sample()`` time and the ``EntityDropout`` piece's time. RLlib's timers are EMAs
(coefficient 0.01); :func:`runner_sum_timers` and :func:`driver_sum_timers` create ``SAMPLE_TIMER``,
the ``EntityDropout`` connector timer and ``SYNCH_ENV_CONNECTOR_STATES_TIMER`` before the first
iteration as lifetime sums (``MetricsLogger.log_value(key, 0.0, reduce="lifetime_sum")``, public
API; RLlib's ``log_time`` then adds to them), so their differences are exact.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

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


def result_num_updates(result: dict[str, Any]) -> int:
    from rllib_ff.qmix.constants import NUM_UPDATES

    value = result.get("learners", {}).get("__all_modules__", {}).get(NUM_UPDATES, 0)
    try:
        return int(value)
    except (TypeError, ValueError):
        return 0
