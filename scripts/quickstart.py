"""Quickstart: short in-domain QMIX-MLP and FlickerFusion-MLP training on Spread, zero-shot OOD evaluation, a GIF.

    python scripts/quickstart.py [--methods qmix_mlp,ff_mlp] [--steps 150000] [--seed 0] [--out runs/quickstart]

Trains each method in ``--methods`` on MPEv2 Spread in-domain for ``--steps`` env steps with
the settings of a short budget (epsilon annealed over the first half, 8 updates per 8 sampled
episodes, target copies every 16 episodes, lr 5e-4; the paper's values are tuned for 3M steps),
evaluates every final checkpoint greedily on
in-domain, OOD1 and OOD2 (15 episodes, evaluation seeds distinct from training), prints a
table of team returns (mean +- std), writes ``results.json`` and a GIF of the last method's
team (FlickerFusion by default) on OOD2.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import mpev2

from rllib_ff.cli import non_negative_int, positive_int
from rllib_ff.configs import METHODS
from rllib_ff.evaluation import evaluate
from rllib_ff.experiment import CHECKPOINT_DIR, atomic_write_text, build_config, check_writable_dir, init_ray, run

EVAL_SEED = 10_000
#: Overrides for budgets of a few hundred thousand env steps (see the module docstring). Chosen
#: on runs measured before the fix of distinct training episodes (those trained on 8 replayed
#: episodes); not re-tuned since.
SHORT_BUDGET = {"num_updates_per_iteration": 8, "target_network_update_freq": 16, "lr": 5e-4}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="spread", choices=mpev2.ENVS)
    p.add_argument("--methods", default="qmix_mlp,ff_mlp", help=f"comma-separated, from {list(METHODS)}")
    p.add_argument("--steps", type=positive_int, default=150_000)
    p.add_argument("--seed", type=non_negative_int, default=0)
    p.add_argument("--episodes", type=positive_int, default=15)
    p.add_argument("--out", default="runs/quickstart")
    args = p.parse_args(argv)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    for m in methods:
        if m not in METHODS:
            p.error(f"unknown method {m!r}; allowed: {list(METHODS)}")
    out = Path(args.out)
    try:
        check_writable_dir(out)
    except ValueError as e:
        p.error(f"--out: {e}")
    import ray

    init_ray(num_cpus=2)
    start = time.time()
    results: dict[str, dict[str, dict]] = {}
    try:
        for method in methods:
            anneal = max(args.steps // 2, 1)
            config = build_config(
                args.env,
                method,
                seed=args.seed,
                overrides={**SHORT_BUDGET, "epsilon": [[0, 1.0], [anneal, 0.05]]},
            )
            algo, _ = run(config, total_env_steps=args.steps, test_interval=args.steps, out_dir=out / method)
            algo.stop()
            ckpt = out / method / CHECKPOINT_DIR
            results[method] = {
                d: evaluate(ckpt, args.env, d, episodes=args.episodes, seed=EVAL_SEED).summary() for d in mpev2.DOMAINS
            }
    finally:
        ray.shutdown()
    print(f"\nMPEv2 {args.env}: greedy team return (mean +- std over {args.episodes} episodes), {args.steps} env steps")
    print(f"{'method':<16}" + "".join(f"{d:>22}" for d in mpev2.DOMAINS))
    for method, per in results.items():
        cells = "".join(
            f"{per[d]['team_return_mean']:>13.2f} +- {per[d]['team_return_std']:<6.2f}" for d in mpev2.DOMAINS
        )
        print(f"{method:<16}{cells}")
    atomic_write_text(out / "results.json", json.dumps(results, indent=2))
    gif = render_team(out / methods[-1] / CHECKPOINT_DIR, args.env, out / f"{args.env}_{methods[-1]}_ood2.gif")
    print(f"\nwrote {out / 'results.json'} and {gif} in {time.time() - start:.0f} s")
    return 0


def render_team(checkpoint: Path, env: str, path: Path) -> Path:
    from rllib_ff.evaluation import render_episode

    return render_episode(checkpoint, env, "ood2", path, seed=EVAL_SEED)


if __name__ == "__main__":
    sys.exit(main())
