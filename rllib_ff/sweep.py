"""Ray Tune sweeps of one (env, method) sweep config (``tune_configs/<env>/<method>.yaml``).

``make_tuner(cfg, storage=..., name=...)`` builds a :class:`ray.tune.Tuner` over
:func:`qmix_trial`; ``restore_tuner(path)`` continues an interrupted sweep.

A trial (:func:`qmix_trial`):

- builds ``build_config(env, method, seed=seed, overrides={**fixed, **sampled})`` (the per-env
  defaults, then the sweep's fixed values, then the trial's sampled point), trains in-domain with
  the project's one training loop, ``rllib_ff.experiment.run``;
- every ``budget.test_interval`` env steps (and at the end) evaluates greedily on each domain the
  metric needs (in-domain by default: OOD stays unseen while tuning) and makes one Tune report with
  the metrics in :data:`REPORT_KEYS` plus ``eval_<domain>_team_return_mean`` and the run's
  checkpoint (the algorithm and ``run_state.json``, so a restored trial continues where it
  stopped, with its replay buffer re-filled by sampling);
- stops at ``budget.total_env_steps`` env steps. A trial whose checkpoint already reached the
  budget reports that checkpoint's metrics again and returns without training.

Resources (:func:`trial_resources`): one trial = the trial process (learner, 1 CPU, and
``num_gpus_per_learner`` GPUs: RLlib's ``num_gpus_per_learner``, the learner then trains on the
GPU) + ``num_env_runners`` env runners (1 CPU each), requested as one placement group, so on a Ray
cluster (``RAY_ADDRESS``) Tune runs as many trials at once as the nodes fit and places them on any
node; the benchmark's trials (:mod:`rllib_ff.benchmark.trials`) request the same. A restored sweep
must be given the same two numbers (its trials' configs keep the first ones). Failures are retried
(``FailureConfig(max_failures=...)``) from the trial's latest checkpoint. Resuming (``--resume``)
keeps the trials Tune's saved experiment state records as finished and continues the others from
the checkpoint recorded there; Tune saves that state at least every 10 s and after every
``num_to_keep`` (2) checkpoints of a trial, so a driver killed between two saves redoes at most
the intervals reported since the last save. Logs: Tune's CSV
(``progress.csv``), JSON and TensorBoard files per trial under ``<storage>/<name>/``.

Console: each trial prints its evaluations, prefixed with the trial's name, with elapsed time,
env steps/s and the ETA to its budget (:func:`rllib_ff.logs.progress_text`); Tune's own console
output is ``verbose=0`` by default (Ray 2.60's output engine ignores a ``ProgressReporter`` and at
``verbose=1`` prints every trial's whole config and result dict; ``make_tuner(verbose=1 | 2)``
brings it back). :func:`format_summary` is the ranked table printed at the end.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from rllib_ff.configs import SweepConfig
from rllib_ff.metrics import ENV_STEPS, EVAL_RETURN, NODE_ID, NUM_GRADIENT_UPDATES, TRAIN_RETURN, eval_return
from rllib_ff.qmix.constants import TD_LOSS

#: Key of the trial's fixed context inside Tune's ``param_space``.
SWEEP_CONTEXT = "sweep"
#: Keys every report carries (besides ``eval_<domain>_team_return_mean``); EVAL_RETURN is the
#: in-domain greedy return (= ``eval_in_domain_team_return_mean``); NUM_GRADIENT_UPDATES and TD_LOSS
#: are the run's lifetime gradient updates and its last update's TD loss at that report.
REPORT_KEYS = (ENV_STEPS, TRAIN_RETURN, EVAL_RETURN, NUM_GRADIENT_UPDATES, TD_LOSS, NODE_ID)
#: The columns of :func:`format_summary` after the sampled parameters, each with its header: the
#: learning signals beside the metric tell a trial that learned from one that did not, also where
#: tiny (``--smoke``) trials' greedy returns coincide (two untrained or collapsed policies).
SUMMARY_COLUMNS = {
    ENV_STEPS: ENV_STEPS,
    NUM_GRADIENT_UPDATES: "updates",
    TD_LOSS: TD_LOSS,
    TRAIN_RETURN: "train_return",
}
#: Status of a trial that stopped before its budget without an error (e.g. an interrupted sweep).
UNFINISHED = "unfinished"

#: ``--smoke``: a budget and fixed values small enough to check the whole pipeline in a minute;
#: :func:`smoke_config` raises the budget where a trial's first report would come before its first
#: gradient update (:func:`first_update_env_steps`).
SMOKE_BUDGET = {"total_env_steps": 800, "test_interval": 400, "test_episodes": 2}
SMOKE_FIXED = {
    "rnn_input_dim": 16,
    "rnn_hidden_dim": 16,
    "num_envs_per_env_runner": 2,
    "train_batch_size": 2,
    "mixing_embed_dim": 8,
    "hypernet_embed_dim": 16,
    "replay_buffer_config": {"capacity": 100},
    "epsilon": [[0, 1.0], [400, 0.05]],
}
SMOKE_SAMPLES = 2


def eval_key(domain: str) -> str:
    """The report key of the greedy evaluation in ``domain`` (:func:`rllib_ff.metrics.eval_return`)."""
    return eval_return(domain)


def _extreme(cfg: SweepConfig, key: str, *, largest: bool) -> int:
    """The largest (or smallest) value ``key`` takes in ``cfg``'s trials: over its search-space
    values (a range's bound), else its fixed value, else the env's default."""
    from rllib_ff.configs import training_overrides

    if key in cfg.search_space:
        ((name, args),) = cfg.search_space[key].items()
        values = list(args) if name in ("grid", "choice") else [args[0], args[1] - (name == "randint")]
        return int(max(values) if largest else min(values))
    return int(cfg.fixed[key] if key in cfg.fixed else training_overrides(cfg.env, cfg.method)[key])


def first_update_env_steps(cfg: SweepConfig) -> int:
    """Env steps by which every trial of ``cfg`` has done its first gradient update (one env runner).

    QMIX updates once its replay holds ``train_batch_size`` whole episodes; an env runner adds
    ``num_envs_per_env_runner`` episodes of at most the env's ``t_max`` steps per iteration, so this
    is ``ceil(train_batch_size / num_envs) * num_envs * t_max`` for the trial that needs the most
    (largest batch, fewest envs). More env runners only get there sooner.
    """
    from mpev2.scenarios import SCENARIOS

    batch = _extreme(cfg, "train_batch_size", largest=True)
    envs = _extreme(cfg, "num_envs_per_env_runner", largest=False)
    return -(-batch // envs) * envs * int(SCENARIOS[cfg.env].t_max)


def smoke_config(cfg: SweepConfig) -> SweepConfig:
    """``cfg`` with the tiny :data:`SMOKE_BUDGET` / :data:`SMOKE_FIXED` and :data:`SMOKE_SAMPLES` trials.

    The test interval is at least :func:`first_update_env_steps` (the budget two intervals), so every
    trial's first report follows a gradient update: its score is a trained network's, not the
    untrained one's that every trial would share.
    """
    from dataclasses import replace

    fixed = {**cfg.fixed, **{k: v for k, v in SMOKE_FIXED.items() if k not in cfg.search_space}}
    smoke = replace(cfg, fixed=fixed, num_samples=min(cfg.num_samples, SMOKE_SAMPLES))
    interval = max(SMOKE_BUDGET["test_interval"], first_update_env_steps(smoke))
    budget = {
        **SMOKE_BUDGET,
        "test_interval": interval,
        "total_env_steps": max(SMOKE_BUDGET["total_env_steps"], 2 * interval),
    }
    return replace(smoke, budget=budget)


def trial_context(
    cfg: SweepConfig, *, seed: int, num_env_runners: int, num_gpus_per_learner: float = 0
) -> dict[str, Any]:
    """The JSON-able part of a trial's parameters that every trial shares."""
    return {
        "env": cfg.env,
        "method": cfg.method,
        "seed": int(seed),
        "num_env_runners": int(num_env_runners),
        "num_gpus_per_learner": float(num_gpus_per_learner),
        "budget": dict(cfg.budget),
        "fixed": dict(cfg.fixed),
        "eval_domains": list(cfg.eval_domains()),
        "search_keys": sorted(cfg.search_space),
    }


def trial_metrics(row: Mapping[str, Any], eval_domains: Sequence[str]) -> dict[str, Any]:
    """The Tune report of one evaluation row of ``rllib_ff.experiment.run``."""
    import ray

    metrics = {
        ENV_STEPS: int(row[ENV_STEPS]),
        TRAIN_RETURN: float(row[TRAIN_RETURN]),
        NUM_GRADIENT_UPDATES: int(row.get(NUM_GRADIENT_UPDATES, 0)),  # absent in rows saved before the field
        TD_LOSS: float(row.get(TD_LOSS, float("nan"))),
        NODE_ID: ray.get_runtime_context().get_node_id(),  # where the trial ran (cluster tests)
    }
    metrics.update({eval_key(d): float(row[eval_key(d)]) for d in eval_domains})
    metrics[EVAL_RETURN] = float(row[EVAL_RETURN])
    return metrics


def qmix_trial(params: Mapping[str, Any]) -> None:
    """Tune function trainable: one QMIX training run (see the module docstring)."""
    from ray import tune

    from rllib_ff.experiment import build_config, run
    from rllib_ff.run_folder import CHECKPOINT_DIR

    ctx = params[SWEEP_CONTEXT]
    sampled = {k: params[k] for k in ctx["search_keys"]}
    budget = ctx["budget"]
    overrides = {**ctx["fixed"], **sampled}
    config = build_config(
        ctx["env"],
        ctx["method"],
        seed=ctx["seed"],
        overrides=overrides,
        num_env_runners=ctx["num_env_runners"],
        num_gpus_per_learner=ctx.get("num_gpus_per_learner", 0),  # absent in sweeps saved before the option
    )
    config = config.evaluation(evaluation_duration=budget["test_episodes"])
    out = Path(tempfile.mkdtemp(prefix="qmix_trial_"))  # the run's folder; Tune keeps the copies it reports
    try:
        checkpoint = tune.get_checkpoint()
        if checkpoint is not None:  # a restored trial: continue the run saved in its latest report
            with checkpoint.as_directory() as d:
                shutil.copytree(d, out / CHECKPOINT_DIR)
        reported = []

        def report(row: Mapping[str, Any], saved: Path | None) -> None:
            tune.report(trial_metrics(row, ctx["eval_domains"]), checkpoint=tune.Checkpoint.from_directory(saved))
            reported.append(row)

        algo, rows = run(
            config,
            total_env_steps=budget["total_env_steps"],
            test_interval=budget["test_interval"],
            out_dir=out,
            eval_domains=ctx["eval_domains"],
            resume=checkpoint is not None,
            on_evaluation=report,
            evaluate_at_start=False,
            log=_trial_log(tune.get_context().get_trial_name() or "trial"),
        )
        algo.stop()
        if not reported and rows:  # finished before an interruption: report its last point again
            tune.report(trial_metrics(rows[-1], ctx["eval_domains"]))
    finally:
        shutil.rmtree(out, ignore_errors=True)


def _trial_log(name: str) -> Any:
    """A trial's log: its evaluation lines (not every iteration's), prefixed with ``name``, to stderr."""
    import sys

    def log(line: str) -> None:
        if not line.startswith("iter "):
            print(f"[{name}] {line}", file=sys.stderr, flush=True)

    return log


def trial_resources(*, num_env_runners: int, num_gpus_per_learner: float = 0) -> Any:
    """One placement group per trial: the trial (learner: 1 CPU, plus ``num_gpus_per_learner`` GPUs)
    and its env runners (1 CPU each)."""
    from ray import tune

    learner = {"CPU": 1, **({"GPU": float(num_gpus_per_learner)} if num_gpus_per_learner else {})}
    bundles = [learner] + [{"CPU": 1}] * num_env_runners
    return tune.PlacementGroupFactory(bundles, strategy="PACK")


def _trainable(num_env_runners: int, num_gpus_per_learner: float) -> Any:
    from ray import tune

    resources = trial_resources(num_env_runners=num_env_runners, num_gpus_per_learner=num_gpus_per_learner)
    return tune.with_resources(qmix_trial, resources)


def _run_config(cfg: SweepConfig, *, storage: str | os.PathLike, name: str, max_failures: int, verbose: int) -> Any:
    from ray import tune
    from ray.tune.logger import CSVLoggerCallback, JsonLoggerCallback, TBXLoggerCallback

    return tune.RunConfig(
        name=name,
        storage_path=str(Path(storage).resolve()),
        failure_config=tune.FailureConfig(max_failures=max_failures),
        checkpoint_config=tune.CheckpointConfig(num_to_keep=2),
        callbacks=[CSVLoggerCallback(), JsonLoggerCallback(), TBXLoggerCallback()],
        verbose=verbose,  # 0: the trials' own lines only (see the module docstring)
    )


def make_tuner(
    cfg: SweepConfig,
    *,
    storage: str | os.PathLike,
    name: str,
    seed: int = 0,
    num_env_runners: int = 1,
    num_gpus_per_learner: float = 0,
    max_failures: int = 2,
    max_concurrent_trials: int | None = None,
    verbose: int = 0,
) -> Any:
    """A Tuner for ``cfg``: ``num_samples`` trials of :func:`qmix_trial` (see the module docstring)."""
    from ray import tune

    ctx = trial_context(cfg, seed=seed, num_env_runners=num_env_runners, num_gpus_per_learner=num_gpus_per_learner)
    param_space = {**cfg.param_space(), SWEEP_CONTEXT: ctx}
    return tune.Tuner(
        _trainable(num_env_runners, num_gpus_per_learner),
        param_space=param_space,
        tune_config=tune.TuneConfig(
            metric=cfg.metric,
            mode=cfg.mode,
            num_samples=cfg.num_samples,
            max_concurrent_trials=max_concurrent_trials,
        ),
        run_config=_run_config(cfg, storage=storage, name=name, max_failures=max_failures, verbose=verbose),
    )


def restore_tuner(path: str | os.PathLike, *, num_env_runners: int = 1, num_gpus_per_learner: float = 0) -> Any:
    """Continue the sweep stored at ``path``: finished trials are kept, unfinished ones resume from
    their latest checkpoint, errored ones too (``resume_errored``)."""
    from ray import tune

    return tune.Tuner.restore(
        str(Path(path).resolve()),
        trainable=_trainable(num_env_runners, num_gpus_per_learner),
        resume_unfinished=True,
        resume_errored=True,
    )


def check_resources(*, num_env_runners: int, num_gpus_per_learner: float = 0) -> None:
    """``ValueError`` if the running Ray cluster cannot place even one trial (it would wait forever)."""
    import ray

    need = 1 + num_env_runners
    resources = ray.cluster_resources()
    have = resources.get("CPU", 0.0)
    if have < need:
        raise ValueError(
            f"each trial needs {need} CPUs (1 for the trial's learner + {num_env_runners} env runner(s), one "
            f"placement group) but the Ray cluster has {have:g}: give Ray more CPUs (--num-cpus) or use fewer "
            "--num-env-runners"
        )
    gpus = resources.get("GPU", 0.0)
    if gpus < num_gpus_per_learner:
        raise ValueError(
            f"each trial's learner needs {num_gpus_per_learner:g} GPU(s) (--num-gpus-per-learner) but the Ray "
            f"cluster has {gpus:g}: use --num-gpus-per-learner 0 (the CPU) or a cluster with GPUs"
        )


def trial_status(row: Mapping[str, Any], cfg: SweepConfig) -> str:
    """``"ok"`` for a trial that reached the budget, else why not (its error, or ``unfinished``)."""
    if row["error"]:
        return row["error"]
    steps = row[ENV_STEPS] or 0
    return "ok" if steps >= cfg.budget["total_env_steps"] else UNFINISHED


def summarize(results: Any, cfg: SweepConfig) -> list[dict[str, Any]]:
    """One row per trial: its sampled parameters, final metrics and status (:func:`trial_status`),
    best first."""
    rows = []
    for r in results:
        params = {k: r.config.get(k) for k in sorted(cfg.search_space)}
        metrics = r.metrics or {}
        row = {
            **params,
            **{key: metrics.get(key) for key in SUMMARY_COLUMNS},
            cfg.metric: metrics.get(cfg.metric),
            "error": None if r.error is None else type(r.error).__name__,
            "path": r.path,
        }
        row["status"] = trial_status(row, cfg)
        rows.append(row)
    sign = -1.0 if cfg.mode == "max" else 1.0
    rows.sort(key=lambda row: (row[cfg.metric] is None, sign * (row[cfg.metric] or 0.0)))
    return rows


def _cell(value: Any, spec: str = ".4g") -> str:
    """A summary cell: a number in ``spec`` (4 significant digits: a TD loss of 0.0012 stays
    readable), a missing one as ``nan``."""
    if value is None:
        return "nan"
    return format(value, spec) if isinstance(value, float) else str(value)


def format_summary(rows: Sequence[Mapping[str, Any]], cfg: SweepConfig) -> list[str]:
    """The ranked trials as text lines: a header, then one line per trial (:func:`summarize`'s rows).

    Columns: the sampled parameters, :data:`SUMMARY_COLUMNS` (env steps, gradient updates, last TD
    loss, train return), the metric and the status. Each column is as wide as its longest entry
    (header or value) and columns are two spaces apart, so long names (``rnn_hidden_dim``) never run
    into their neighbours.
    """
    keys = sorted(cfg.search_space)
    header = [*keys, *SUMMARY_COLUMNS.values(), "metric", "status"]
    table = [header]
    for r in rows:
        signals = [_cell(r.get(key)) for key in SUMMARY_COLUMNS]
        table.append([*(str(r[k]) for k in keys), *signals, _cell(r[cfg.metric], ".2f"), str(r["status"])])
    widths = [max(len(line[j]) for line in table) for j in range(len(header))]
    return ["  ".join(cell.rjust(w) for cell, w in zip(line, widths)).rstrip() for line in table]
