"""Evaluate a trained checkpoint's agent module, greedily, in several MPEv2 domains.

    python scripts/evaluate.py --checkpoint runs/spread_mlp/checkpoint --env spread \\
        --domains in_domain,ood1,ood2 --episodes 15 --seed 0 --out results.json

Each domain runs ``--episodes`` episodes with ``rllib_ff.evaluate`` (the agent RLModule alone,
the evaluation entry window, episode ``i`` reset with seed ``seed + i``; without ``--seed``, the
default of ``rllib_ff.evaluate`` and of QMIX's ``algo.evaluate()``: the checkpoint's training seed
+ 10000). Prints one row per domain (team return mean +- std, min, max, episodes, parameters) and
writes ``--out`` atomically (temp file + rename) as JSON; an ``--out`` that cannot be written is
refused before any episode is played. The parameter column is the agent network's parameter count: one
module for every domain, so it is equal across domains (plain QMIX-MLP and the "without DA"
FlickerFusion-MLP read every capacity slot, FlickerFusion-MLP ``N_train`` rows per type, so their
counts differ). ``--dropout`` (default
``auto``: FlickerFusion checkpoints get their evaluation-time dropout, others none) overrides the
entity dropout in front of the agent network for analysis: ``none``, ``domain_aware`` /
``uniform`` (that evaluation rule in each domain, for any checkpoint), ``train`` (FlickerFusion's
training draw, counts per episode from the cap table) or ``train_step`` (the paper's Algorithm 1
text: a fresh count every step). ``--vs-random`` also plays the uniform-random team on the same
episodes (same env settings and reset seeds, actions seeded with ``--seed``) and prints, per domain,
the paired difference team - random (mean +- standard error over episodes, and in how many episodes
the team did better); the JSON then holds ``"random"`` and ``"vs_random"`` per domain::

    {"checkpoint": ..., "env": ..., "episodes": ..., "seed": ..., "dropout": ...,
     "results": {<domain>: {"team_return_mean": ..., "team_return_std": ..., "team_return_min": ...,
                            "team_return_max": ..., "episodes": ..., "team_returns": [...], ...,
                            ["random": {...same keys...}, "vs_random": {"mean", "se", "wins", "episodes"}]}}}
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import mpev2

from rllib_ff.cli import non_negative_int, output_path, positive_int
from rllib_ff.evaluation import (
    EvalResult,
    PairedDifference,
    evaluate,
    evaluate_random,
    load_trained_agent,
    paired_difference,
)
from rllib_ff.run_folder import atomic_write_text, check_writable_dir

HEADER = ("domain", "team return mean +- std", "min", "max", "episodes", "parameters")


def parse_domains(value: str) -> list[str]:
    """``"in_domain,ood1"`` -> ``["in_domain", "ood1"]``; unknown or repeated names are errors."""
    domains = [d.strip() for d in value.split(",") if d.strip()]
    if not domains:
        raise argparse.ArgumentTypeError(f"no domain given in {value!r}; allowed: {','.join(mpev2.DOMAINS)}")
    for d in domains:
        if d not in mpev2.DOMAINS:
            raise argparse.ArgumentTypeError(f"unknown domain {d!r}; allowed: {','.join(mpev2.DOMAINS)}")
    if len(set(domains)) != len(domains):
        raise argparse.ArgumentTypeError(f"domain listed twice in {value!r}")
    return domains


#: ``--dropout`` choice -> ``evaluate(..., dropout=...)`` (None: the checkpoint's own evaluation rule).
DROPOUT_RULES: dict[str, dict[str, Any] | None] = {
    "auto": None,
    "domain_aware": {"mode": "domain_aware"},
    "uniform": {"mode": "uniform"},
    "train": {"explore": True, "train_draw": "episode"},
    "train_step": {"explore": True, "train_draw": "step"},
}


DROPOUT_CHOICES = ("none", *DROPOUT_RULES)


def no_dropout(obs: dict[str, Any], rng: Any) -> dict[str, Any]:
    """``--dropout none``: the observations as the env gives them."""
    return obs


def check_writable_file(path: Path) -> None:
    """``ValueError`` unless ``path`` can be written as a file: not a directory, and its folder is, or
    can be created as, a writable directory (checked before any episode is played)."""
    if path.is_dir():
        raise ValueError(f"{path} is a directory; give a file path, e.g. {path / 'results.json'}")
    check_writable_dir(path.parent)


def format_table(results: list[EvalResult]) -> str:
    rows = [HEADER] + [
        (
            r.domain,
            f"{r.mean:.2f} +- {r.std:.2f}",
            f"{min(r.returns):.2f}",
            f"{max(r.returns):.2f}",
            str(len(r.returns)),
            str(r.n_params),
        )
        for r in results
    ]
    widths = [max(len(row[i]) for row in rows) for i in range(len(HEADER))]
    lines = [" | ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip() for row in rows]
    lines.insert(1, "-+-".join("-" * w for w in widths))
    return "\n".join(lines)


def format_vs_random(results: list[EvalResult], diffs: list[PairedDifference]) -> str:
    """One line per domain: team - random, paired over the same episodes."""
    lines = ["team - uniform-random team, paired over the same episodes (mean +- SE, episodes better):"]
    lines += [
        f"  {r.domain}: {d.mean:+.2f} +- {d.se:.2f}, better in {d.wins} of {d.episodes}" for r, d in zip(results, diffs)
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True, help="algorithm checkpoint directory (e.g. <run>/checkpoint)")
    p.add_argument("--env", required=True, choices=mpev2.ENVS)
    p.add_argument(
        "--domains",
        type=parse_domains,
        default=list(mpev2.DOMAINS),
        help=f"comma-separated, from {','.join(mpev2.DOMAINS)} (default: all)",
    )
    p.add_argument("--episodes", type=positive_int, default=15, help="episodes per domain")
    p.add_argument(
        "--seed",
        type=non_negative_int,
        default=None,
        help="episode i of every domain is reset with seed + i (default: the checkpoint's training seed + 10000, "
        "as algo.evaluate())",
    )
    p.add_argument("--out", type=output_path, default=None, help="JSON file to write (optional)")
    p.add_argument(
        "--dropout",
        choices=DROPOUT_CHOICES,
        default="auto",
        help="entity dropout before the agent network: auto = FlickerFusion's evaluation dropout for FF "
        "checkpoints, none otherwise; none; domain_aware / uniform = that evaluation dropout for any "
        "checkpoint; train = FlickerFusion's training draw (per-episode counts); train_step = the paper's "
        "Algorithm 1 text (a fresh count every step), for analysis",
    )
    p.add_argument(
        "--vs-random",
        action="store_true",
        help="also play the uniform-random team on the same episodes and print the paired difference",
    )
    args = p.parse_args(argv)
    if args.out is not None:
        try:
            check_writable_file(Path(args.out))
        except ValueError as e:
            p.error(f"--out: {e}")
    try:  # every piece evaluation needs, read once before any episode runs
        agent = load_trained_agent(args.checkpoint)
        results = [
            evaluate(
                agent,
                args.env,
                d,
                episodes=args.episodes,
                seed=args.seed,
                obs_transform=no_dropout if args.dropout == "none" else None,
                dropout=DROPOUT_RULES.get(args.dropout),
            )
            for d in args.domains
        ]
        randoms = (
            [evaluate_random(agent, args.env, d, episodes=args.episodes, seed=args.seed) for d in args.domains]
            if args.vs_random
            else []
        )
    except (FileNotFoundError, ValueError) as e:
        p.error(f"--checkpoint: {e}")
    seed = results[0].seed  # --seed, or the default it resolved to
    dropout = "" if args.dropout == "auto" else f", dropout {args.dropout}"
    print(f"{args.env}: greedy team return over {args.episodes} episodes per domain (seed {seed}{dropout})")
    print(format_table(results))
    diffs = [paired_difference(r, b) for r, b in zip(results, randoms)]
    if diffs:
        print(format_vs_random(results, diffs))
    if args.out is not None:
        data = {
            "checkpoint": str(Path(args.checkpoint).resolve()),
            "env": args.env,
            "episodes": args.episodes,
            "seed": seed,
            "dropout": args.dropout,
            "results": {r.domain: r.summary() for r in results},
        }
        for r, b, d in zip(results, randoms, diffs):
            data["results"][r.domain].update(random=b.summary(), vs_random=d.summary())
        atomic_write_text(Path(args.out), json.dumps(data, indent=2) + "\n")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
