"""Train one method on one MPEv2 env (in-domain), with periodic greedy evaluation.

    python scripts/train.py --env spread --method qmix_mlp --steps 200000 --seed 0 --out runs/spread_mlp

Writes ``<out>/eval.csv`` (one row per test interval: env steps, mean/std greedy in-domain team
return over the test episodes, training team return, epsilon) and ``<out>/checkpoint``.
Defaults per env come from ``tune_configs/defaults/<env>.yaml``; ``--set key=value`` overrides
any QMIXConfig field (YAML syntax for the value).
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("OMP_NUM_THREADS", "1")

import mpev2
import yaml

from rllib_ff.configs import METHODS, load_defaults
from rllib_ff.experiment import build_config, init_ray, run


def parse_sets(items: list[str]) -> dict:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set expects key=value, got {item!r}")
        out[key] = yaml.safe_load(value)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", required=True, choices=mpev2.ENVS)
    p.add_argument("--method", required=True, choices=list(METHODS))
    p.add_argument("--steps", type=int, default=None, help="env-step budget (default: the env's YAML budget)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--test-interval", type=int, default=None, help="env steps between evaluations")
    p.add_argument("--num-env-runners", type=int, default=1)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a QMIXConfig field")
    args = p.parse_args(argv)
    import ray

    budget = load_defaults(args.env)["budget"]
    steps = args.steps or budget["total_env_steps"]
    interval = args.test_interval or budget["test_interval"]
    config = build_config(
        args.env, args.method, seed=args.seed, overrides=parse_sets(args.set), num_env_runners=args.num_env_runners
    )
    init_ray(num_cpus=max(2, args.num_env_runners + 1))  # or the cluster at RAY_ADDRESS
    try:
        _, rows = run(config, total_env_steps=steps, test_interval=interval, out_dir=args.out)
    finally:
        ray.shutdown()
    best = max(r["eval_team_return_mean"] for r in rows)
    print(f"done: final eval team return {rows[-1]['eval_team_return_mean']:.2f} (best {best:.2f}); out {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
