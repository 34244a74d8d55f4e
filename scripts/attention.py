"""Attention heatmap: where every agent of a trained attention checkpoint looks, mid-episode.

    python scripts/attention.py CHECKPOINT [CHECKPOINT2] --env spread --domain ood1 [--seed 0] --out fig.png

Runs one greedy episode (reset seed ``--seed``, the evaluation entry window, FlickerFusion's
evaluation dropout for FF checkpoints: what ``rllib_ff.evaluate`` runs) and draws the attention
weights of every agent (rows) over every entity (columns, labelled by type) at ``t = t_max // 2``,
averaged over the heads; entities FlickerFusion dropped from an agent's view are hatched (weight
0). Two checkpoints are drawn side by side, on the same episode. See ``rllib_ff/attention_maps.py``.
Exit codes: 0 written, 1 bad checkpoint, 2 bad arguments.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "envs"))  # run from a checkout too

import mpev2

from rllib_ff.cli import non_negative_int

#: How many checkpoints one figure compares.
MAX_CHECKPOINTS = 2


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoints", nargs="+", metavar="CHECKPOINT", help="one or two rllib_ff checkpoint folders")
    p.add_argument("--env", required=True, choices=mpev2.ENVS)
    p.add_argument("--domain", required=True, choices=mpev2.DOMAINS)
    p.add_argument("--seed", type=non_negative_int, default=0, help="reset seed of the episode (default 0)")
    p.add_argument("--out", required=True, help="output image (.png)")
    args = p.parse_args(argv)
    if len(args.checkpoints) > MAX_CHECKPOINTS:
        p.error(f"CHECKPOINT: give 1 or {MAX_CHECKPOINTS} checkpoints, got {len(args.checkpoints)}")
    if not args.out.lower().endswith(".png"):
        p.error(f"--out must end in .png, got {args.out!r}")
    from rllib_ff.attention_maps import attention_snapshot, plot_attention

    try:
        snapshots = [attention_snapshot(c, args.env, args.domain, seed=args.seed) for c in args.checkpoints]
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    out = plot_attention(snapshots, args.out)
    for s in snapshots:
        print(f"{s.label}: {s.weights.shape[0]} agents, {int(s.dropped.sum())} dropped (agent, entity) pairs")
    print(f"wrote {out} ({args.env} {args.domain}, seed {args.seed}, t = {snapshots[0].step})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
