"""One training run: config from the per-env defaults, periodic greedy evaluation, CSV, checkpoint.

``build_config(env, method, seed=..., overrides=...)`` gives a ready ``QMIXConfig`` for MPEv2
``env`` (training in-domain); ``run(config, total_env_steps=..., test_interval=..., out_dir=...)``
trains until the budget, evaluates every ``test_interval`` env steps (in-domain, greedy,
``test_episodes`` episodes), appends each evaluation to ``<out>/eval.csv`` and finally writes
``<out>/checkpoint``. Files are written atomically (temp file / directory + rename).

``eval.csv`` columns: ``CSV_FIELDS`` (``eval_team_return_mean`` / ``_std``: the greedy evaluation
in the config's own env, i.e. in-domain, exactly as without ``eval_domains``), then for each
domain of ``run(..., eval_domains=...)`` (default ``("in_domain",)``)
``eval_<domain>_team_return_mean`` / ``_std``: the same greedy evaluation (same module, episodes
and reset seeds) in that MPEv2 domain, so OOD reward curves come out of one training run. The
in-domain column reuses the in-domain evaluation when the config trains in-domain.
"""

from __future__ import annotations

import csv
import io
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import mpev2
from mpev2.fileio import atomic_file, current_umask

from rllib_ff.configs import FLICKER_FUSION, RUNNER_KEYS, load_defaults, training_overrides
from rllib_ff.qmix.constants import EPSILON, TEAM_RETURN_MEAN, TEAM_RETURN_STD
from rllib_ff.qmix.qmix import QMIXConfig

CHECKPOINT_DIR = "checkpoint"
EVAL_CSV = "eval.csv"
CSV_FIELDS = (
    "env_steps",
    "iteration",
    "wall_s",
    "eval_team_return_mean",
    "eval_team_return_std",
    "train_team_return_mean",
    "epsilon",
)
#: Training is always in-domain: ``run`` evaluates this domain unless told otherwise.
DEFAULT_EVAL_DOMAINS = ("in_domain",)


def domain_columns(domain: str) -> tuple[str, str]:
    """``eval.csv`` columns of the periodic greedy evaluation in ``domain``: (mean, std)."""
    return f"eval_{domain}_team_return_mean", f"eval_{domain}_team_return_std"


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


def build_config(
    env: str,
    method: str,
    *,
    seed: int = 0,
    overrides: Mapping[str, Any] | None = None,
    num_env_runners: int = 1,
) -> QMIXConfig:
    """QMIXConfig for MPEv2 ``env`` and ``method`` (``rllib_ff.configs.METHODS``)."""
    import rllib_ff  # noqa: F401 - registers the mpev2/<env> ids

    values = {**training_overrides(env, method), **(overrides or {})}
    runner = {k: values.pop(k) for k in RUNNER_KEYS if k in values}
    ff = dict(values.pop(FLICKER_FUSION, {}))
    test_episodes = load_defaults(env)["budget"].get("test_episodes", 15)
    return (
        QMIXConfig()
        .environment(f"mpev2/{env}", env_config={"domain": "in_domain"})
        .env_runners(num_env_runners=num_env_runners, **runner)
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
        ray.init(num_cpus=num_cpus, include_dashboard=False)
    return True


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` via a temp file + rename, with normal permissions."""
    with atomic_file(path) as tmp:
        tmp.write_text(text)


def save_checkpoint(algo: Any, path: Path) -> Path:
    """``algo.save_to_path`` into a temp dir, then swap it in: a crash never leaves half a checkpoint."""
    path = Path(path).resolve()  # RLlib's save_to_path takes URIs: a relative path has no scheme
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}."))
    try:
        algo.save_to_path(str(tmp))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    os.chmod(tmp, 0o777 & ~current_umask())  # mkdtemp creates 0700
    old = None
    if path.exists():
        old = path.with_name(f".{path.name}.old")
        shutil.rmtree(old, ignore_errors=True)
        os.replace(path, old)
    os.replace(tmp, path)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return path


def _rows_to_csv(rows: list[dict[str, Any]], fields: Sequence[str] = CSV_FIELDS) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(fields))
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def run(
    config: QMIXConfig,
    *,
    total_env_steps: int,
    test_interval: int,
    out_dir: str | os.PathLike | None = None,
    log: Callable[[str], None] | None = None,
    algo: Any = None,
    eval_domains: Sequence[str] = DEFAULT_EVAL_DOMAINS,
) -> tuple[Any, list[dict[str, Any]]]:
    """Train to ``total_env_steps``; returns ``(algo, eval rows)``. See the module docstring.

    ``eval_domains``: MPEv2 domains evaluated at every test interval (``eval_<domain>_*`` columns).
    """
    if total_env_steps <= 0 or test_interval <= 0:
        raise ValueError(f"total_env_steps and test_interval must be positive, got {total_env_steps}, {test_interval}")
    eval_domains = check_eval_domains(eval_domains)
    fields = csv_fields(eval_domains)
    trains_in_domain = (config.env_config or {}).get("domain", "in_domain") == "in_domain"
    log = log or (lambda s: print(s, file=sys.stderr, flush=True))
    out = Path(out_dir) if out_dir is not None else None
    algo = algo or config.build_algo()
    rows: list[dict[str, Any]] = []
    start = time.time()
    steps, next_test, last_print = 0, 0, 0.0

    def evaluate(iteration: int, train_result: Mapping[str, Any]) -> None:
        ev = algo.evaluate()["evaluation"]["env_runners"]
        per_domain = {}
        for domain in eval_domains:
            if domain == "in_domain" and trains_in_domain:
                per_domain[domain] = ev  # the same module, episodes and seeds: no need to run it twice
            else:
                per_domain[domain] = algo.evaluate(domain=domain)["evaluation"]["env_runners"]
        row = {
            "env_steps": steps,
            "iteration": iteration,
            "wall_s": round(time.time() - start, 1),
            "eval_team_return_mean": ev[TEAM_RETURN_MEAN],
            "eval_team_return_std": ev[TEAM_RETURN_STD],
            "train_team_return_mean": train_result.get(TEAM_RETURN_MEAN, float("nan")),
            "epsilon": train_result.get(EPSILON, float("nan")),
        }
        for domain, res in per_domain.items():
            mean_col, std_col = domain_columns(domain)
            row[mean_col], row[std_col] = res[TEAM_RETURN_MEAN], res[TEAM_RETURN_STD]
        rows.append(row)
        line = f"[eval] env_steps={steps} team_return={ev[TEAM_RETURN_MEAN]:.2f} +- {ev[TEAM_RETURN_STD]:.2f}"
        others = [d for d in eval_domains if d != "in_domain" or not trains_in_domain]
        if others:
            line += "  " + "  ".join(f"{d}={per_domain[d][TEAM_RETURN_MEAN]:.2f}" for d in others)
        log(line)
        if out is not None:
            atomic_write_text(out / EVAL_CSV, _rows_to_csv(rows, fields))

    result: Mapping[str, Any] = {}
    evaluate(0, result)
    next_test = test_interval
    while steps < total_env_steps:
        result = algo.train()
        steps = int(result["env_runners"]["num_env_steps_sampled_lifetime"])
        now = time.time() - start
        if now - last_print >= 5.0 or steps >= total_env_steps:
            last_print = now
            train_return = result.get(TEAM_RETURN_MEAN, float("nan"))
            log(
                f"iter {result['training_iteration']:4d}  env_steps {steps:8d}/{total_env_steps}  "
                f"{steps / max(now, 1e-9):7.0f} steps/s  train team_return {train_return:9.2f}  "
                f"epsilon {result.get(EPSILON, float('nan')):.3f}"
            )
        if steps >= next_test or steps >= total_env_steps:
            evaluate(result["training_iteration"], result)
            next_test += test_interval
    if out is not None:
        save_checkpoint(algo, out / CHECKPOINT_DIR)
        log(f"checkpoint: {out / CHECKPOINT_DIR}")
    return algo, rows
