"""Run a Ray Tune sweep of one (env, method) config under its fixed budget.

    python scripts/sweep.py tune_configs/spread/ff_mlp.yaml [--smoke] [--resume]
        [--storage results/sweeps] [--name NAME] [--metric eval_team_return_mean] [--seed 0]
        [--num-env-runners 1] [--num-gpus-per-learner 0] [--max-failures 2] [--max-concurrent N]

Trials, reports and checkpoints are described in ``rllib_ff.sweep``. The experiment lives in
``<storage>/<name>`` (default name ``<env>_<method>``, ``_smoke`` appended with ``--smoke``):
Tune's experiment state, and per trial ``progress.csv``, ``result.json``, TensorBoard event
files and its latest checkpoints. ``--resume`` continues an interrupted sweep there: finished
trials are kept, unfinished ones continue from their latest checkpoint (give it the first start's
``--num-env-runners`` and ``--num-gpus-per-learner``). Starting a sweep whose directory already
exists without ``--resume`` is refused (nothing is overwritten).

Local runs start Ray with ``--num-cpus`` CPUs (default: all); with ``RAY_ADDRESS`` set the sweep
runs on that Ray cluster, trials spread over its nodes. ``--num-gpus-per-learner`` puts each
trial's learner on that many GPUs (RLlib's ``num_gpus_per_learner``; fractions share one GPU).
Prints each trial's evaluations with elapsed time, steps/s and ETA while running (``--verbose 1``
or ``2`` adds Tune's own status output) and the trials ranked by ``--metric`` at the end (also
written to ``<storage>/<name>/summary.json``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

from rllib_ff.cli import non_negative_float, non_negative_int, positive_int
from rllib_ff.configs import METRICS, load_sweep_config
from rllib_ff.experiment import init_ray
from rllib_ff.run_folder import atomic_write_text
from rllib_ff.sweep import check_resources, format_summary, make_tuner, restore_tuner, smoke_config, summarize


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("config", help="sweep config, e.g. tune_configs/spread/ff_mlp.yaml")
    p.add_argument("--smoke", action="store_true", help="tiny budget and model, same search space: checks the pipeline")
    p.add_argument("--resume", action="store_true", help="continue the interrupted sweep in <storage>/<name>")
    p.add_argument("--storage", default="results/sweeps", help="experiment storage directory (or URI)")
    p.add_argument("--name", default=None, help="experiment name (default <env>_<method>[_smoke])")
    p.add_argument("--metric", default=None, choices=METRICS, help="tuning metric (default: the config's)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="training seed of every trial")
    p.add_argument("--num-env-runners", type=non_negative_int, default=1)
    p.add_argument("--num-gpus-per-learner", type=non_negative_float, default=0.0, help="GPUs of each trial's learner")
    p.add_argument("--num-cpus", type=positive_int, default=None, help="local Ray CPUs (ignored with RAY_ADDRESS)")
    p.add_argument("--max-failures", type=non_negative_int, default=2, help="retries per trial from its checkpoint")
    p.add_argument("--max-concurrent", type=positive_int, default=None, help="trials at once (default: as fit)")
    p.add_argument(
        "--verbose", type=int, choices=(0, 1, 2), default=0, help="Tune's console output (0: the trials' lines only)"
    )
    args = p.parse_args(argv)
    try:
        cfg = load_sweep_config(args.config)
    except (OSError, ValueError) as err:
        raise SystemExit(f"sweep.py: {err}") from None
    if args.metric:
        cfg = replace(cfg, metric=args.metric)
    if args.smoke:
        cfg = smoke_config(cfg)
    name = args.name or f"{cfg.env}_{cfg.method}" + ("_smoke" if args.smoke else "")
    experiment = Path(args.storage).resolve() / name
    if args.resume and not experiment.exists():
        raise SystemExit(f"sweep.py: --resume given but {experiment} does not exist")
    if not args.resume and experiment.exists():
        raise SystemExit(f"sweep.py: {experiment} exists; pass --resume to continue it or --name for a new sweep")

    import ray

    init_ray(num_cpus=args.num_cpus)
    try:
        check_resources(num_env_runners=args.num_env_runners, num_gpus_per_learner=args.num_gpus_per_learner)
    except ValueError as err:
        ray.shutdown()
        raise SystemExit(f"sweep.py: {err}") from None
    try:
        if args.resume:
            tuner = restore_tuner(
                experiment, num_env_runners=args.num_env_runners, num_gpus_per_learner=args.num_gpus_per_learner
            )
        else:
            tuner = make_tuner(
                cfg,
                storage=args.storage,
                name=name,
                seed=args.seed,
                num_env_runners=args.num_env_runners,
                num_gpus_per_learner=args.num_gpus_per_learner,
                max_failures=args.max_failures,
                max_concurrent_trials=args.max_concurrent,
                verbose=args.verbose,
            )
        results = tuner.fit()
    finally:
        ray.shutdown()
    rows = summarize(results, cfg)
    atomic_write_text(experiment / "summary.json", json.dumps({"metric": cfg.metric, "trials": rows}, indent=1))
    print(f"\n{cfg.env} / {cfg.method}: {len(rows)} trials ranked by {cfg.metric} ({cfg.mode})")
    print("\n".join(format_summary(rows, cfg)))
    failed = [r for r in rows if r["status"] != "ok"]
    if failed:
        print(f"\n{len(failed)} of {len(rows)} trials did not finish their budget:", file=sys.stderr)
        for r in failed:
            print(f"  {r['status']}: {r['path']}", file=sys.stderr)
        print(f"continue with: python scripts/sweep.py {args.config} --resume --name {name}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
