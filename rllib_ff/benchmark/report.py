"""The report files: markdown tables, results/curves CSVs, :func:`write_reports` (see :mod:`rllib_ff.benchmark`)."""

from __future__ import annotations

import json
import os
import re
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from rllib_ff.benchmark.plan import (
    EVAL_DOMAINS,
    FF_EVAL_RETURNS,
    FINAL_EVAL,
    OOD_DOMAINS,
    RUN_SPEC,
    Plan,
    benchmark_label,
    run_dir,
)
from rllib_ff.benchmark.plots import plot_boxplot, plot_curves, plot_uncertainty
from rllib_ff.benchmark.stats import BOOTSTRAP_RESAMPLES, difference_summary, iqm_summary, seed_summary
from rllib_ff.configs import FF_EVAL_SUFFIX, is_int
from rllib_ff.metrics import ENV_STEPS

RESULTS_CSV = "results.csv"
CURVES_CSV = "curves.csv"
TABLE_MD = "table.md"
IQM_MD = "iqm.md"
CURVES_PNG = "curves.png"
BOXPLOT_PNG = "boxplot.png"
UNCERTAINTY_PNG = "uncertainty.png"
REPORT_FILES = (RESULTS_CSV, CURVES_CSV, TABLE_MD, IQM_MD, CURVES_PNG, BOXPLOT_PNG, UNCERTAINTY_PNG)
RESULT_COLUMNS = ("env", "domain", "benchmark", "method", "seed", "episode", "eval_seed", "team_return", "env_steps")
CURVE_COLUMNS = ("env", "method", "seed", "point", "env_steps", "domain", "team_return_mean", "team_return_std")
DECIMALS = 2
BEST, SECOND = "best", "second"
MISSING = "n/a"  # a table cell without finished runs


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


def _is_number(x: object) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def read_final_eval(path: Path) -> dict:
    """A run's ``final_eval.json``: ``{"seed": int, "returns": {<domain>: [number, ...]}}`` with every
    domain of ``EVAL_DOMAINS``; ``ValueError`` naming the file and what is wrong (truncated JSON, a
    missing domain, a non-number)."""
    try:
        done = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not readable JSON ({type(e).__name__}: {e})") from e
    returns = done.get("returns") if isinstance(done, dict) else None
    if not isinstance(returns, dict) or not is_int(done.get("seed")):
        raise ValueError(f"{path}: expected keys 'seed' (an int) and 'returns' (a mapping of domain to returns)")
    for d in EVAL_DOMAINS:
        r = returns.get(d)
        if not isinstance(r, list) or not r or not all(map(_is_number, r)):
            raise ValueError(f"{path}: returns.{d} must be a non-empty list of numbers, got {r!r}")
    return done


def read_eval_csv(path: Path, columns: Sequence[str]) -> pd.DataFrame:
    """A run's ``eval.csv`` with every one of ``columns`` it has numeric (``env_steps`` required);
    ``ValueError`` naming the file, and the line for a value that is missing or not a number."""
    try:
        ev = pd.read_csv(path)
    except (OSError, ValueError) as e:  # pandas' ParserError and EmptyDataError are ValueErrors
        raise ValueError(f"{path}: not a readable CSV ({type(e).__name__}: {e})") from e
    if ENV_STEPS not in ev or ev.empty:
        raise ValueError(f"{path}: no {ENV_STEPS!r} column or no rows; columns: {list(ev.columns)}")
    for col in [c for c in columns if c in ev]:
        values = pd.to_numeric(ev[col], errors="coerce")
        bad = np.flatnonzero(values.isna().to_numpy())  # the evaluation writes every one of these columns
        if bad.size:
            i = int(bad[0])
            raise ValueError(f"{path}: line {i + 2}: {col}={ev[col].iloc[i]!r} is missing or not a number")
        ev[col] = values
    return ev


def _differences(want: object, have: object, field: str) -> list[tuple[str, object, object]]:
    """``(field, plan's value, data's value)`` for every leaf where ``have`` differs from ``want``."""
    if isinstance(want, dict) and isinstance(have, dict):
        keys = list(want) + [k for k in have if k not in want]
        return [d for k in keys for d in _differences(want.get(k), have.get(k), f"{field}.{k}")]
    return [] if want == have else [(field, want, have)]


def check_run_against_plan(plan: Plan, env: str, method: str, seed: int, out: Path, done: Mapping) -> None:
    """``ValueError`` unless the run in ``out`` is the one ``plan`` describes: its ``run.json``
    (env, method, seed, budget, overrides, eval domains) equals :meth:`Plan.run_spec` and its
    final evaluation (``done``) has the plan's episodes and seed. The message names the run, the
    file, the field, the plan's value and the data's, so a report is never labelled with a plan's
    numbers that its data do not have."""
    name = f"{env}/{method}/seed{seed}"
    spec_path = out / RUN_SPEC
    try:
        recorded = json.loads(spec_path.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"run {name}: {spec_path} is missing or not readable JSON ({type(e).__name__}: {e})") from e
    wanted = json.loads(json.dumps(plan.run_spec(env, method, seed)))
    ev = plan.evaluation
    found = [(spec_path, *d) for d in _differences(wanted, recorded, "run")]
    found += [
        (out / FINAL_EVAL, *d)
        for d in _differences(
            {"episodes": ev.episodes, "seed": ev.seed}, {k: done.get(k) for k in ("episodes", "seed")}, "final_eval"
        )
    ]
    if found:
        details = "; ".join(
            f"{path}: {field} is {have!r} in the data, {want!r} in the plan" for path, field, want, have in found
        )
        raise ValueError(
            f"run {name} does not match plan {plan.source}: {details}. Report it with the plan it was run with, "
            "or run the plan again into another --out"
        )


def collect(plan: Plan, bench_dir: Path) -> tuple[pd.DataFrame, pd.DataFrame, list[str]]:
    """``(results, curves, missing)`` from the run folders (frames as ``results.csv`` / ``curves.csv``);
    a damaged ``final_eval.json`` or ``eval.csv`` is a ``ValueError`` naming the file
    (:func:`read_final_eval`, :func:`read_eval_csv`), a run that is not the plan's (another budget,
    overrides, eval domains, final-evaluation episodes or seed) one naming the run, field and both
    values (:func:`check_run_against_plan`)."""
    from rllib_ff.experiment import domain_columns
    from rllib_ff.run_folder import EVAL_CSV

    results, curves, missing = [], [], []
    columns = [ENV_STEPS, *(c for d in EVAL_DOMAINS for c in domain_columns(d))]
    for env, method, seed in plan.runs():
        out = run_dir(bench_dir, env, method, seed)
        path = out / FINAL_EVAL
        if not path.exists() or not (out / EVAL_CSV).exists():
            missing.append(f"{env}/{method}/seed{seed}")
            continue
        done = read_final_eval(path)
        check_run_against_plan(plan, env, method, seed, out, done)
        ev = read_eval_csv(out / EVAL_CSV, columns)
        env_steps = int(ev[ENV_STEPS].iloc[-1])
        evaluations = [(method, done["returns"])]
        if FF_EVAL_RETURNS in done:  # a run without FlickerFusion, evaluated through its view too
            evaluations.append((method + FF_EVAL_SUFFIX, done[FF_EVAL_RETURNS]))
        for name, returns in evaluations:
            for d in EVAL_DOMAINS:
                for i, r in enumerate(returns[d]):
                    results.append((env, d, benchmark_label(env, d), name, seed, i, done["seed"] + i, r, env_steps))
        for d in EVAL_DOMAINS:
            mean_col, std_col = domain_columns(d)
            if mean_col not in ev:
                continue
            for point, (steps, mean, std) in enumerate(zip(ev[ENV_STEPS], ev[mean_col], ev[std_col])):
                curves.append((env, method, seed, point, int(steps), d, float(mean), float(std)))
    return (
        pd.DataFrame(results, columns=list(RESULT_COLUMNS)),
        pd.DataFrame(curves, columns=list(CURVE_COLUMNS)),
        missing,
    )


def report_methods(plan: Plan, results: pd.DataFrame) -> list[str]:
    """The table rows: the plan's methods in order, each followed by its evaluation-time-dropout-only
    row (``<method>+ff_eval``) where the results have one."""
    present = set(results["method"])
    return [n for m in plan.methods for n in (m, m + FF_EVAL_SUFFIX) if n == m or n in present]


def format_differences(results: pd.DataFrame, methods: Sequence[str]) -> list[str]:
    """Markdown lines: every method after the first against the first (the baseline) on the OOD
    benchmarks (:func:`difference_summary`), and in how many cells its mean is at or above."""
    baseline, lines = methods[0], []
    for method in methods[1:]:
        diff = difference_summary(results, baseline=baseline, method=method)
        if diff.empty:
            continue
        at_or_above = int((diff["diff"] >= 0).sum())
        lines += [
            f"## {method} against {baseline}",
            "",
            f"`{method}`'s mean is at or above `{baseline}`'s in **{at_or_above} of {len(diff)}** OOD benchmarks.",
            "Difference = its mean minus the baseline's (means over seeds of each seed's mean team return), ± "
            "Welch's standard error over seeds.",
            "",
            "| benchmark | " + f"{baseline} | {method} | difference ± SE | seeds |",
            "|---|---|---|---|---|",
        ]
        for r in diff.itertuples():
            se = MISSING if np.isnan(r.se) else fmt(r.se)
            lines.append(
                f"| {r.benchmark} | {fmt(r.baseline_mean)} | {fmt(r.method_mean)} | {r.diff:+.{DECIMALS}f} ± {se} "
                f"| {r.n_baseline} / {r.n_method} |"
            )
        lines.append("")
    return lines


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
    from rllib_ff.run_folder import atomic_write_text

    log = log or (lambda s: print(s, file=sys.stderr, flush=True))
    bench_dir = Path(bench_dir)
    results, curves, missing = collect(plan, bench_dir)
    if missing and not allow_missing:
        raise ValueError(f"{bench_dir}: runs without a final evaluation: {missing}")
    if results.empty:
        raise ValueError(f"{bench_dir}: no finished runs of plan {plan.source} to report")
    header = _report_header(plan, missing)
    methods = report_methods(plan, results)
    if any(m.endswith(FF_EVAL_SUFFIX) for m in methods):
        header.append(
            f"`<method>{FF_EVAL_SUFFIX}`: that method's final checkpoints (trained without FlickerFusion) evaluated "
            "through FlickerFusion's domain-aware view, on the same episodes: FlickerFusion at evaluation only."
        )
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
        format_table(results, methods, plan.envs),
        "",
        *format_differences(results, methods),
        "## In-domain (the training domain, for reference)",
        "",
        format_table(results, methods, plan.envs, domains=("in_domain",)),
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
        format_iqm_table(results, methods, plan.envs),
        "",
    ]
    paths = {name: bench_dir / name for name in REPORT_FILES}
    atomic_write_text(paths[RESULTS_CSV], results.to_csv(index=False))
    atomic_write_text(paths[CURVES_CSV], curves.to_csv(index=False))
    atomic_write_text(paths[TABLE_MD], "\n".join(table))
    atomic_write_text(paths[IQM_MD], "\n".join(iqm_lines))
    plot_curves(plan, curves, paths[CURVES_PNG])
    trained = results[results["method"].isin(plan.methods)]  # the figures show the trained methods only
    plot_boxplot(plan, trained, paths[BOXPLOT_PNG])
    plot_uncertainty(plan, trained, paths[UNCERTAINTY_PNG])
    log(
        f"[benchmark] wrote {', '.join(REPORT_FILES)} in {bench_dir}"
        + (f" ({len(missing)} missing)" if missing else "")
    )
    return paths
