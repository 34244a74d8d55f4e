"""The benchmark plan: its schema (:class:`Plan`, :func:`parse_plan`, :func:`load_plan`) and the run folders' layout.

The plan's YAML schema and its rules are in the package docstring (:mod:`rllib_ff.benchmark`). The
layout constants (``RUNS_DIR``, ``RUN_SPEC``, ``FINAL_EVAL``, :func:`run_dir`) live here, below both the
module that writes the run folders (``run``) and the one that reads them (``report``).
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import mpev2
import yaml

from rllib_ff.configs import (
    BUDGET_KEYS,
    FLICKER_FUSION,
    METHODS,
    REFIL_KEY,
    YAMLLoader,
    check_budget,
    is_int,
    load_defaults,
    settable_keys,
)

#: The two OOD benchmarks of each env, in table order, and their column labels.
OOD_DOMAINS = ("ood1", "ood2")
DOMAIN_LABELS = {"in_domain": "in-domain", "ood1": "OOD1", "ood2": "OOD2"}
#: Domains of the periodic and of the final evaluation (in_domain for reference).
EVAL_DOMAINS = tuple(mpev2.DOMAINS)
PLAN_KEYS = ("name", "envs", "methods", "seeds", "budget", "eval", "overrides")
REQUIRED_KEYS = ("name", "envs", "methods", "seeds", "budget")
EVAL_KEYS = ("episodes", "seed")
DEFAULT_EVAL = {"episodes": 15, "seed": 50_000}
BUDGET_FROM_DEFAULTS = "defaults"
#: Override keys that would make two methods the same (they define the methods).
METHOD_KEYS = ("backbone", FLICKER_FUSION, REFIL_KEY)
NAME_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")

RUNS_DIR = "runs"
RUN_SPEC = "run.json"
FINAL_EVAL = "final_eval.json"
#: ``final_eval.json`` key, runs without FlickerFusion only: the same final evaluation through
#: FlickerFusion's domain-aware view (reported as method ``<method>+ff_eval``, configs.FF_EVAL_SUFFIX).
FF_EVAL_RETURNS = "returns_ff_eval"


@dataclass(frozen=True)
class Budget:
    """Training budget of every run of an env: env steps, periodic-evaluation interval and episodes."""

    total_env_steps: int
    test_interval: int
    test_episodes: int


@dataclass(frozen=True)
class EvalSpec:
    """The final evaluation: ``episodes`` per domain with reset seeds ``seed + i``."""

    episodes: int = DEFAULT_EVAL["episodes"]
    seed: int = DEFAULT_EVAL["seed"]

    @property
    def reset_seeds(self) -> range:
        return range(self.seed, self.seed + self.episodes)


@dataclass(frozen=True)
class Plan:
    """A validated benchmark plan (see the module docstring)."""

    name: str
    envs: tuple[str, ...]
    methods: tuple[str, ...]
    seeds: tuple[int, ...]
    budgets: Mapping[str, Budget]  # env -> its budget (the same for all methods and seeds)
    evaluation: EvalSpec = EvalSpec()
    overrides: Mapping[str, Any] = field(default_factory=dict)
    source: str = "<plan>"

    def budget(self, env: str) -> Budget:
        return self.budgets[env]

    def benchmarks(self) -> list[tuple[str, str]]:
        """``(env, domain)`` of the table's columns, in order."""
        return [(env, d) for env in self.envs for d in OOD_DOMAINS]

    def runs(self) -> list[tuple[str, str, int]]:
        """``(env, method, seed)`` of every training, in the order they run."""
        return [(env, method, seed) for env in self.envs for seed in self.seeds for method in self.methods]

    def run_spec(self, env: str, method: str, seed: int) -> dict[str, Any]:
        """What a run's ``run.json`` records (and a resumed benchmark compares)."""
        return {
            "env": env,
            "method": method,
            "seed": seed,
            "budget": asdict(self.budget(env)),
            "overrides": dict(self.overrides),
            "eval_domains": list(EVAL_DOMAINS),
        }

    def check_configs(self) -> None:
        """Build and validate every run's ``QMIXConfig`` (seed aside) before anything trains."""
        from rllib_ff.experiment import build_config

        for env in self.envs:
            for method in self.methods:
                try:
                    build_config(env, method, overrides=self.overrides).validate()
                except (ValueError, TypeError) as e:
                    raise ValueError(f"{self.source}: overrides: {e} (env {env}, method {method})") from e


def benchmark_label(env: str, domain: str) -> str:
    return f"{env} {DOMAIN_LABELS[domain]}"


def _plan_error(source: str, field_name: str, problem: str, allowed: Any = None) -> ValueError:
    msg = f"{source}: {field_name}: {problem}"
    if allowed is not None:
        msg += f"; allowed: {allowed}"
    return ValueError(msg)


def _names(source: str, key: str, value: Any, allowed: Sequence[str]) -> tuple[str, ...]:
    if not isinstance(value, list) or not value:
        raise _plan_error(source, key, f"must be a non-empty list, got {value!r}", list(allowed))
    unknown = [v for v in value if v not in allowed]
    if unknown:
        raise _plan_error(source, key, f"unknown value(s) {unknown}", list(allowed))
    if len(set(value)) != len(value):
        raise _plan_error(source, key, f"lists a value twice: {value}")
    return tuple(value)


def _budget(source: str, value: Any, envs: Sequence[str]) -> dict[str, Budget]:
    if value == BUDGET_FROM_DEFAULTS:
        return {env: Budget(**load_defaults(env)["budget"]) for env in envs}
    if not isinstance(value, dict):
        raise _plan_error(
            source, "budget", f"must be a mapping or {BUDGET_FROM_DEFAULTS!r}, got {value!r}", list(BUDGET_KEYS)
        )
    budget = Budget(**check_budget(source, value))
    return dict.fromkeys(envs, budget)


def _eval_spec(source: str, value: Any) -> EvalSpec:
    if not isinstance(value, dict):
        raise _plan_error(source, "eval", f"must be a mapping, got {value!r}", list(EVAL_KEYS))
    unknown = sorted(set(value) - set(EVAL_KEYS))
    if unknown:
        raise _plan_error(source, "eval", f"unknown key(s) {unknown}", list(EVAL_KEYS))
    spec = {**DEFAULT_EVAL, **value}
    if not is_int(spec["episodes"]) or spec["episodes"] <= 0:
        raise _plan_error(source, "eval.episodes", f"must be a positive int, got {spec['episodes']!r}")
    if not is_int(spec["seed"]) or spec["seed"] < 0:
        raise _plan_error(source, "eval.seed", f"must be a non-negative int, got {spec['seed']!r}")
    return EvalSpec(**spec)


def _overrides(source: str, value: Any) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise _plan_error(source, "overrides", f"must be a mapping of QMIXConfig fields, got {value!r}")
    fixed = [k for k in value if k in METHOD_KEYS]
    if fixed:
        raise _plan_error(
            source, f"overrides.{fixed[0]}", "defines the methods and cannot be overridden for all of them"
        )
    allowed = settable_keys()
    unknown = sorted(set(value) - allowed)
    if unknown:
        raise _plan_error(
            source,
            f"overrides.{unknown[0]}",
            f"is not a QMIXConfig training()/env-runner field (unknown: {unknown})",
            sorted(allowed - set(METHOD_KEYS)),
        )
    return dict(value)


def parse_plan(data: Any, source: str = "<plan>") -> Plan:
    """A :class:`Plan` from the YAML mapping ``data``; ``ValueError`` naming ``source`` and the field."""
    from rllib_ff.rollout import EVAL_SEED_OFFSET

    if not isinstance(data, dict):
        raise _plan_error(source, "<top level>", f"must be a mapping, got {type(data).__name__}", list(PLAN_KEYS))
    unknown = sorted(set(data) - set(PLAN_KEYS))
    if unknown:
        raise _plan_error(source, unknown[0], f"unknown key(s) {unknown}", list(PLAN_KEYS))
    for k in REQUIRED_KEYS:
        if k not in data:
            raise _plan_error(source, k, "is missing", list(PLAN_KEYS))
    name = data["name"]
    if not isinstance(name, str) or not NAME_RE.fullmatch(name):
        raise _plan_error(source, "name", f"must be a folder name ({NAME_RE.pattern}), got {name!r}")
    envs = _names(source, "envs", data["envs"], mpev2.ENVS)
    methods = _names(source, "methods", data["methods"], list(METHODS))
    seeds = data["seeds"]
    if not isinstance(seeds, list) or not seeds or not all(is_int(s) and s >= 0 for s in seeds):
        raise _plan_error(source, "seeds", f"must be a non-empty list of non-negative ints, got {seeds!r}")
    if len(set(seeds)) != len(seeds):
        raise _plan_error(source, "seeds", f"lists a seed twice: {seeds}")
    budgets = _budget(source, data["budget"], envs)
    evaluation = _eval_spec(source, data.get("eval", DEFAULT_EVAL))
    overrides = _overrides(source, data.get("overrides"))
    final = set(evaluation.reset_seeds)
    periodic = {s + EVAL_SEED_OFFSET + i for s in seeds for b in budgets.values() for i in range(b.test_episodes)}
    clash = sorted(final & (set(seeds) | periodic))
    if clash:
        raise _plan_error(
            source,
            "eval.seed",
            f"reset seeds {evaluation.seed}..{evaluation.seed + evaluation.episodes - 1} overlap the training seeds "
            f"or the periodic evaluation's seeds (training seed + {EVAL_SEED_OFFSET} + i), e.g. {clash[:3]}",
        )
    return Plan(
        name=name,
        envs=envs,
        methods=methods,
        seeds=tuple(seeds),
        budgets=budgets,
        evaluation=evaluation,
        overrides=overrides,
        source=source,
    )


def load_plan(path: str | os.PathLike) -> Plan:
    """Read and validate the plan file ``path`` (see the module docstring)."""
    source = str(path)
    try:
        with open(path) as f:
            data = yaml.load(f, Loader=YAMLLoader)  # the project's one YAML reading (1.2 numbers and booleans)
    except OSError as e:
        raise ValueError(f"{source}: cannot read the plan: {e}") from e
    except yaml.YAMLError as e:
        raise ValueError(f"{source}: not valid YAML: {e}") from e
    return parse_plan(data, source)


def run_dir(bench_dir: Path, env: str, method: str, seed: int) -> Path:
    return bench_dir / RUNS_DIR / env / method / f"seed{seed}"
