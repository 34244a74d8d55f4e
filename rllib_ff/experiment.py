"""One training run: config from the per-env defaults, periodic greedy evaluation, CSV, checkpoint.

``build_config(env, method, seed=..., overrides=...)`` gives a ready ``QMIXConfig`` for MPEv2
``env`` (training in-domain); ``run(config, total_env_steps=..., test_interval=..., out_dir=...)``
trains until the budget, evaluates every ``test_interval`` env steps (in-domain, greedy,
``test_episodes`` episodes), appends each evaluation to ``<out>/eval.csv`` and saves
``<out>/checkpoint`` after every evaluation (the last one kept; the final one when the budget is
reached). ``build_config`` merges a partial ``flicker_fusion`` override into the method's setting
and refuses an override that contradicts the method (``backbone``, ``flicker_fusion.enabled`` /
``mode``) or a key that is no QMIXConfig field, naming the key and the allowed ones
(:func:`rllib_ff.configs.check_overrides`). Files are written atomically (temp file / directory +
rename), so a crash, a kill or a full disk leaves the previous checkpoint intact.

Each checkpoint carries ``run_state.json`` (:data:`RUN_STATE`): the evaluation rows so far, the
env steps, the next test point, the budget, the caller's ``spec`` and ``finished``. It is the
one record of a run's progress: ``eval.csv`` is rewritten from it, and
``run(..., resume=True)`` continues from it (same budget, same ``spec``, else ``ValueError``):
the algorithm's state (weights, optimizer, env-step count and so epsilon, the target-network
clock, the env runners' episode counters; the replay only with ``store_buffer_in_checkpoints``)
comes back with RLlib's ``restore_from_path``. ``run(..., stop=fn)`` checks ``fn()`` after every
training iteration; a non-empty reason (e.g. the name of a signal) saves a checkpoint and raises
:class:`RunInterrupted`. :func:`is_finished` tells whether ``<out>`` holds a finished run.

While ``run`` writes into ``out_dir`` it holds the folder's lock, and on start and resume it
repairs what a crash while saving left (:mod:`rllib_ff.run_folder`).

A run that ends without one gradient update (its replay never held ``train_batch_size`` whole
episodes, so every evaluation is of the untrained network) warns: :class:`ZeroUpdatesWarning`
(``warnings.warn``) and the same line in its log, naming the episodes collected, the batch size and
what to change. The run state records :data:`NUM_GRADIENT_UPDATES` (the algorithm's lifetime count
when last saved).

``eval.csv`` columns: ``CSV_FIELDS`` (``eval_team_return_mean`` / ``_std``: the greedy evaluation
in the config's own env, i.e. in-domain, exactly as without ``eval_domains``), then for each
domain of ``run(..., eval_domains=...)`` (default ``("in_domain",)``)
``eval_<domain>_team_return_mean`` / ``_std``: the same greedy evaluation (same module, episodes
and reset seeds) in that MPEv2 domain, so OOD reward curves come out of one training run. The
in-domain column reuses the in-domain evaluation when the config trains in-domain.

The rows ``run`` returns (and hands to ``on_evaluation``) also carry :data:`ROW_ONLY_FIELDS`, not
written to ``eval.csv``: ``num_gradient_updates`` (lifetime gradient updates at that evaluation) and
``td_loss`` (the last update's TD loss, NaN before the first), so a caller such as a sweep trial can
tell a run that learned from one that only sampled even where their greedy returns coincide.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import sys
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import mpev2
from ray.rllib.utils.metrics import ALL_MODULES, LEARNER_RESULTS

from rllib_ff.checkpoints import restore_algorithm
from rllib_ff.configs import (
    FLICKER_FUSION,
    METHODS,
    REFIL_KEY,
    RUNNER_KEYS,
    check_method,
    check_overrides,
    load_defaults,
    training_overrides,
)
from rllib_ff.logs import progress_text
from rllib_ff.metrics import (
    ENV_STEPS,
    EVAL_RETURN,
    EVAL_RETURN_STD,
    ITERATION,
    NUM_GRADIENT_UPDATES,  # also a RUN_STATE field (0 at the end: ZeroUpdatesWarning)
    TRAIN_RETURN,
    WALL_S,
    eval_return,
    eval_return_std,
)
from rllib_ff.metrics import EPSILON as EPSILON_COL
from rllib_ff.qmix.constants import (
    EPSILON,
    LOSS,
    NUM_GRADIENT_UPDATES_LIFETIME,
    Q_TOT_MEAN,
    REFIL_IM_LOSS,
    REPLAY_EPISODES,
    TARGET_MEAN,
    TD_LOSS,
    TEAM_RETURN_MEAN,
    TEAM_RETURN_STD,
)
from rllib_ff.qmix.qmix import QMIXConfig
from rllib_ff.run_folder import (  # re-exported: their home was this module
    CHECKPOINT_DIR,
    EVAL_CSV,
    atomic_write_text,
    lock_out_dir,
    read_run_state,
    recover_checkpoint,
    save_checkpoint,
)

CSV_FIELDS = (ENV_STEPS, ITERATION, WALL_S, EVAL_RETURN, EVAL_RETURN_STD, TRAIN_RETURN, EPSILON_COL)
#: Keys of every evaluation row that ``eval.csv`` leaves out (see the module docstring): the row's
#: lifetime gradient updates and the last update's TD loss.
ROW_ONLY_FIELDS = (NUM_GRADIENT_UPDATES, TD_LOSS)
#: FlickerFusion settings that define a method (``METHODS``): an override may not contradict them.
METHOD_FF_KEYS = ("enabled", "mode")
#: Training is always in-domain: ``run`` evaluates this domain unless told otherwise.
DEFAULT_EVAL_DOMAINS = ("in_domain",)


def domain_columns(domain: str) -> tuple[str, str]:
    """``eval.csv`` columns of the periodic greedy evaluation in ``domain``: (mean, std)."""
    return eval_return(domain), eval_return_std(domain)


def check_eval_domains(eval_domains: Sequence[str]) -> tuple[str, ...]:
    """``eval_domains`` as a tuple; ``ValueError`` unless it is a non-empty, duplicate-free
    sequence of ``mpev2.DOMAINS``."""
    allowed = list(mpev2.DOMAINS)
    if isinstance(eval_domains, str) or not isinstance(eval_domains, Sequence) or not eval_domains:
        raise ValueError(f"eval_domains must be a non-empty sequence of domains from {allowed}, got {eval_domains!r}")
    unknown = [d for d in eval_domains if d not in mpev2.DOMAINS]
    if unknown:
        raise ValueError(f"eval_domains: unknown domain(s) {unknown}; allowed: {allowed}")
    if len(set(eval_domains)) != len(eval_domains):
        raise ValueError(f"eval_domains lists a domain twice: {list(eval_domains)}")
    return tuple(eval_domains)


def csv_fields(eval_domains: Sequence[str] = DEFAULT_EVAL_DOMAINS) -> tuple[str, ...]:
    """Columns of ``eval.csv`` for ``run(..., eval_domains=eval_domains)``."""
    return CSV_FIELDS + tuple(c for d in eval_domains for c in domain_columns(d))


def _contradiction(field: str, given: Any, method: str, own: Any) -> ValueError:
    return ValueError(
        f"override {field}={given!r} contradicts method {method!r}, which sets {own!r}: "
        f"choose the method instead (allowed: {list(METHODS)})"
    )


def build_config(
    env: str,
    method: str,
    *,
    seed: int = 0,
    overrides: Mapping[str, Any] | None = None,
    num_env_runners: int = 1,
    num_gpus_per_learner: float = 0,
) -> QMIXConfig:
    """QMIXConfig for MPEv2 ``env`` and ``method`` (``rllib_ff.configs.METHODS``).

    ``num_gpus_per_learner`` is RLlib's: the (one, local) learner trains on a GPU when it is > 0
    (fractions share a GPU between trials); a resource choice, not a setting of the method.
    """
    import rllib_ff  # noqa: F401 - registers the mpev2/<env> ids

    overrides = check_overrides(method, overrides)
    defaults = training_overrides(env, method)
    given_ff = dict(overrides.pop(FLICKER_FUSION, None) or {})
    method_ff = {"enabled": False, **dict(check_method(method).get(FLICKER_FUSION) or {})}
    fixed = {"backbone": (defaults["backbone"], overrides.get("backbone"))}
    fixed.update({f"{FLICKER_FUSION}.{k}": (method_ff.get(k), given_ff.get(k)) for k in METHOD_FF_KEYS})
    for field, (own, given) in fixed.items():
        if given is not None and own is not None and given != own:
            raise _contradiction(field, given, method, own)
    # REFIL on or off defines the method (refil vs qmix_attention); its weight may be varied.
    if REFIL_KEY in overrides:
        own_lam, given_lam = defaults.get(REFIL_KEY), overrides[REFIL_KEY]
        if (own_lam is None) != (given_lam is None):
            raise _contradiction(REFIL_KEY, given_lam, method, own_lam)
    # A partial flicker_fusion override refines the method's setting instead of replacing it.
    ff = {**dict(defaults.pop(FLICKER_FUSION, None) or {}), **given_ff}
    values = {**defaults, **overrides}
    runner = {k: values.pop(k) for k in RUNNER_KEYS if k in values}
    test_episodes = load_defaults(env)["budget"].get("test_episodes", 15)
    return (
        QMIXConfig()
        .environment(f"mpev2/{env}", env_config={"domain": "in_domain"})
        .env_runners(num_env_runners=num_env_runners, **runner)
        .learners(num_gpus_per_learner=num_gpus_per_learner)
        .training(**values)
        .flicker_fusion(**ff)
        .evaluation(evaluation_duration=test_episodes)
        .debugging(seed=seed)
    )


def init_ray(*, num_cpus: int | None = 2) -> bool:
    """Join the Ray cluster at ``RAY_ADDRESS`` if set, else start a local Ray with ``num_cpus``.

    Does nothing when Ray already runs in this process; returns whether this call started it
    (so the caller knows whether to ``ray.shutdown()``).
    """
    import ray

    if ray.is_initialized():
        return False
    if os.environ.get("RAY_ADDRESS"):
        ray.init(include_dashboard=False)  # ray.init reads RAY_ADDRESS itself
    else:
        # address="local": never join a cluster that `ray start` left in /tmp/ray/ray_current_cluster
        # unasked (ray.init's default), which would also refuse num_cpus.
        ray.init(address="local", num_cpus=num_cpus, include_dashboard=False)
    return True


def _rows_to_csv(rows: list[dict[str, Any]], fields: Sequence[str] = CSV_FIELDS) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(fields), extrasaction="ignore")  # ROW_ONLY_FIELDS stay out
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


class RunInterrupted(Exception):
    """``run(..., stop=...)`` stopped early; the run is saved in ``checkpoint`` at ``env_steps``."""

    def __init__(self, reason: str, *, env_steps: int, checkpoint: Path | None) -> None:
        where = f"; checkpoint: {checkpoint}" if checkpoint is not None else " (no out_dir: nothing saved)"
        super().__init__(f"run interrupted ({reason}) at {env_steps} env steps{where}")
        self.reason, self.env_steps, self.checkpoint = reason, env_steps, checkpoint


class ZeroUpdatesWarning(UserWarning):
    """A run reached its budget without one gradient update: its evaluations are of the untrained network."""


def zero_updates_message(*, env_steps: int, episodes: int, train_batch_size: int) -> str:
    """Why a run of ``env_steps`` did no gradient update, and what to change (:class:`ZeroUpdatesWarning`).

    ``episodes``: whole episodes in the replay at the end (fewer than ``train_batch_size``).
    """
    if episodes > 0:
        per_episode = env_steps / episodes
        need = f"about {int(per_episode * train_batch_size) + 1} env steps at this run's {per_episode:.0f} per episode"
    else:
        need = "more env steps than one episode per parallel env"
    return (
        f"the run ended at {env_steps} env steps with 0 gradient updates: the replay held {episodes} whole "
        f"episodes, fewer than train_batch_size={train_batch_size} (episodes per update), so every evaluation "
        f"is of the untrained network. Give it a larger budget (one batch needs {need}) or a smaller "
        "train_batch_size"
    )


def run(
    config: QMIXConfig,
    *,
    total_env_steps: int,
    test_interval: int,
    out_dir: str | os.PathLike | None = None,
    log: Callable[[str], None] | None = None,
    algo: Any = None,
    eval_domains: Sequence[str] = DEFAULT_EVAL_DOMAINS,
    resume: bool = False,
    spec: Mapping[str, Any] | None = None,
    stop: Callable[[], str | None] | None = None,
    on_evaluation: Callable[[Mapping[str, Any], Path | None], None] | None = None,
    evaluate_at_start: bool = True,
) -> tuple[Any, list[dict[str, Any]]]:
    """Train to ``total_env_steps``; returns ``(algo, eval rows)``. See the module docstring.

    The one training loop of the project: ``scripts/train.py``, the benchmark and every sweep
    trial (``rllib_ff.sweep``) run it.

    Args:
        eval_domains: MPEv2 domains evaluated at every test interval (``eval_<domain>_*`` columns).
        resume: continue the run saved in ``<out_dir>/checkpoint`` (it must exist and have the same
            budget, eval domains and ``spec``); without it a run starts from scratch.
        spec: JSON-able description of the run (e.g. the command's arguments), stored with every
            checkpoint and compared on ``resume``.
        stop: called after every training iteration; a non-empty reason saves a checkpoint and
            raises :class:`RunInterrupted`.
        on_evaluation: called with every new evaluation row and the checkpoint written with it
            (None without ``out_dir``), after both are on disk (a sweep trial reports them to Tune).
        evaluate_at_start: also evaluate the untrained module at env step 0 (a sweep trial, which
            reports only trained points, turns it off).
    """
    if total_env_steps <= 0 or test_interval <= 0:
        raise ValueError(f"total_env_steps and test_interval must be positive, got {total_env_steps}, {test_interval}")
    eval_domains = check_eval_domains(eval_domains)
    fields = csv_fields(eval_domains)
    trains_in_domain = (config.env_config or {}).get("domain", "in_domain") == "in_domain"
    log = log or (lambda s: print(s, file=sys.stderr, flush=True))
    out = Path(out_dir) if out_dir is not None else None
    budget = {"total_env_steps": total_env_steps, "test_interval": test_interval, "eval_domains": list(eval_domains)}
    spec = json.loads(json.dumps(spec)) if spec is not None else None  # as it reads back from JSON
    with lock_out_dir(out) if out is not None else contextlib.nullcontext():
        if out is not None:
            recover_checkpoint(out, log=log)
        saved = _resumable_state(out, budget, spec) if resume else None
        algo = algo or config.build_algo()
        rows: list[dict[str, Any]] = []
        steps, next_test, wall0 = 0, 0, 0.0
        updates, episodes = 0, 0
        if saved is not None:
            updates = int(saved.get(NUM_GRADIENT_UPDATES, 0))
            restore_algorithm(algo, out / CHECKPOINT_DIR)  # an unreadable file: ValueError naming it
            rows, steps, next_test, wall0 = saved["rows"], saved["env_steps"], saved["next_test"], saved["wall_s"]
            log(f"resumed {out / CHECKPOINT_DIR} at {steps} env steps ({len(rows)} evaluations done)")
            atomic_write_text(out / EVAL_CSV, _rows_to_csv(rows, fields))
            if saved["finished"]:
                return algo, rows
        start = time.time() - wall0
        last_print = 0.0
        since = (wall0, steps)  # a resumed run's rate counts from where it resumed

        def checkpoint(*, finished: bool) -> None:
            if out is None:
                return
            state = {
                **budget,
                "spec": spec,
                "rows": rows,
                "env_steps": steps,
                "next_test": next_test,
                NUM_GRADIENT_UPDATES: updates,
                "wall_s": round(time.time() - start, 1),
                "finished": finished,
            }
            save_checkpoint(algo, out / CHECKPOINT_DIR, run_state=state)

        def evaluate(iteration: int, train_result: Mapping[str, Any]) -> None:
            ev = algo.evaluate()["env_runners"]
            per_domain = {}
            for domain in eval_domains:
                if domain == "in_domain" and trains_in_domain:
                    per_domain[domain] = ev  # the same module, episodes and seeds: no need to run it twice
                else:
                    per_domain[domain] = algo.evaluate(domain=domain)["env_runners"]
            row = {
                ENV_STEPS: steps,
                ITERATION: iteration,
                WALL_S: round(time.time() - start, 1),
                EVAL_RETURN: ev[TEAM_RETURN_MEAN],
                EVAL_RETURN_STD: ev[TEAM_RETURN_STD],
                TRAIN_RETURN: train_result.get(TEAM_RETURN_MEAN, float("nan")),
                EPSILON_COL: train_result.get(EPSILON, float("nan")),
                NUM_GRADIENT_UPDATES: updates,
                TD_LOSS: float(_learner_results(train_result).get(TD_LOSS, float("nan"))),
            }
            for domain, res in per_domain.items():
                mean_col, std_col = domain_columns(domain)
                row[mean_col], row[std_col] = res[TEAM_RETURN_MEAN], res[TEAM_RETURN_STD]
            rows.append(row)
            line = f"[eval] env_steps={steps}/{total_env_steps} team_return={ev[TEAM_RETURN_MEAN]:.2f}"
            line += f" +- {ev[TEAM_RETURN_STD]:.2f}"
            others = [d for d in eval_domains if d != "in_domain" or not trains_in_domain]
            if others:
                line += "  " + "  ".join(f"{d}={per_domain[d][TEAM_RETURN_MEAN]:.2f}" for d in others)
            if steps:
                line += f"  updates={updates} td_loss={row[TD_LOSS]:.4g}"  # did it learn, not only sample
                line += "  (" + progress(time.time() - start) + ")"
            log(line)

        def progress(now: float) -> str:
            return progress_text(
                elapsed_s=now, done=steps, total=total_env_steps, since_s=since[0], since_done=since[1]
            )

        def after_evaluation() -> None:
            # Checkpoint first, then the CSV: the checkpoint's rows are the record a resume trusts.
            checkpoint(finished=steps >= total_env_steps)
            if out is not None:
                atomic_write_text(out / EVAL_CSV, _rows_to_csv(rows, fields))
            if on_evaluation is not None:
                on_evaluation(rows[-1], None if out is None else out / CHECKPOINT_DIR)

        result: Mapping[str, Any] = {}
        if saved is None:
            next_test = test_interval
            if evaluate_at_start:
                evaluate(0, result)
                after_evaluation()
        while steps < total_env_steps:
            result = algo.train()
            steps = int(result["env_runners"]["num_env_steps_sampled_lifetime"])
            updates = max(updates, int(result.get(NUM_GRADIENT_UPDATES_LIFETIME, 0)))
            episodes = int(result.get(REPLAY_EPISODES, episodes))
            now = time.time() - start
            if now - last_print >= 5.0 or steps >= total_env_steps:
                last_print = now
                train_return = result.get(TEAM_RETURN_MEAN, float("nan"))
                log(
                    f"iter {result['training_iteration']:4d}  env_steps {steps:8d}/{total_env_steps}  "
                    f"{progress(now)}  train team_return {train_return:9.2f}  "
                    f"epsilon {result.get(EPSILON, float('nan')):.3f}{_learner_summary(result)}"
                )
            evaluated = steps >= next_test or steps >= total_env_steps
            if evaluated:
                evaluate(result["training_iteration"], result)
                while next_test <= steps:  # one row per interval reached, however far one iteration went
                    next_test += test_interval
                after_evaluation()
            if steps < total_env_steps and stop is not None and (reason := stop()):
                if not evaluated:
                    checkpoint(finished=False)
                raise RunInterrupted(reason, env_steps=steps, checkpoint=None if out is None else out / CHECKPOINT_DIR)
        if updates == 0:
            message = zero_updates_message(
                env_steps=steps, episodes=episodes, train_batch_size=int(config.train_batch_size)
            )
            where = f"{out}: " if out is not None else ""
            log(f"WARNING: {where}{message}")
            warnings.warn(where + message, ZeroUpdatesWarning, stacklevel=2)
        if out is not None:
            log(f"checkpoint: {out / CHECKPOINT_DIR}")
        return algo, rows


#: Learner metrics of the progress line, in its order (absent ones, e.g. before the first update, left out).
PROGRESS_LEARNER_METRICS = (LOSS, TD_LOSS, REFIL_IM_LOSS, Q_TOT_MEAN, TARGET_MEAN)


def _learner_results(result: Mapping[str, Any]) -> Mapping[str, Any]:
    """An iteration's learner results over all modules (the last update's values; empty before the first)."""
    return result.get(LEARNER_RESULTS, {}).get(ALL_MODULES, {})


def _learner_summary(result: Mapping[str, Any]) -> str:
    """``"  loss 0.512  td_loss 0.512  q_tot_mean -0.210 ..."`` from an iteration's learner results
    (the last update's values), or ``""`` before the first update: a diverging value function
    shows here long before the evaluation returns fall."""
    learner = _learner_results(result)
    return "".join(f"  {k} {float(learner[k]):.3f}" for k in PROGRESS_LEARNER_METRICS if k in learner)


def _resumable_state(out: Path | None, budget: Mapping[str, Any], spec: Any) -> dict[str, Any]:
    """The run state to resume from ``out``; ``ValueError`` saying why it cannot be resumed."""
    if out is None:
        raise ValueError("run(resume=True) needs out_dir (the folder of the run to continue)")
    state = read_run_state(out)
    if state is None:
        raise ValueError(f"nothing to resume: {out / CHECKPOINT_DIR} does not exist")
    recorded = {k: state.get(k) for k in (*budget, "spec")}
    wanted = {**budget, "spec": spec}
    diff = sorted(k for k in wanted if recorded[k] != wanted[k])
    if diff:
        details = "; ".join(f"{k}: saved {recorded[k]!r}, now {wanted[k]!r}" for k in diff)
        raise ValueError(f"cannot resume {out}: the run was started with another configuration ({details})")
    state.setdefault("wall_s", 0.0)
    return state
