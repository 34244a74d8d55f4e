"""Paper-style benchmark: train every (env, method, seed) of a plan, evaluate OOD1/OOD2, write the report.

    python scripts/benchmark.py plans/small.yaml [--out runs/benchmark] [--storage DIR] [--only-report]
        [--num-cpus N] [--num-env-runners 1] [--num-gpus-per-learner 0] [--max-failures 1]
        [--max-concurrent N]

Writes ``<out>/<name>/``: ``results.csv``, ``curves.csv``, ``table.md``, ``iqm.md``, ``curves.png``,
``boxplot.png`` and the runs under ``runs/``; a finished run is not trained again (not even
scheduled) and a run killed mid-training is trained again from its start, so an interrupted
benchmark continues where it stopped (also across sessions: the finished runs' folders are all it
needs). ``--only-report`` rebuilds the report from the finished runs there (no training, no
evaluation) after checking each run's ``run.json`` and ``final_eval.json`` against the plan
(budget, overrides, eval domains, final-evaluation episodes and seed): data of another plan, or
damaged files, are an argparse-style error naming the run, the file and the field (exit 2).
The plan schema and how every number is computed: ``rllib_ff/benchmark/__init__.py``.

Every run to train is a Ray Tune trial (``rllib_ff/benchmark/trials.py``) taking 1 + ``--num-env-runners``
CPUs and ``--num-gpus-per-learner`` GPUs, and Tune runs as many at once as Ray fits (at most
``--max-concurrent``): on a 2-CPU machine one at a time. Ray: joins ``RAY_ADDRESS`` when set, else
starts a local Ray with ``--num-cpus`` CPUs (default: all of the machine's), unless one is already
running in this process. ``--storage`` (default: ``--out``) is where the trials write their run
folders, a folder every node of the cluster reaches at the same path; the finished runs are then
copied into ``<out>/<name>/runs/``. A failing trial is retried ``--max-failures`` times (from
scratch); runs that still fail are named at the end, no report is written and the exit status is 1
(the other runs are kept: the same command again trains only the failed ones). Exit codes: 0 done,
1 failed runs or an error, 2 bad arguments.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

from rllib_ff.benchmark import DEFAULT_MAX_FAILURES, BenchmarkFailed, load_plan, run_benchmark, write_reports
from rllib_ff.benchmark.trials import check_storage
from rllib_ff.cli import non_negative_float, non_negative_int, positive_int
from rllib_ff.experiment import init_ray
from rllib_ff.run_folder import check_writable_dir


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("plan", help="plan YAML (see rllib_ff/benchmark/__init__.py)")
    p.add_argument("--out", default="runs/benchmark", help="output root; results go to <out>/<plan name>/")
    p.add_argument("--storage", default=None, help="trial output folder that every node reaches (default --out)")
    p.add_argument("--only-report", action="store_true", help="only rebuild the report from finished runs")
    p.add_argument("--num-cpus", type=positive_int, default=None, help="local Ray CPUs (ignored with RAY_ADDRESS)")
    p.add_argument("--num-env-runners", type=non_negative_int, default=1, help="env runners per trial (1 CPU each)")
    p.add_argument("--num-gpus-per-learner", type=non_negative_float, default=0.0, help="GPUs of each trial's learner")
    p.add_argument("--max-failures", type=non_negative_int, default=DEFAULT_MAX_FAILURES, help="retries per run")
    p.add_argument("--max-concurrent", type=positive_int, default=None, help="trials at once (default: as many as fit)")
    return p


def main(argv: list[str] | None = None) -> int:
    p = parser()
    args = p.parse_args(argv)
    try:
        plan = load_plan(args.plan)
        for flag, path in (("--out", args.out), ("--storage", args.storage)):
            if path is not None:
                check_writable_dir(check_storage(path, flag=flag))
    except ValueError as e:
        p.error(str(e))
    start = time.time()
    if args.only_report:
        try:
            paths = write_reports(plan, os.path.join(args.out, plan.name), allow_missing=True)
        except ValueError as e:  # damaged files, runs that are not the plan's, no finished run
            p.error(str(e))
        print(f"wrote {len(paths)} files in {os.path.join(args.out, plan.name)}")
        return 0
    import ray

    started = init_ray(num_cpus=args.num_cpus)
    try:
        bench_dir = run_benchmark(
            plan,
            args.out,
            storage=args.storage,
            num_env_runners=args.num_env_runners,
            num_gpus_per_learner=args.num_gpus_per_learner,
            max_failures=args.max_failures,
            max_concurrent=args.max_concurrent,
        )
    except (BenchmarkFailed, ValueError) as e:
        print(f"benchmark.py: {e}", file=sys.stderr)
        return 1
    finally:
        if started:
            ray.shutdown()
    print(f"benchmark {plan.name}: {bench_dir} in {time.time() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
