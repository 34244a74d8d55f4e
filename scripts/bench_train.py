"""End-to-end QMIX training throughput on MPEv2 (in-domain) against the sampler's and the learner's ceilings.

What is measured, and how: :mod:`rllib_ff.perf.measure` (:func:`rllib_ff.perf.measure.bench_method`
per method); this script runs the methods, in rotation with ``--repeats``, and prints each one's
figures and the run's summary (medians per method, FlickerFusion's overhead against its backbone,
the targets of :data:`TARGETS`).

Usage: ``.venv/bin/python scripts/bench_train.py [--env spread] [--set KEY=VALUE ...] [--seconds 60]
[--warmup-iters 5] [--methods qmix_mlp qmix_attention] [--repeats 1] [--full-replay]
[--compositions own|uniform|flicker_fusion] [--quick]``.
Use an otherwise idle machine: the header prints the load average at the start.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
from collections.abc import Callable, Sequence
from importlib import metadata
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

from rllib_ff.perf.measure import OWN_COMPOSITIONS, SEED, Result, bench_method, training_config
from rllib_ff.perf.totals import EXACT_RUNNER_PHASES, R_DROPOUT, R_SAMPLE

__all__ = ["Result", "main", "parse_args", "report_summary", "training_config"]

NUM_CPUS = 2
#: (env, backbone) -> (target, stretch) end-to-end env steps/s on 2 CPUs at the project defaults.
TARGETS: dict[tuple[str, str], tuple[float, float]] = {
    ("spread", "mlp"): (1000.0, 1300.0),
    ("spread", "attention"): (500.0, 800.0),
    ("tag", "mlp"): (2000.0, 2500.0),
}
DEFAULT_SECONDS = 60.0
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
                result = bench_method(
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
                report_method(result, log)
                results.append(result)
    finally:
        if started:
            ray.shutdown()
    report_summary(results, log)
    return 0


if __name__ == "__main__":
    sys.exit(main())
