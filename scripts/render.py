"""Render one MPEv2 episode to a GIF or MP4.

    python scripts/render.py --env tag --domain ood2 --out tag.gif [--policy random|heuristic]
                             [--seed 0] [--train-window] [--fps 10]
    python scripts/render.py --checkpoint runs/x/checkpoint --env spread --domain ood1 --out x.gif

With ``--checkpoint`` the trained team acts greedily (``rllib_ff``); otherwise a random or
heuristic policy.
Uses the evaluation entry window (entities enter in ``[10, t_max - 10)``) unless
``--train-window``. ``--fps``: 1 to 100 for a ``.gif`` (its frame delays are whole hundredths of a
second), any int >= 1 for an ``.mp4``. Entities that entered mid-episode are drawn with a black ring.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "envs"))  # run from a checkout too

import mpev2
from mpev2.demo import rollout_frames
from mpev2.heuristics import POLICIES
from mpev2.render import MAX_GIF_FPS, write_animation


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", required=True, choices=mpev2.ENVS)
    p.add_argument("--domain", default="ood2", choices=mpev2.DOMAINS)
    p.add_argument("--out", required=True, help="output path ending in .gif or .mp4")
    p.add_argument("--policy", default="random", choices=POLICIES)
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        help="the episode's reset seed (default: 0 for a scripted policy; with --checkpoint, the team's first "
        "evaluation seed, as rllib_ff.evaluate)",
    )
    p.add_argument("--train-window", action="store_true", help="entry steps from [0, t_max)")
    p.add_argument("--fps", type=int, default=10, help=f"frames per second, 1 to {MAX_GIF_FPS} for a .gif")
    p.add_argument("--checkpoint", default=None, help="an rllib_ff checkpoint: render the trained team")
    args = p.parse_args(argv)
    # Checked here rather than with rllib_ff.cli's types: a random rollout needs no rllib_ff (nor Ray).
    if args.fps < 1:
        p.error(f"--fps must be an int >= 1, got {args.fps}")
    if args.out.lower().endswith(".gif") and args.fps > MAX_GIF_FPS:
        p.error(
            f"--fps must be an int in [1, {MAX_GIF_FPS}] for a .gif, got {args.fps} (GIF frame delays are whole "
            "hundredths of a second)"
        )
    if args.seed is not None and args.seed < 0:
        p.error(f"--seed must be an int >= 0, got {args.seed}")
    if not args.out.lower().endswith((".gif", ".mp4")):
        p.error(f"--out must end in .gif or .mp4, got {args.out!r}")
    if args.checkpoint:
        from rllib_ff.evaluation import render_episode

        out = render_episode(args.checkpoint, args.env, args.domain, args.out, seed=args.seed, fps=args.fps)
        print(f"wrote {out} ({args.env} {args.domain}, trained team from {args.checkpoint})")
        return 0
    seed = 0 if args.seed is None else args.seed
    frames = rollout_frames(args.env, args.domain, seed=seed, policy=args.policy, evaluation=not args.train_window)
    out = write_animation(frames, args.out, fps=args.fps)
    print(f"wrote {out} ({len(frames)} frames, {args.env} {args.domain}, {args.policy} policy)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
