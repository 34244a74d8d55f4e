"""Train RLlib's PPO with one shared module on MPEv2, then report greedy TEAM returns per domain.

The paper's "universal plug-in" baseline path without FlickerFusion (see
:mod:`rllib_ff.baselines.ppo`): train in ``--train-domain``, evaluate ``explore=False`` on fresh
``MPEv2Env(evaluation=True)`` instances of every ``--eval-domains`` entry, print
``domain | mean +- std team return | episodes``.

Usage::

    OMP_NUM_THREADS=1 .venv/bin/python scripts/ppo_example.py --env spread --iterations 3
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Sequence

# Before torch / ray start threads (inherited by ray's worker processes).
os.environ.setdefault("OMP_NUM_THREADS", "1")

import mpev2
import ray

from rllib_ff.baselines import ppo
from rllib_ff.rollout import evaluation_seed

NUM_CPUS = 2
DESCRIPTION = "Train PPO (one shared module) on MPEv2, report greedy team returns per domain."
DOMAIN_SEPARATOR = ","


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=DESCRIPTION)
    p.add_argument("--env", default=ppo.DEFAULT_ENV, choices=mpev2.ENVS)
    p.add_argument(
        "--flicker-fusion",
        default=None,
        choices=("domain_aware", "uniform"),
        help="put FlickerFusion's EntityDropout in front of PPO (training-mode dropout on the runners)",
    )
    p.add_argument("--train-domain", default=ppo.DEFAULT_TRAIN_DOMAIN, choices=mpev2.DOMAINS)
    p.add_argument(
        "--eval-domains",
        default=DOMAIN_SEPARATOR.join(ppo.DEFAULT_EVAL_DOMAINS),
        help=f"comma-separated subset of {list(mpev2.DOMAINS)}",
    )
    p.add_argument("--iterations", type=int, default=ppo.DEFAULT_ITERATIONS)
    p.add_argument("--eval-episodes", type=int, default=ppo.DEFAULT_EVAL_EPISODES)
    p.add_argument("--seed", type=int, default=ppo.DEFAULT_SEED)
    p.add_argument("--num-envs-per-runner", type=int, default=ppo.DEFAULT_NUM_ENVS_PER_RUNNER)
    p.add_argument("--num-env-runners", type=int, default=ppo.DEFAULT_NUM_ENV_RUNNERS)
    p.add_argument("--train-batch-size", type=int, default=ppo.DEFAULT_TRAIN_BATCH_SIZE)
    args = p.parse_args(argv)
    args.eval_domains = [d.strip() for d in args.eval_domains.split(DOMAIN_SEPARATOR) if d.strip()]
    unknown = [d for d in args.eval_domains if d not in mpev2.DOMAINS]
    if unknown:
        p.error(f"--eval-domains: unknown domain(s) {unknown}; allowed: {list(mpev2.DOMAINS)}")
    return args


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(argv)
    ray.init(address="local", num_cpus=NUM_CPUS, include_dashboard=False)
    try:
        config = ppo.build_ppo_config(
            args.env,
            args.train_domain,
            args.seed,
            args.num_envs_per_runner,
            num_env_runners=args.num_env_runners,
            train_batch_size=args.train_batch_size,
            flicker_fusion=args.flicker_fusion,
        )
        algo = config.build_algo()
        try:
            for i in range(args.iterations):
                t0 = time.perf_counter()
                result = algo.train()
                print(
                    f"iteration {i + 1}/{args.iterations}: {ppo.env_steps_sampled(result)} env steps "
                    f"({ppo.env_steps_sampled_lifetime(result)} total) in {time.perf_counter() - t0:.1f} s"
                )
            rows = []
            for domain in args.eval_domains:
                returns = ppo.evaluate_team_returns(
                    algo,
                    args.env,
                    domain,
                    args.eval_episodes,
                    evaluation_seed(args.seed),  # QMIX's default evaluation seeds (rllib_ff.rollout)
                    flicker_fusion=args.flicker_fusion,
                )
                rows.append(ppo.summarize(domain, returns))
            print(f"\n{args.env}: PPO (shared module) trained {args.iterations} iterations on {args.train_domain}")
            print(ppo.format_table(rows))
        finally:
            algo.stop()
    finally:
        ray.shutdown()


if __name__ == "__main__":
    main()
