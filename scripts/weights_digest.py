"""Record, or check, the weights every method learns in a seeded 3-iteration run (``rllib_ff.digest``).

    python scripts/weights_digest.py --out before.json            # record, before a change
    python scripts/weights_digest.py --check before.json          # after it: exit 1 if weights moved
    python scripts/weights_digest.py --env tag --methods qmix_mlp ff_mlp --out tag.json

One line per ``<env>/<method>``: its digest (SHA-256 of the learner's weights after the run), env
steps and gradient updates. ``--out`` writes the record atomically as JSON
(``{"env", "seed", "iterations", "digests": {"<env>/<method>": {...}}}``); ``--check F`` recomputes
the methods recorded in ``F`` (same env, seed and iterations) and exits 1 naming those whose
weights differ. Digests are comparable on one machine only (see ``rllib_ff.digest``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")


def main(argv: list[str] | None = None) -> int:
    import mpev2
    from mpev2.fileio import atomic_file

    from rllib_ff.configs import METHODS
    from rllib_ff.digest import DIGEST_ITERATIONS, compare_digests, weights_digest

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="spread", choices=list(mpev2.ENVS))
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS), metavar="METHOD")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--iterations", type=int, default=DIGEST_ITERATIONS)
    group = p.add_mutually_exclusive_group()
    group.add_argument("--out", type=Path, help="write the record here (JSON)")
    group.add_argument("--check", type=Path, help="compare with this record; exit 1 if a digest differs")
    args = p.parse_args(argv)
    if args.iterations < 1:
        p.error(f"--iterations must be >= 1, got {args.iterations}")

    settings = {"env": args.env, "seed": args.seed, "iterations": args.iterations}
    methods = args.methods
    recorded: dict = {}
    if args.check is not None:
        try:
            record = json.loads(args.check.read_text())
            recorded = record["digests"]
            settings = {k: record[k] for k in settings}
        except (OSError, ValueError, KeyError, TypeError) as e:
            p.error(f"--check {args.check}: not a record of this script ({e})")
        methods = [key.split("/", 1)[1] for key in recorded]
        unknown = [m for m in methods if m not in METHODS]
        if unknown:
            p.error(f"--check {args.check}: unknown method(s) {unknown}; allowed: {list(METHODS)}")

    import ray

    ray.init(address="local", num_cpus=1, include_dashboard=False, log_to_driver=False)
    digests = {}
    for method in methods:
        key = f"{settings['env']}/{method}"
        digests[key] = weights_digest(settings["env"], method, seed=settings["seed"], iterations=settings["iterations"])
        d = digests[key]
        print(f"{key:28s} {d['digest']}  env_steps {d['env_steps']}  updates {d['num_gradient_updates']}", flush=True)
    ray.shutdown()

    if args.check is not None:
        moved = compare_digests(recorded, digests)
        if moved:
            print(f"weights differ from {args.check}: {moved}", file=sys.stderr)
            return 1
        print(f"all {len(digests)} digests equal {args.check}")
        return 0
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        with atomic_file(args.out, suffix=".json") as tmp:
            Path(tmp).write_text(json.dumps({**settings, "digests": digests}, indent=1) + "\n")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
