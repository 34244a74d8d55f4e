"""A plan's runs as Ray Tune trials, as many at once as the Ray cluster fits: :func:`run_benchmark`.

``run_benchmark(plan, out_root, storage=...)`` (needs ``ray.init``: a local Ray, or the cluster
at ``RAY_ADDRESS``):

1. **Plan.** For every ``(env, method, seed)`` of ``plan.runs()``: its folder in the output,
   ``<out_root>/<name>/runs/<env>/<method>/seed<k>/`` (:func:`~rllib_ff.benchmark.plan.run_dir`),
   and in the storage, ``<storage>/<name>/runs/...`` (the same folder when ``storage`` is
   ``out_root``, the default). A ``run.json`` of another run in either is a ``ValueError``
   (:func:`~rllib_ff.benchmark.run.check_run_spec`). A run done in either (finished training and the
   plan's final evaluation, :func:`~rllib_ff.benchmark.run.run_done`) is skipped: not scheduled, not
   trained again. Every other run is scheduled; one with a checkpoint (killed mid-training, or a
   failed attempt) is trained again from its start.
2. **Trials.** One Tune trial per scheduled run (one grid point each, in plan order), requesting
   :func:`rllib_ff.sweep.trial_resources` as one placement group: 1 CPU (+ ``num_gpus_per_learner``
   GPUs) for the trial's process, which holds the learner, and 1 CPU per env runner. Tune starts
   as many as the cluster fits (at most ``max_concurrent``) on any node; on a 2-CPU machine with
   one env runner that is one at a time. A trial (:func:`benchmark_trial`) trains its run into its
   folder under the storage with :func:`~rllib_ff.benchmark.run.train_run` and evaluates it with
   :func:`~rllib_ff.benchmark.run.evaluate_run`, exactly as a run of one process would, and reports
   its final OOD returns to Tune. It records where and when it ran in :data:`TRIAL_RECORD`
   (``trial.json``, written atomically at its start and at its end): ``run``, ``experiment`` (the
   Tune experiment's name), ``attempt`` (1, 2, ... within that experiment), ``node_id`` (Ray's),
   ``hostname``, ``pid``, ``start`` and ``end`` (Unix time, s; ``end`` null while it runs),
   ``trained``, ``num_env_runners``, ``num_gpus_per_learner`` and, after a failed attempt,
   ``error``. Tune retries a failing trial up to ``max_failures`` times (``FailureConfig``), each
   attempt from scratch: nothing is restored, so each run's data comes from one uninterrupted
   training. Tune's own files (progress, ``error.txt`` of a failed trial) go to
   ``<storage>/<name>/tune/<start time>-<random>/``; on the console it is ``verbose=1`` (a status
   table now and then, a few lines per trial), and each trial logs its evaluations, not every iteration.
3. **Collect.** Every run done in the storage is copied into the output folder (each folder
   swapped in whole, :func:`rllib_ff.run_folder.swap_in_dir`; skipped when the two already hold
   the same run, and a no-op when the storage is the output).
4. **Report.** When every run of the plan is done, :func:`~rllib_ff.benchmark.report.write_reports`
   writes the report into ``<out_root>/<name>/``, the same files as before the benchmark ran on
   Tune. Otherwise :class:`BenchmarkFailed` names every run that is not done with its error, and no
   report is written; the other runs' folders are kept (and collected), so running the same
   command again trains only those runs.

``storage`` is a folder every node of the cluster can reach at the same path (NFS, ...); URIs
(``s3://``) are refused: the trials write their run folders there directly.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import sys
import tempfile
import time
import uuid
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from rllib_ff.benchmark.plan import FINAL_EVAL, Plan, run_dir
from rllib_ff.benchmark.report import write_reports
from rllib_ff.benchmark.run import check_run_spec, evaluate_run, run_done, train_run, write_json

#: Where and when a run's trial ran: ``<run folder>/trial.json`` (see the module docstring).
TRIAL_RECORD = "trial.json"
#: The folder of Tune's experiments, inside ``<storage>/<name>/``.
TUNE_DIR = "tune"
#: Key of a trial's run (its :func:`run_name`) in its Tune config.
RUN_KEY = "run"
#: Default retries of a failing trial (``--max-failures``).
DEFAULT_MAX_FAILURES = 1

TrainFn = Callable[..., bool]


class BenchmarkFailed(RuntimeError):
    """Runs of the plan are not done after Tune's retries; ``failed`` names them (``env/method/seed<k>``)."""

    def __init__(self, message: str, *, failed: Sequence[str]) -> None:
        super().__init__(message)
        self.failed = list(failed)


def run_name(env: str, method: str, seed: int) -> str:
    """``"<env>/<method>/seed<k>"``: how messages, Tune's configs and ``trial.json`` name a run."""
    return f"{env}/{method}/seed{seed}"


def parse_run_name(name: str) -> tuple[str, str, int]:
    """``(env, method, seed)`` of a :func:`run_name`."""
    env, method, seed = name.split("/")
    return env, method, int(seed.removeprefix("seed"))


def check_storage(storage: str | os.PathLike, *, flag: str = "--storage") -> Path:
    """``storage`` as an absolute path; ``ValueError`` naming ``flag`` for a URI."""
    text = os.fspath(storage)
    if "://" in text:
        raise ValueError(
            f"{flag} {text!r}: must be a folder path that every node can reach (e.g. NFS), not a URI: the "
            "trials write their run folders there directly"
        )
    return Path(text).resolve()


def _trial_log(name: str) -> Callable[[str], None]:
    """A trial's log: its evaluations and benchmark lines, prefixed with the run, to stderr (Ray shows
    them on the driver's console); the per-iteration progress lines are left out."""

    def log(line: str) -> None:
        if not line.startswith("iter "):
            print(f"[{name}] {line}", file=sys.stderr, flush=True)

    return log


def _record(path: Path, experiment: str) -> dict[str, Any]:
    """This attempt's trial record, before training (``attempt`` counted within ``experiment``)."""
    import ray

    attempt = 1
    try:
        before = json.loads(path.read_text())
        if before.get("experiment") == experiment:
            attempt = int(before.get("attempt", 0)) + 1
    except (OSError, ValueError):
        pass
    return {
        "experiment": experiment,
        "attempt": attempt,
        "node_id": ray.get_runtime_context().get_node_id(),
        "hostname": socket.gethostname(),
        "pid": os.getpid(),
        "start": time.time(),
        "end": None,
    }


def benchmark_trial(
    config: Mapping[str, Any],
    *,
    plan: Plan,
    storage: str,
    experiment: str,
    train: TrainFn,
    num_env_runners: int,
    num_gpus_per_learner: float,
) -> None:
    """Tune function trainable: train and evaluate the run ``config[RUN_KEY]`` (see the module docstring)."""
    from ray import tune

    name = config[RUN_KEY]
    env, method, seed = parse_run_name(name)
    out = run_dir(Path(storage) / plan.name, env, method, seed)
    out.mkdir(parents=True, exist_ok=True)
    record = {"run": name, **_record(out / TRIAL_RECORD, experiment)}
    record.update(num_env_runners=num_env_runners, num_gpus_per_learner=num_gpus_per_learner)
    write_json(out / TRIAL_RECORD, record)
    log = _trial_log(name)
    try:
        trained = train(
            plan,
            env,
            method,
            seed,
            out,
            log=log,
            num_env_runners=num_env_runners,
            num_gpus_per_learner=num_gpus_per_learner,
        )
        done = evaluate_run(plan, env, method, out, log=log)
    except BaseException as err:
        write_json(out / TRIAL_RECORD, {**record, "end": time.time(), "error": f"{type(err).__name__}: {err}"})
        raise
    write_json(out / TRIAL_RECORD, {**record, "end": time.time(), "trained": trained})
    returns = done["returns"]
    tune.report({d: float(sum(returns[d]) / len(returns[d])) for d in ("ood1", "ood2")})


def _same_run(a: Path, b: Path) -> bool:
    """Whether the run folders ``a`` and ``b`` hold the same finished run (same run state, final
    evaluation and trial record, byte for byte)."""
    from rllib_ff.run_folder import CHECKPOINT_DIR, RUN_STATE

    names = (Path(CHECKPOINT_DIR) / RUN_STATE, Path(FINAL_EVAL), Path(TRIAL_RECORD))
    for rel in names:
        fa, fb = a / rel, b / rel
        if fa.exists() != fb.exists() or (fa.exists() and fa.read_bytes() != fb.read_bytes()):
            return False
    return True


def collect_runs(plan: Plan, storage_bench: Path, bench_dir: Path, *, log: Callable[[str], None]) -> int:
    """Copy every run done in ``storage_bench`` into ``bench_dir`` (see the module docstring); how many.

    The run's lock file (``rllib_ff.run_folder.LOCK_FILE``, the pid and host of whoever trained it)
    stays behind: it guards a folder being written, and a collected run is a finished record."""
    from rllib_ff.run_folder import LOCK_FILE, swap_in_dir

    if storage_bench.resolve() == bench_dir.resolve():
        return 0
    copied = 0
    for env, method, seed in plan.runs():
        src, dst = run_dir(storage_bench, env, method, seed), run_dir(bench_dir, env, method, seed)
        if not run_done(plan, src, method) or (run_done(plan, dst, method) and _same_run(src, dst)):
            continue
        dst.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=dst.parent, prefix=f".{dst.name}."))
        try:
            shutil.copytree(src, tmp, dirs_exist_ok=True, ignore=shutil.ignore_patterns(LOCK_FILE))
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        swap_in_dir(tmp, dst)
        copied += 1
    log(f"[benchmark] collected {copied} run folder(s) from {storage_bench} into {bench_dir}")
    return copied


def _scheduled(plan: Plan, bench_dir: Path, storage_bench: Path, *, log: Callable[[str], None]) -> list[str]:
    """The runs to train or evaluate (step 1 of the module docstring), by :func:`run_name`."""
    from rllib_ff.run_folder import CHECKPOINT_DIR, is_finished

    todo = []
    for env, method, seed in plan.runs():
        name = run_name(env, method, seed)
        folders = [run_dir(bench_dir, env, method, seed), run_dir(storage_bench, env, method, seed)]
        for out in folders:
            check_run_spec(plan, env, method, seed, out)
        if any(run_done(plan, out, method) for out in folders):
            log(f"[benchmark] {name}: finished run exists, not trained again")
            continue
        if any(is_finished(out) for out in folders if out.is_dir()):
            log(f"[benchmark] {name}: finished run, its final evaluation incomplete: evaluating it (no training)")
        elif (folders[1] / CHECKPOINT_DIR).is_dir():
            log(f"[benchmark] {name}: unfinished run (killed?), training it again from the start")
        todo.append(name)
    return todo


def _reason(error: BaseException | None) -> str:
    """The last line of a trial's error (its exception type and message), or why there is none."""
    if error is None:
        return "stopped before it finished (no error recorded)"
    lines = [ln.strip() for ln in str(error).splitlines() if ln.strip()]
    return (lines[-1] if lines else type(error).__name__)[:300]


def _tuner(
    plan: Plan,
    todo: list[str],
    *,
    storage_bench: Path,
    train: TrainFn,
    num_env_runners: int,
    num_gpus_per_learner: float,
    max_failures: int,
    max_concurrent: int | None,
) -> Any:
    from ray import tune

    from rllib_ff.sweep import trial_resources

    experiment = f"{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:6]}"  # unique: attempts count per experiment
    trainable = tune.with_parameters(
        benchmark_trial,
        plan=plan,
        storage=str(storage_bench.parent),
        experiment=experiment,
        train=train,
        num_env_runners=num_env_runners,
        num_gpus_per_learner=num_gpus_per_learner,
    )
    resources = trial_resources(num_env_runners=num_env_runners, num_gpus_per_learner=num_gpus_per_learner)

    def trial_name(trial: Any) -> str:
        return trial.config[RUN_KEY].replace("/", "-")

    return tune.Tuner(
        tune.with_resources(trainable, resources),
        param_space={RUN_KEY: tune.grid_search(todo)},
        tune_config=tune.TuneConfig(
            num_samples=1,
            max_concurrent_trials=max_concurrent,
            trial_name_creator=trial_name,
            trial_dirname_creator=lambda trial: f"{trial_name(trial)}_{trial.trial_id}",
        ),
        run_config=tune.RunConfig(
            name=experiment,
            storage_path=str(storage_bench / TUNE_DIR),
            failure_config=tune.FailureConfig(max_failures=max_failures),
            verbose=1,  # Tune's status table and one line per finished trial (a ProgressReporter is ignored)
        ),
    )


def run_benchmark(
    plan: Plan,
    out_root: str | os.PathLike,
    *,
    storage: str | os.PathLike | None = None,
    num_env_runners: int = 1,
    num_gpus_per_learner: float = 0,
    max_failures: int = DEFAULT_MAX_FAILURES,
    max_concurrent: int | None = None,
    train: TrainFn | None = None,
    log: Callable[[str], None] | None = None,
) -> Path:
    """Train and evaluate every run of ``plan`` not done yet as Tune trials, collect, report (see the
    module docstring). Returns ``<out_root>/<plan.name>``.

    Args:
        storage: the folder the trials write their runs to (every node must reach it); default
            ``out_root``.
        train: trains one run, with :func:`~rllib_ff.benchmark.run.train_run`'s signature (default:
            this module's ``train_run``, looked up at call time); shipped to the trials by Ray.

    Raises:
        ValueError: a folder holds another run than the plan's, a bad ``storage``, a plan whose
            configs do not validate, or a Ray cluster that cannot place one trial.
        BenchmarkFailed: runs not done after the retries (named in the message).
    """
    log = log or (lambda s: print(s, file=sys.stderr, flush=True))
    start = time.time()
    bench_dir = Path(out_root).resolve() / plan.name
    storage_bench = check_storage(out_root if storage is None else storage) / plan.name
    plan.check_configs()
    todo = _scheduled(plan, bench_dir, storage_bench, log=log)
    errors: dict[str, tuple[BaseException | None, str | None]] = {}
    if todo:
        from rllib_ff.sweep import check_resources

        check_resources(num_env_runners=num_env_runners, num_gpus_per_learner=num_gpus_per_learner)
        log(f"[benchmark] {plan.name}: {len(todo)} of {len(plan.runs())} runs to train as Tune trials")
        tuner = _tuner(
            plan,
            todo,
            storage_bench=storage_bench,
            train=train or train_run,
            num_env_runners=num_env_runners,
            num_gpus_per_learner=num_gpus_per_learner,
            max_failures=max_failures,
            max_concurrent=max_concurrent,
        )
        for result in tuner.fit():
            errors[result.config[RUN_KEY]] = (result.error, result.path)
    collect_runs(plan, storage_bench, bench_dir, log=log)
    failed = []
    for env, method, seed in plan.runs():
        if not any(run_done(plan, run_dir(d, env, method, seed), method) for d in (bench_dir, storage_bench)):
            failed.append(run_name(env, method, seed))
    if failed:
        lines = []
        for name in failed:
            error, path = errors.get(name, (None, None))
            where = f"; Tune's log: {Path(path) / 'error.txt'}" if error is not None and path else ""
            lines.append(f"  {name}: {_reason(error)}{where}")
        raise BenchmarkFailed(
            f"benchmark {plan.name}: {len(failed)} of {len(plan.runs())} runs failed (Tune tried each up to "
            f"{1 + max_failures} time(s), --max-failures {max_failures}):\n" + "\n".join(lines) + "\n"
            f"the other runs' results are kept in {storage_bench / 'runs'}; no report was written. Run the same "
            "command again to train the failed runs.",
            failed=failed,
        )
    write_reports(plan, bench_dir, log=log)
    log(f"[benchmark] done in {time.time() - start:.0f} s: {bench_dir}")
    return bench_dir
