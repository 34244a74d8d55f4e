"""Train one method on one MPEv2 env (in-domain), with periodic greedy evaluation and checkpoints.

    python scripts/train.py --env spread --method qmix_mlp --steps 200000 --seed 0 --out runs/spread_mlp

Writes ``<out>/eval.csv`` (one row per test interval: env steps, mean/std greedy in-domain team
return over the test episodes, training team return, epsilon) and ``<out>/checkpoint``, saved
atomically after every evaluation (the last one is kept; a crash or a full disk leaves the
previous one intact). Defaults per env and method come from ``tune_configs/defaults/<env>.yaml``;
``--set key=value`` overrides any QMIXConfig field (YAML syntax for the value; numbers such as
``1e-3`` are numbers; a partial ``flicker_fusion`` mapping is merged into the method's).

SIGINT / SIGTERM stop the run cleanly: it saves a checkpoint, prints the command that continues it
and exits with 130 / 143. ``--resume`` continues the run in ``--out`` from its last checkpoint
(env steps, epsilon, target-network clock, evaluation rows); the arguments must be the same as
the run's first start, else it is refused with the differences. An ``--out`` holding a run is
refused without ``--resume``. The run holds an exclusive lock on ``--out`` (``<out>/run.lock``,
:func:`rllib_ff.run_folder.lock_out_dir`) from before that check to its end: a second run started
on the same ``--out`` meanwhile is refused at once, naming the folder and the holder's pid. A
checkpoint left half-swapped by a crash (``.checkpoint.old``) is repaired first, with a message.
Exit codes: 0 done, 1 error, 2 bad arguments, 130/143 interrupted.

``--num-gpus-per-learner 1`` trains the learner (in this process) on the GPU (RLlib's
``num_gpus_per_learner``); refused when torch sees no CUDA device. Env runners and evaluation
episodes stay on CPUs; a resource choice, so ``--resume`` may change it.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shlex
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING

os.environ.setdefault("OMP_NUM_THREADS", "1")

import mpev2

from rllib_ff.cli import non_negative_float, non_negative_int, output_path, positive_int
from rllib_ff.configs import METHODS, load_defaults, parse_set_items
from rllib_ff.experiment import RunInterrupted, build_config, init_ray, run
from rllib_ff.metrics import EVAL_RETURN
from rllib_ff.run_folder import (
    CHECKPOINT_DIR,
    EVAL_CSV,
    OutDirLocked,
    check_writable_dir,
    lock_out_dir,
    old_checkpoint_path,
    recover_checkpoint,
)

if TYPE_CHECKING:
    from rllib_ff.qmix.qmix import QMIXConfig

#: Exit status of a run stopped by a signal: 128 + the signal's number, as a shell reports it.
SIGNAL_EXIT = {signal.SIGINT: 130, signal.SIGTERM: 143}


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", required=True, choices=mpev2.ENVS)
    p.add_argument("--method", required=True, choices=list(METHODS))
    p.add_argument("--steps", type=positive_int, default=None, help="env-step budget (default: the env's budget)")
    p.add_argument("--seed", type=non_negative_int, default=0)
    p.add_argument("--out", required=True, type=output_path, help="output directory (not empty)")
    p.add_argument("--test-interval", type=positive_int, default=None, help="env steps between evaluations")
    p.add_argument("--num-env-runners", type=non_negative_int, default=1)
    p.add_argument("--num-gpus-per-learner", type=non_negative_float, default=0.0, help="GPUs of the learner")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a QMIXConfig field")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    return p


def check_out(p: argparse.ArgumentParser, out: Path, *, resume: bool) -> None:
    """``p.error`` unless ``out`` holds a run exactly when ``resume`` asks for one."""
    has_run = (out / CHECKPOINT_DIR).exists() or (out / EVAL_CSV).exists()
    if has_run and not resume:
        p.error(f"--out {out} already holds a run: continue it with --resume, or choose another --out")
    if resume and not (out / CHECKPOINT_DIR).is_dir():
        p.error(f"--resume: {out / CHECKPOINT_DIR} does not exist (nothing to continue)")


def main(argv: list[str] | None = None) -> int:
    p = parser()
    args = p.parse_args(argv)
    out = Path(args.out)
    if not (args.resume and old_checkpoint_path(out / CHECKPOINT_DIR).is_dir()):  # repaired under the lock below
        check_out(p, out, resume=args.resume)  # fails in a second, before anything is built or created
    if args.num_gpus_per_learner > 0:
        import torch

        if not torch.cuda.is_available():
            p.error(
                f"--num-gpus-per-learner {args.num_gpus_per_learner:g}: torch sees no CUDA device here "
                f"(torch {torch.__version__}, CUDA build {torch.version.cuda}); allowed without one: 0"
            )
    try:
        check_writable_dir(out)
        overrides = parse_set_items(args.set)
        budget = load_defaults(args.env)["budget"]
        steps = args.steps or budget["total_env_steps"]
        interval = args.test_interval or budget["test_interval"]
        config = build_config(
            args.env,
            args.method,
            seed=args.seed,
            overrides=overrides,
            num_env_runners=args.num_env_runners,
            num_gpus_per_learner=args.num_gpus_per_learner,
        )
        config.validate()  # before Ray starts: a bad --set fails in a second, naming the field
    except ValueError as e:
        p.error(str(e))
    with contextlib.ExitStack() as held:
        try:
            held.enter_context(lock_out_dir(out))  # held until the run ends: a second run here is refused
        except OutDirLocked as e:
            p.error(f"--out: {e}")
        recover_checkpoint(out, log=lambda line: print(line, file=sys.stderr))
        check_out(p, out, resume=args.resume)  # again, under the lock: no other run started meanwhile
        return _train(args, out, config, overrides, steps=steps, interval=interval, argv=argv)


def _train(
    args: argparse.Namespace,
    out: Path,
    config: QMIXConfig,
    overrides: dict,
    *,
    steps: int,
    interval: int,
    argv: list[str] | None,
) -> int:
    """Train (``--out`` locked and checked by ``main``); the exit status."""
    spec = {
        "env": args.env,
        "method": args.method,
        "seed": args.seed,
        "set": overrides,
        "num_env_runners": args.num_env_runners,
    }
    import ray

    stop_reason: dict[str, signal.Signals] = {}

    def on_signal(signum: int, frame: object) -> None:
        if stop_reason:  # a second signal: stop now, without saving
            raise KeyboardInterrupt
        stop_reason["signal"] = signal.Signals(signum)
        print(f"\n{signal.Signals(signum).name}: saving a checkpoint after this iteration ...", file=sys.stderr)

    init_ray(num_cpus=max(2, args.num_env_runners + 1))  # or the cluster at RAY_ADDRESS
    previous = {s: signal.signal(s, on_signal) for s in SIGNAL_EXIT}  # after ray.init, which sets its own
    try:
        _, rows = run(
            config,
            total_env_steps=steps,
            test_interval=interval,
            out_dir=out,
            resume=args.resume,
            spec=spec,
            stop=lambda: stop_reason["signal"].name if stop_reason else None,
        )
    except RunInterrupted as e:
        argv_now = list(sys.argv[1:] if argv is None else argv)
        again = shlex.join(["python", "scripts/train.py", *argv_now, *([] if args.resume else ["--resume"])])
        print(f"{e}\ncontinue with: {again}", file=sys.stderr)
        return SIGNAL_EXIT[stop_reason["signal"]]
    except ValueError as e:  # e.g. --resume with another configuration
        print(f"error: {e}", file=sys.stderr)
        return 1
    except OSError as e:  # e.g. a full disk while saving: the previous checkpoint is intact
        print(f"error: {e}; the last complete checkpoint (if any) is {out / CHECKPOINT_DIR}", file=sys.stderr)
        return 1
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        ray.shutdown()
    best = max(r[EVAL_RETURN] for r in rows)
    print(f"done: final eval team return {rows[-1][EVAL_RETURN]:.2f} (best {best:.2f}); out {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
