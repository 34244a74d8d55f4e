"""The paper-style results pipeline: train every (env, method, seed) of a plan, evaluate OOD, report.

    python scripts/benchmark.py plans/small.yaml [--out runs/benchmark] [--only-report]

Plan (YAML; :func:`load_plan` validates it into a :class:`Plan`; any bad key or value is a
``ValueError`` that names the plan file, the field and the allowed values)::

    name: small  # names the output folder <out>/<name>/ (letters, digits, '_', '-', '.')
    envs: [spread]  # MPEv2 envs (mpev2.ENVS); each trains in-domain, is evaluated on OOD1 and OOD2
    methods: [qmix_mlp, ff_mlp]  # from rllib_ff.configs.METHODS
    seeds: [0, 1]  # training seeds (non-negative ints, fixed)
    budget: {total_env_steps: 40000, test_interval: 20000, test_episodes: 5}  # or: defaults
    eval: {episodes: 15, seed: 50000}  # final evaluation: episodes per domain, reset seeds seed+i
    overrides: {}  # QMIXConfig training()/env-runner fields applied to every run (all methods alike)

``budget`` is the same for every run of an env (and so for every method): ``total_env_steps`` of
in-domain training, a periodic evaluation every ``test_interval`` env steps of
``test_episodes`` greedy episodes per domain (the reward-curve points); ``budget: defaults``
takes each env's ``budget`` from ``tune_configs/defaults/<env>.yaml``. ``eval`` is optional
(default ``{episodes: 15, seed: 50000}``); its reset seeds ``seed .. seed+episodes-1`` must not
overlap the training seeds nor the periodic evaluation's reset seeds (training seed + 10000 + i,
``rllib_ff.qmix.qmix.EVAL_SEED_OFFSET``). ``overrides`` is optional (default ``{}``); it may not
set ``backbone`` or ``flicker_fusion`` (those define the methods); :meth:`Plan.check_configs`
builds and validates every run's ``QMIXConfig`` before any training starts.

What :func:`run_benchmark` does, for each env, seed and method (in that nesting, so that an
interrupted benchmark has the methods equally far):

1. trains ``build_config(env, method, seed=seed, overrides=plan.overrides)`` in-domain with
   ``rllib_ff.experiment.run(..., eval_domains=("in_domain", "ood1", "ood2"))`` into
   ``<out>/<name>/runs/<env>/<method>/seed<seed>/`` (``eval.csv``: the periodic greedy
   evaluation in every domain; ``checkpoint``, saved at every periodic evaluation; ``run.json``:
   the run's spec). A finished run (its checkpoint says so: ``rllib_ff.experiment.is_finished``)
   is skipped; an unfinished one (killed mid-training) is trained again from its start, so each
   run's data comes from one uninterrupted training; if its ``run.json`` differs from the plan's
   spec for it, that is a ``ValueError`` (use another name);
2. evaluates the final checkpoint with :func:`rllib_ff.evaluate` (the agent module alone,
   greedy, FlickerFusion's dropout for FF methods) in ood1, ood2 and in_domain (for reference),
   ``eval.episodes`` episodes each with reset seeds ``eval.seed + i``, the same for every run,
   into ``final_eval.json`` (skipped when it exists for the same episodes and seed);

then :func:`write_reports` writes, each file atomically, into ``<out>/<name>/``:

- ``results.csv``: one row per env, domain, method, seed and episode of the final evaluation:
  ``env, domain, benchmark, method, seed, episode, eval_seed, team_return, env_steps``
  (``benchmark`` = ``"<env> OOD1"``, ``"<env> OOD2"`` or ``"<env> in-domain"``; ``eval_seed`` the
  episode's reset seed; ``env_steps`` the run's training env steps; ``team_return`` the
  episode's team return, the paper's metric);
- ``curves.csv``: the periodic evaluations of all runs, long form: ``env, method, seed, point,
  env_steps, domain, team_return_mean, team_return_std`` (``point``: the evaluation's index in
  its run, 0 = before training);
- ``table.md``: paper Table 1 style: rows = methods (plan order), columns = benchmarks
  ``<env> OOD1``, ``<env> OOD2`` (plan order). A cell is ``mean ± std`` over the seeds of each
  seed's mean episode return (std with ``ddof=0``: the seeds are the whole population reported),
  two decimals. Per column the best (highest) mean is **bold** and the second <u>underlined</u>,
  compared on the printed (rounded) means: tied methods share the mark, and "second" is the next
  lower printed value (dense ranking; so with a tie for best the next value is underlined, and
  when all tie nobody is underlined). A second table gives the in-domain results for reference;
- ``iqm.md``: the interquartile mean (:func:`iqm`: the mean of the middle 50 % of the sorted
  values, ``floor(n/4)`` cut at each end, as ``scipy.stats.trim_mean(x, 0.25)`` and rliable) of
  all episode returns of all seeds pooled, per method and benchmark, with a 95 % percentile
  bootstrap CI (:func:`iqm_bootstrap_ci`: 2000 resamples, hierarchical: seeds with replacement,
  then episodes with replacement within each drawn seed; fixed rng seed, so reproducible); marks
  as in ``table.md``, on the printed IQM;
- ``curves.png``: one subplot per benchmark (rows = envs, columns = OOD1 / OOD2): per method the
  mean over seeds of the periodic greedy evaluation return in that OOD domain against env steps
  (the mean over seeds of each point's env steps), shaded ± std over seeds (``ddof=0``);
- ``boxplot.png``: one subplot per benchmark: per method a box (quartiles, whiskers 1.5 IQR) of
  the per-seed final returns (each seed's mean over the final evaluation's episodes; raw team
  returns, not normalised: each benchmark has its own axis), with the per-seed values as dots.

Plots use matplotlib's Agg backend through ``matplotlib.figure.Figure`` (no pyplot, no display).
``write_reports(plan, out, allow_missing=True)`` (``--only-report``) reports the finished runs
present and names the missing ones.
"""

from __future__ import annotations

import json
import os
import re
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import mpev2
import numpy as np
import pandas as pd
import yaml

from rllib_ff.configs import BUDGET_KEYS, FLICKER_FUSION, METHODS, check_budget, is_int, load_defaults, settable_keys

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
METHOD_KEYS = ("backbone", FLICKER_FUSION)
NAME_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")

RUNS_DIR = "runs"
RUN_SPEC = "run.json"
FINAL_EVAL = "final_eval.json"
RESULTS_CSV = "results.csv"
CURVES_CSV = "curves.csv"
TABLE_MD = "table.md"
IQM_MD = "iqm.md"
CURVES_PNG = "curves.png"
BOXPLOT_PNG = "boxplot.png"
REPORT_FILES = (RESULTS_CSV, CURVES_CSV, TABLE_MD, IQM_MD, CURVES_PNG, BOXPLOT_PNG)
RESULT_COLUMNS = ("env", "domain", "benchmark", "method", "seed", "episode", "eval_seed", "team_return", "env_steps")
CURVE_COLUMNS = ("env", "method", "seed", "point", "env_steps", "domain", "team_return_mean", "team_return_std")
DECIMALS = 2
BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 0
BEST, SECOND = "best", "second"
MISSING = "n/a"  # a table cell without finished runs


# ====================================================================== the plan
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
    from rllib_ff.qmix.qmix import EVAL_SEED_OFFSET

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
            data = yaml.safe_load(f)
    except OSError as e:
        raise ValueError(f"{source}: cannot read the plan: {e}") from e
    except yaml.YAMLError as e:
        raise ValueError(f"{source}: not valid YAML: {e}") from e
    return parse_plan(data, source)


# ====================================================================== statistics
def iqm(values: Sequence[float] | np.ndarray) -> float:
    """Interquartile mean: mean of the sorted values with ``floor(n / 4)`` cut at each end."""
    x = np.sort(np.asarray(values, dtype=float).ravel())
    if x.size == 0:
        return float("nan")
    k = int(0.25 * x.size)
    return float(x[k : x.size - k].mean())


def _iqm_rows(x: np.ndarray) -> np.ndarray:
    x = np.sort(x, axis=-1)
    k = int(0.25 * x.shape[-1])
    return x[..., k : x.shape[-1] - k].mean(axis=-1)


def iqm_bootstrap_ci(
    per_seed: Sequence[Sequence[float]] | np.ndarray,
    *,
    confidence: float = 0.95,
    resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> tuple[float, float]:
    """Percentile bootstrap CI of the pooled IQM of ``per_seed`` (seeds x episodes).

    Each resample draws the seeds with replacement, then within each drawn seed its episodes
    with replacement, and takes the IQM of all drawn returns pooled.
    """
    data = np.asarray(per_seed, dtype=float)
    if data.ndim != 2 or data.size == 0:
        raise ValueError(f"per_seed must be a non-empty (seeds, episodes) array, got shape {data.shape}")
    n_seeds, n_eps = data.shape
    rng = np.random.default_rng(seed)
    seed_idx = rng.integers(0, n_seeds, size=(resamples, n_seeds, 1))
    ep_idx = rng.integers(0, n_eps, size=(resamples, n_seeds, n_eps))
    stats = _iqm_rows(data[seed_idx, ep_idx].reshape(resamples, n_seeds * n_eps))
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(stats, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def rank_marks(values: Sequence[float], decimals: int = DECIMALS) -> list[str]:
    """Per value ``"best"``, ``"second"`` or ``""``: dense ranking of the values rounded to
    ``decimals`` (higher is better; ties share a mark; NaN gets none)."""
    rounded = [round(float(v), decimals) if np.isfinite(v) else None for v in values]
    distinct = sorted({v for v in rounded if v is not None}, reverse=True)
    marks = {distinct[0]: BEST} if distinct else {}
    if len(distinct) > 1:
        marks[distinct[1]] = SECOND
    return [marks.get(v, "") if v is not None else "" for v in rounded]


def mark(text: str, how: str) -> str:
    """Markdown emphasis for a ranked cell: best **bold**, second <u>underlined</u>."""
    return f"**{text}**" if how == BEST else f"<u>{text}</u>" if how == SECOND else text


def fmt(v: float, decimals: int = DECIMALS) -> str:
    return f"{v:.{decimals}f}"


def per_seed_means(results: pd.DataFrame) -> pd.DataFrame:
    """Each run's mean episode return per domain: columns ``env, domain, method, seed, team_return``."""
    return results.groupby(["env", "domain", "method", "seed"], as_index=False, sort=False)["team_return"].mean()


def seed_summary(results: pd.DataFrame) -> pd.DataFrame:
    """``mean``, ``std`` (ddof=0) and ``n_seeds`` over seeds of the per-seed means, per env, domain, method."""
    per_seed = per_seed_means(results)
    g = per_seed.groupby(["env", "domain", "method"], sort=False)["team_return"]
    return pd.DataFrame({"mean": g.mean(), "std": g.std(ddof=0), "n_seeds": g.size()}).reset_index()


def iqm_summary(results: pd.DataFrame, *, ci: bool = True) -> pd.DataFrame:
    """``iqm`` over all episodes of all seeds pooled (and ``ci_low``/``ci_high``), per env, domain, method."""
    rows = []
    for (env, domain, method), grp in results.groupby(["env", "domain", "method"], sort=False):
        row = {"env": env, "domain": domain, "method": method, "iqm": iqm(grp["team_return"]), "n": len(grp)}
        if ci:
            per_seed = [g["team_return"].to_numpy() for _, g in grp.groupby("seed")]
            if len({len(p) for p in per_seed}) == 1:
                row["ci_low"], row["ci_high"] = iqm_bootstrap_ci(np.stack(per_seed))
            else:  # unequal episode counts (not from one plan): no hierarchical resample
                row["ci_low"] = row["ci_high"] = float("nan")
        rows.append(row)
    return pd.DataFrame(rows)


def _markdown_table(
    header: Sequence[str], methods: Sequence[str], cells: Mapping[tuple[str, int], str], marks: Mapping
) -> list[str]:
    lines = ["| method | " + " | ".join(header) + " |", "|---" * (len(header) + 1) + "|"]
    for m in methods:
        row = [mark(cells.get((m, j), MISSING), marks.get((m, j), "")) for j in range(len(header))]
        lines.append(f"| {m} | " + " | ".join(row) + " |")
    return lines


def _ranked_cells(
    summary: pd.DataFrame,
    methods: Sequence[str],
    columns: Sequence[tuple[str, str]],
    value: str,
    text: Callable[[pd.Series], str],
) -> tuple[dict, dict]:
    cells, marks = {}, {}
    index = summary.set_index(["env", "domain", "method"])
    for j, (env, domain) in enumerate(columns):
        vals = []
        for m in methods:
            key = (env, domain, m)
            if key in index.index:
                row = index.loc[key]
                cells[m, j] = text(row)
                vals.append(float(row[value]))
            else:
                vals.append(float("nan"))
        for m, how in zip(methods, rank_marks(vals)):
            marks[m, j] = how
    return cells, marks


def format_table(
    results: pd.DataFrame, methods: Sequence[str], envs: Sequence[str], domains: Sequence[str] = OOD_DOMAINS
) -> str:
    """The markdown ``mean ± std`` table (rows methods, columns ``<env> <domain>``); marks as in the docstring."""
    columns = [(env, d) for env in envs for d in domains]
    cells, marks = _ranked_cells(
        seed_summary(results), methods, columns, "mean", lambda r: f"{fmt(r['mean'])} ± {fmt(r['std'])}"
    )
    return "\n".join(_markdown_table([benchmark_label(*c) for c in columns], methods, cells, marks))


def format_iqm_table(
    results: pd.DataFrame, methods: Sequence[str], envs: Sequence[str], domains: Sequence[str] = OOD_DOMAINS
) -> str:
    """The markdown IQM table: ``IQM [95% CI low, high]`` per method and benchmark."""
    columns = [(env, d) for env in envs for d in domains]

    def text(r: pd.Series) -> str:
        if np.isfinite(r["ci_low"]):
            return f"{fmt(r['iqm'])} [{fmt(r['ci_low'])}, {fmt(r['ci_high'])}]"
        return fmt(r["iqm"])

    cells, marks = _ranked_cells(iqm_summary(results), methods, columns, "iqm", text)
    return "\n".join(_markdown_table([benchmark_label(*c) for c in columns], methods, cells, marks))


def parse_markdown_table(text: str) -> pd.DataFrame:
    """The first markdown table of ``text`` as strings (marks removed); index = first column."""
    lines = [ln.strip() for ln in text.splitlines()]
    start = next(i for i, ln in enumerate(lines) if ln.startswith("|"))
    rows = []
    for ln in lines[start:]:
        if not ln.startswith("|"):
            break
        rows.append([c.strip() for c in ln.strip("|").split("|")])
    header, body = rows[0], rows[2:]
    clean = [[re.sub(r"^\*\*(.*)\*\*$|^<u>(.*)</u>$", lambda m: m.group(1) or m.group(2), c) for c in r] for r in body]
    return pd.DataFrame([r[1:] for r in clean], index=[r[0] for r in clean], columns=header[1:])


# ====================================================================== running
def run_dir(bench_dir: Path, env: str, method: str, seed: int) -> Path:
    return bench_dir / RUNS_DIR / env / method / f"seed{seed}"


def _write_json(path: Path, obj: Any) -> None:
    from rllib_ff.experiment import atomic_write_text

    atomic_write_text(path, json.dumps(obj, indent=2) + "\n")


def train_run(plan: Plan, env: str, method: str, seed: int, out: Path, *, log: Callable[[str], None]) -> bool:
    """Train one run into ``out`` unless it holds the finished run; True if it trained."""
    from rllib_ff.experiment import CHECKPOINT_DIR, build_config, is_finished, run

    spec = plan.run_spec(env, method, seed)
    spec_path = out / RUN_SPEC
    if spec_path.exists():
        recorded = json.loads(spec_path.read_text())
        if recorded != json.loads(json.dumps(spec)):
            raise ValueError(
                f"{out} holds a run with another spec ({spec_path}: {recorded}) than plan {plan.source} asks for "
                f"({spec}): give the plan another name or --out, or delete that run"
            )
    if is_finished(out):
        log(f"[benchmark] {env}/{method}/seed{seed}: finished run exists, not trained again")
        return False
    if (out / CHECKPOINT_DIR).is_dir():  # a run killed mid-training: start it again, from scratch
        log(f"[benchmark] {env}/{method}/seed{seed}: unfinished run (killed?), training it again from the start")
    _write_json(spec_path, spec)
    budget = plan.budget(env)
    config = build_config(env, method, seed=seed, overrides=plan.overrides).evaluation(
        evaluation_duration=budget.test_episodes
    )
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


def evaluate_run(plan: Plan, env: str, out: Path, *, log: Callable[[str], None]) -> dict[str, Any]:
    """The final evaluation of the run in ``out`` (``final_eval.json``; reused when it matches the plan)."""
    from rllib_ff.evaluation import evaluate
    from rllib_ff.experiment import CHECKPOINT_DIR

    path = out / FINAL_EVAL
    ev = plan.evaluation
    if path.exists():
        done = json.loads(path.read_text())
        if done.get("episodes") == ev.episodes and done.get("seed") == ev.seed:
            return done
    returns = {}
    for d in EVAL_DOMAINS:
        res = evaluate(out / CHECKPOINT_DIR, env, d, episodes=ev.episodes, seed=ev.seed)
        returns[d] = res.returns
    done = {"episodes": ev.episodes, "seed": ev.seed, "returns": returns}
    _write_json(path, done)
    log(f"[benchmark] {out}: final eval " + "  ".join(f"{d}={np.mean(r):.2f}" for d, r in returns.items()))
    return done


def run_benchmark(plan: Plan, out_root: str | os.PathLike, *, log: Callable[[str], None] | None = None) -> Path:
    """Train and evaluate every run of ``plan`` (skipping finished ones), then write the reports.

    Needs ray running (``ray.init``) for the env runners. Returns ``<out_root>/<plan.name>``.
    """
    log = log or (lambda s: print(s, file=sys.stderr, flush=True))
    bench_dir = Path(out_root) / plan.name
    plan.check_configs()
    start = time.time()
    for i, (env, method, seed) in enumerate(plan.runs(), 1):
        out = run_dir(bench_dir, env, method, seed)
        log(f"[benchmark] run {i}/{len(plan.runs())}: {env} {method} seed {seed} ({time.time() - start:.0f} s)")
        train_run(plan, env, method, seed, out, log=log)
        evaluate_run(plan, env, out, log=log)
    write_reports(plan, bench_dir, log=log)
    log(f"[benchmark] done in {time.time() - start:.0f} s: {bench_dir}")
    return bench_dir


# ====================================================================== reports
def collect(plan: Plan, bench_dir: Path) -> tuple[pd.DataFrame, pd.DataFrame, list[str]]:
    """``(results, curves, missing)`` from the run folders (frames as ``results.csv`` / ``curves.csv``)."""
    from rllib_ff.experiment import EVAL_CSV, domain_columns

    results, curves, missing = [], [], []
    for env, method, seed in plan.runs():
        out = run_dir(bench_dir, env, method, seed)
        path = out / FINAL_EVAL
        if not path.exists() or not (out / EVAL_CSV).exists():
            missing.append(f"{env}/{method}/seed{seed}")
            continue
        done = json.loads(path.read_text())
        ev = pd.read_csv(out / EVAL_CSV)
        env_steps = int(ev["env_steps"].iloc[-1])
        for d in EVAL_DOMAINS:
            for i, r in enumerate(done["returns"][d]):
                results.append((env, d, benchmark_label(env, d), method, seed, i, done["seed"] + i, r, env_steps))
        for d in EVAL_DOMAINS:
            mean_col, std_col = domain_columns(d)
            if mean_col not in ev:
                continue
            for point, (steps, mean, std) in enumerate(zip(ev["env_steps"], ev[mean_col], ev[std_col])):
                curves.append((env, method, seed, point, int(steps), d, float(mean), float(std)))
    return (
        pd.DataFrame(results, columns=list(RESULT_COLUMNS)),
        pd.DataFrame(curves, columns=list(CURVE_COLUMNS)),
        missing,
    )


def curve_summary(curves: pd.DataFrame) -> pd.DataFrame:
    """Per env, domain, method and evaluation point: mean env steps, mean and std (ddof=0) over seeds."""
    g = curves.groupby(["env", "domain", "method", "point"], sort=False)
    return pd.DataFrame(
        {
            "env_steps": g["env_steps"].mean(),
            "mean": g["team_return_mean"].mean(),
            "std": g["team_return_mean"].std(ddof=0),
            "n_seeds": g.size(),
        }
    ).reset_index()


def _figure(plan: Plan, title: str) -> tuple[Any, np.ndarray]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rows, cols = len(plan.envs), len(OOD_DOMAINS)
    fig = Figure(figsize=(5.0 * cols, 3.4 * rows + 0.8), layout="constrained")
    FigureCanvasAgg(fig)
    axes = np.asarray(fig.subplots(rows, cols, squeeze=False))
    fig.suptitle(title)
    return fig, axes


def _colors(methods: Sequence[str]) -> dict[str, Any]:
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return {m: cmap(i % 10) for i, m in enumerate(methods)}


def _save_png(fig: Any, path: Path) -> None:
    from mpev2.fileio import atomic_file

    with atomic_file(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png", dpi=110)


def plot_curves(plan: Plan, curves: pd.DataFrame, path: Path) -> Path:
    """``curves.png`` (see the module docstring)."""
    fig, axes = _figure(plan, f"{plan.name}: greedy team return during in-domain training, OOD evaluation")
    colors = _colors(plan.methods)
    summary = curve_summary(curves) if len(curves) else curves
    for (r, env), (c, domain) in ((x, y) for x in enumerate(plan.envs) for y in enumerate(OOD_DOMAINS)):
        ax = axes[r, c]
        for m in plan.methods:
            s = summary[(summary["env"] == env) & (summary["domain"] == domain) & (summary["method"] == m)]
            if s.empty:
                continue
            s = s.sort_values("point")
            x, y, sd = s["env_steps"].to_numpy(), s["mean"].to_numpy(), s["std"].to_numpy()
            ax.plot(x, y, color=colors[m], label=m, marker="o", markersize=3)
            ax.fill_between(x, y - sd, y + sd, color=colors[m], alpha=0.2, linewidth=0)
        ax.set_title(benchmark_label(env, domain))
        ax.set_xlabel("env steps")
        ax.set_ylabel("team return")
        ax.grid(alpha=0.3)
    by_label = {}  # one legend entry per method, from whichever subplot has it
    for ax in axes.ravel():
        for h, label in zip(*ax.get_legend_handles_labels()):
            by_label.setdefault(label, h)
    handles = [by_label[m] for m in plan.methods if m in by_label]
    if handles:
        fig.legend(handles=handles, loc="outside lower center", ncols=min(len(handles), 6))
    _save_png(fig, path)
    return path


def plot_boxplot(plan: Plan, results: pd.DataFrame, path: Path) -> Path:
    """``boxplot.png``: per benchmark, per method, the box of the per-seed final returns (raw)."""
    fig, axes = _figure(plan, f"{plan.name}: final greedy team return per seed (mean over episodes)")
    colors = _colors(plan.methods)
    per_seed = per_seed_means(results) if len(results) else results
    rng = np.random.default_rng(0)
    for (r, env), (c, domain) in ((x, y) for x in enumerate(plan.envs) for y in enumerate(OOD_DOMAINS)):
        ax = axes[r, c]
        data, pos = [], []
        for i, m in enumerate(plan.methods):
            v = per_seed[(per_seed["env"] == env) & (per_seed["domain"] == domain) & (per_seed["method"] == m)]
            if not v.empty:
                data.append(v["team_return"].to_numpy())
                pos.append(i)
        if data:
            boxes = ax.boxplot(
                data, positions=pos, widths=0.5, patch_artist=True, showfliers=False, medianprops={"color": "black"}
            )
            for patch, i in zip(boxes["boxes"], pos):
                patch.set_facecolor(colors[plan.methods[i]])
                patch.set_alpha(0.35)
            for vals, i in zip(data, pos):
                ax.scatter(i + rng.uniform(-0.08, 0.08, len(vals)), vals, color=colors[plan.methods[i]], s=14, zorder=3)
        ax.set_xticks(range(len(plan.methods)), plan.methods, rotation=20)
        ax.set_xlim(-0.6, len(plan.methods) - 0.4)
        ax.set_title(benchmark_label(env, domain))
        ax.set_ylabel("team return")
        ax.grid(alpha=0.3, axis="y")
    _save_png(fig, path)
    return path


def _report_header(plan: Plan, missing: Sequence[str]) -> list[str]:
    budgets = sorted({(b.total_env_steps, b.test_interval, b.test_episodes) for b in plan.budgets.values()})
    budget = "; ".join(f"{t} env steps (periodic evaluation every {i}, {e} episodes)" for t, i, e in budgets)
    lines = [
        f"Plan `{plan.name}` ({plan.source}): in-domain training, {budget}; seeds {list(plan.seeds)}; "
        f"final greedy evaluation {plan.evaluation.episodes} episodes per benchmark, reset seeds "
        f"{plan.evaluation.seed}..{plan.evaluation.seed + plan.evaluation.episodes - 1}.",
    ]
    if plan.overrides:
        lines.append(f"Overrides for every run: `{json.dumps(dict(plan.overrides))}`.")
    if missing:
        lines.append(f"**Missing runs ({len(missing)}), not in these numbers:** {', '.join(missing)}.")
    return lines


def write_reports(
    plan: Plan, bench_dir: str | os.PathLike, *, allow_missing: bool = False, log: Callable[[str], None] | None = None
) -> dict[str, Path]:
    """Write ``REPORT_FILES`` into ``bench_dir`` from its finished runs (see the module docstring)."""
    from rllib_ff.experiment import atomic_write_text

    log = log or (lambda s: print(s, file=sys.stderr, flush=True))
    bench_dir = Path(bench_dir)
    results, curves, missing = collect(plan, bench_dir)
    if missing and not allow_missing:
        raise ValueError(f"{bench_dir}: runs without a final evaluation: {missing}")
    if results.empty:
        raise ValueError(f"{bench_dir}: no finished runs of plan {plan.source} to report")
    header = _report_header(plan, missing)
    n_seeds = results.groupby(["env", "method"])["seed"].nunique()
    seeds_note = f"{n_seeds.min()}" if n_seeds.min() == n_seeds.max() else f"{n_seeds.min()}-{n_seeds.max()}"
    table = [
        f"# {plan.name}: greedy team return on the OOD benchmarks",
        "",
        *header,
        "",
        f"Cell: mean ± std (ddof=0) over {seeds_note} training seed(s) of each seed's mean team return over its "
        f"{plan.evaluation.episodes} evaluation episodes. Higher is better; best per column **bold**, second "
        "<u>underlined</u> (on the printed means; ties share the mark).",
        "",
        format_table(results, plan.methods, plan.envs),
        "",
        "## In-domain (the training domain, for reference)",
        "",
        format_table(results, plan.methods, plan.envs, domains=("in_domain",)),
        "",
    ]
    iqm_lines = [
        f"# {plan.name}: interquartile mean (IQM) of the team return on the OOD benchmarks",
        "",
        *header,
        "",
        "Cell: IQM (mean of the middle 50 %, floor(n/4) cut at each end) of all evaluation episodes of all seeds "
        f"pooled [95 % percentile bootstrap CI, {BOOTSTRAP_RESAMPLES} resamples of seeds, then of episodes within "
        "each seed]. Best per column **bold**, second <u>underlined</u>.",
        "",
        format_iqm_table(results, plan.methods, plan.envs),
        "",
    ]
    paths = {name: bench_dir / name for name in REPORT_FILES}
    atomic_write_text(paths[RESULTS_CSV], results.to_csv(index=False))
    atomic_write_text(paths[CURVES_CSV], curves.to_csv(index=False))
    atomic_write_text(paths[TABLE_MD], "\n".join(table))
    atomic_write_text(paths[IQM_MD], "\n".join(iqm_lines))
    plot_curves(plan, curves, paths[CURVES_PNG])
    plot_boxplot(plan, results, paths[BOXPLOT_PNG])
    log(
        f"[benchmark] wrote {', '.join(REPORT_FILES)} in {bench_dir}"
        + (f" ({len(missing)} missing)" if missing else "")
    )
    return paths
