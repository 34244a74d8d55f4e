"""Quickstart: short in-domain QMIX-MLP and FlickerFusion-MLP training on Spread, zero-shot OOD evaluation, a GIF.

    python scripts/quickstart.py [--methods qmix_mlp,ff_mlp] [--steps 150000] [--seed 0] [--out runs/quickstart]

Trains each method in ``--methods`` on MPEv2 Spread in-domain for ``--steps`` env steps with the
project's defaults (``tune_configs/defaults/``: the reference code's values for a 3M-step run,
8 updates per sampled batch, reward standardization), evaluates every final checkpoint greedily
on in-domain, OOD1 and OOD2 (15 episodes, evaluation seeds distinct from training), prints a
table of team returns (mean +- std), writes ``results.json`` and a GIF of the last method's
team (FlickerFusion by default) on OOD2.

The default 150k steps is 5% of that budget, with exploration still high at the end (epsilon is
annealed over 500k steps on Spread): a check that everything runs, not the comparison. The
printed note says so and where the evidence run's results are (``results/evidence/``).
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
from rllib_ff.configs import METHODS, load_defaults
from rllib_ff.evaluation import evaluate
from rllib_ff.experiment import build_config, init_ray, run
from rllib_ff.run_folder import CHECKPOINT_DIR, atomic_write_text, check_writable_dir

#: Where the evidence run (plans/evidence.yaml: 1M steps, 3 seeds) keeps its committed results.
EVIDENCE_DIR = "results/evidence"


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
    final_epsilon: dict[str, float] = {}
    try:
        for method in methods:
            config = build_config(args.env, method, seed=args.seed)
            algo, rows = run(config, total_env_steps=args.steps, test_interval=args.steps, out_dir=out / method)
            final_epsilon[method] = rows[-1]["epsilon"]
            algo.stop()
            ckpt = out / method / CHECKPOINT_DIR
            results[method] = {d: evaluate(ckpt, args.env, d, episodes=args.episodes).summary() for d in mpev2.DOMAINS}
    finally:
        ray.shutdown()
    print(f"\nMPEv2 {args.env}: greedy team return (mean +- std over {args.episodes} episodes), {args.steps} env steps")
    print(f"{'method':<16}" + "".join(f"{d:>22}" for d in mpev2.DOMAINS))
    for method, per in results.items():
        cells = "".join(
            f"{per[d]['team_return_mean']:>13.2f} +- {per[d]['team_return_std']:<6.2f}" for d in mpev2.DOMAINS
        )
        print(f"{method:<16}{cells}")
    print(budget_note(args.env, args.steps, final_epsilon))
    atomic_write_text(out / "results.json", json.dumps(results, indent=2))
    gif = render_team(out / methods[-1] / CHECKPOINT_DIR, args.env, out / f"{args.env}_{methods[-1]}_ood2.gif")
    print(f"\nwrote {out / 'results.json'} and {gif} in {time.time() - start:.0f} s")
    return 0


def budget_note(env: str, steps: int, final_epsilon: dict[str, float]) -> str:
    """What the table can and cannot show at this budget, and where the evidence is."""
    full = load_defaults(env)["budget"]["total_env_steps"]
    eps = ", ".join(f"{m} {e:.2f}" for m, e in final_epsilon.items())
    return (
        f"\nNote: {steps} env steps is {100 * steps / full:.0f}% of the {full}-step budget the defaults are "
        f"tuned for, and exploration is still high at the end (epsilon: {eps}). This checks that training and "
        "zero-shot OOD evaluation run; it is too small to show FlickerFusion's effect. For that see "
        f"{EVIDENCE_DIR}/table.md (plans/evidence.yaml: Spread and Tag, 1M env steps, 3 seeds per method)."
    )


def render_team(checkpoint: Path, env: str, path: Path) -> Path:
    """The team's first OOD2 evaluation episode (the table's first, same reset seed), as a GIF."""
    from rllib_ff.evaluation import render_episode

    return render_episode(checkpoint, env, "ood2", path)


if __name__ == "__main__":
    sys.exit(main())
