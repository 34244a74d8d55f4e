"""One run of a plan: its folder's state, its training and its final evaluation (see :mod:`rllib_ff.benchmark`).

:func:`check_run_spec` refuses a folder that holds another run than the plan's; :func:`run_done`
tells whether a folder holds the finished run with its final evaluation (the benchmark then does
not schedule it); :func:`train_run` trains it (from scratch unless finished) and
:func:`evaluate_run` evaluates its final checkpoint. :mod:`rllib_ff.benchmark.trials` runs them in
Ray Tune trials.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from rllib_ff.benchmark.plan import EVAL_DOMAINS, FF_EVAL_RETURNS, FINAL_EVAL, RUN_SPEC, Plan


def write_json(path: Path, obj: Any) -> None:
    """``obj`` as indented JSON into ``path``, atomically."""
    from rllib_ff.run_folder import atomic_write_text

    atomic_write_text(path, json.dumps(obj, indent=2) + "\n")


def check_run_spec(plan: Plan, env: str, method: str, seed: int, out: Path) -> None:
    """``ValueError`` if ``out`` holds a ``run.json`` of another run than ``plan``'s (env, method, seed)."""
    spec = plan.run_spec(env, method, seed)
    spec_path = out / RUN_SPEC
    if spec_path.exists():
        recorded = json.loads(spec_path.read_text())
        if recorded != json.loads(json.dumps(spec)):
            raise ValueError(
                f"{out} holds a run with another spec ({spec_path}: {recorded}) than plan {plan.source} asks for "
                f"({spec}): give the plan another name or --out, or delete that run"
            )


def final_eval(plan: Plan, out: Path) -> dict[str, Any] | None:
    """The run's ``final_eval.json`` if it holds the plan's final evaluation (episodes and seed), else None;
    a damaged one is a ``ValueError`` naming the file (:func:`~rllib_ff.benchmark.report.read_final_eval`)."""
    from rllib_ff.benchmark.report import read_final_eval

    path = out / FINAL_EVAL
    if not path.exists():
        return None
    done = read_final_eval(path)
    ev = plan.evaluation
    return done if done.get("episodes") == ev.episodes and done.get("seed") == ev.seed else None


def final_eval_complete(done: dict[str, Any] | None, method: str) -> bool:
    """Whether a run's final evaluation ``done`` (:func:`final_eval`) holds everything the report
    needs: for a method without FlickerFusion also :data:`FF_EVAL_RETURNS`."""
    from rllib_ff.configs import has_flicker_fusion

    return done is not None and (has_flicker_fusion(method) or FF_EVAL_RETURNS in done)


def run_done(plan: Plan, out: Path, method: str) -> bool:
    """Whether ``out`` holds a finished training of ``method`` and the plan's complete final
    evaluation of it (:func:`final_eval_complete`); a finished run without it is scheduled again,
    which evaluates it without training (:func:`train_run`, :func:`evaluate_run`)."""
    from rllib_ff.run_folder import is_finished

    return out.is_dir() and is_finished(out) and final_eval_complete(final_eval(plan, out), method)


def train_run(
    plan: Plan,
    env: str,
    method: str,
    seed: int,
    out: Path,
    *,
    log: Callable[[str], None],
    num_env_runners: int = 1,
    num_gpus_per_learner: float = 0,
) -> bool:
    """Train one run into ``out`` unless it holds the finished run; True if it trained.

    An unfinished run there (killed mid-training) is trained again from its start.
    ``num_env_runners`` and ``num_gpus_per_learner`` are resources, not part of the run's spec.
    """
    from rllib_ff.experiment import build_config, run
    from rllib_ff.run_folder import CHECKPOINT_DIR, is_finished

    check_run_spec(plan, env, method, seed, out)
    if is_finished(out):
        log(f"[benchmark] {env}/{method}/seed{seed}: finished run exists, not trained again")
        return False
    if (out / CHECKPOINT_DIR).is_dir():  # a run killed mid-training: start it again, from scratch
        log(f"[benchmark] {env}/{method}/seed{seed}: unfinished run (killed?), training it again from the start")
    write_json(out / RUN_SPEC, plan.run_spec(env, method, seed))
    budget = plan.budget(env)
    config = build_config(
        env,
        method,
        seed=seed,
        overrides=plan.overrides,
        num_env_runners=num_env_runners,
        num_gpus_per_learner=num_gpus_per_learner,
    ).evaluation(evaluation_duration=budget.test_episodes)
    log(f"[benchmark] {env}/{method}/seed{seed}: training {budget.total_env_steps} env steps")
    algo, _ = run(
        config,
        total_env_steps=budget.total_env_steps,
        test_interval=budget.test_interval,
        out_dir=out,
        eval_domains=EVAL_DOMAINS,
        log=log,
    )
    algo.stop()
    return True


def evaluate_run(plan: Plan, env: str, method: str, out: Path, *, log: Callable[[str], None]) -> dict[str, Any]:
    """The final evaluation of the run in ``out`` (``final_eval.json``; reused when it matches the plan).

    A run of a method without FlickerFusion is also evaluated through FlickerFusion's domain-aware
    view (its checkpoint, the same episodes and reset seeds; ``rllib_ff.evaluate(...,
    dropout={"mode": "domain_aware"})``) into :data:`FF_EVAL_RETURNS`: the evaluation-time-dropout-
    only row of the report. A matching ``final_eval.json`` without it gets it added."""
    from rllib_ff.configs import has_flicker_fusion
    from rllib_ff.evaluation import evaluate
    from rllib_ff.run_folder import CHECKPOINT_DIR

    wants_ff_eval = not has_flicker_fusion(method)
    done = final_eval(plan, out)
    if final_eval_complete(done, method):
        return done
    ev = plan.evaluation
    checkpoint = out / CHECKPOINT_DIR

    def play(**dropout: Any) -> dict[str, list[float]]:
        kwargs = {"dropout": dropout} if dropout else {}
        return {
            d: evaluate(checkpoint, env, d, episodes=ev.episodes, seed=ev.seed, **kwargs).returns for d in EVAL_DOMAINS
        }

    if done is None:
        done = {"episodes": ev.episodes, "seed": ev.seed, "returns": play()}
    if wants_ff_eval:
        done[FF_EVAL_RETURNS] = play(mode="domain_aware")
    write_json(out / FINAL_EVAL, done)
    for key in ("returns", FF_EVAL_RETURNS):
        if key in done:
            log(
                f"[benchmark] {out}: final eval {key} "
                + "  ".join(f"{d}={np.mean(r):.2f}" for d, r in done[key].items())
            )
    return done
