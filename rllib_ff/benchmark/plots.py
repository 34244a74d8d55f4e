"""The report's plots (see :mod:`rllib_ff.benchmark`): matplotlib's Agg backend, no pyplot.

Methods appear by their display names (:func:`rllib_ff.configs.display_name`: ``QMIX-MLP``,
``FF-MLP``, ...). ``curves.png``: per benchmark the mean over seeds of the periodic greedy
evaluations, the band the range over seeds (lowest to highest seed at each point; the axis label
says over how many): with 2-5 seeds a ±1 std band of a skewed spread reaches values no seed had
(QMIX-MLP on Tag: above 0, which no run scores), a range never does; a panel whose values
dwarf its final means (Tag: -20000 early, a few hundred at the end) gets a symlog
y axis (linear near 0, logarithmic beyond), so the final gap stays visible. ``uncertainty.png``:
the least-squares lines are drawn only where they are >= 0 (a std is never negative).
:func:`curves_figure` / :func:`uncertainty_figure` build the figures that the ``plot_*`` functions
save (a test reads labels and lines from them).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from rllib_ff.benchmark.plan import OOD_DOMAINS, Plan, benchmark_label
from rllib_ff.benchmark.stats import curve_summary, fit_slope, per_seed_means, uncertainty_points
from rllib_ff.configs import display_name

#: A panel whose largest |value| exceeds this many times its median |final mean| gets a symlog y axis.
SYMLOG_SPAN_RATIO = 20.0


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


def _seeds_text(counts: Sequence[int]) -> str:
    lo, hi = (min(counts), max(counts)) if len(counts) else (0, 0)
    return f"{lo} seed{'s' if hi != 1 else ''}" if lo == hi else f"{lo}-{hi} seeds"


def symlog_threshold(values: np.ndarray, finals: np.ndarray) -> float | None:
    """The symlog axis' linear range for a panel (see the module docstring), or None for a linear axis:
    when the largest ``|value|`` (bands included) exceeds :data:`SYMLOG_SPAN_RATIO` times the median
    ``|final mean|`` (each method's last point), a power of ten about the size of the final values."""
    values, finals = values[np.isfinite(values)], finals[np.isfinite(finals)]
    if not len(values) or not len(finals):
        return None
    final = max(float(np.median(np.abs(finals))), 1.0)
    if np.abs(values).max() <= SYMLOG_SPAN_RATIO * final:
        return None
    return float(10 ** np.floor(np.log10(final)))


def plot_curves(plan: Plan, curves: pd.DataFrame, path: Path) -> Path:
    """``curves.png`` (see the module docstring)."""
    _save_png(curves_figure(plan, curves), path)
    return path


def curves_figure(plan: Plan, curves: pd.DataFrame) -> Any:
    """The figure of ``curves.png``."""
    fig, axes = _figure(plan, f"{plan.name}: greedy team return during in-domain training, OOD evaluation")
    colors = _colors(plan.methods)
    summary = curve_summary(curves) if len(curves) else curves
    for (r, env), (c, domain) in ((x, y) for x in enumerate(plan.envs) for y in enumerate(OOD_DOMAINS)):
        ax = axes[r, c]
        seeds, values, finals = [], [], []
        for m in plan.methods:
            s = summary[(summary["env"] == env) & (summary["domain"] == domain) & (summary["method"] == m)]
            if s.empty:
                continue
            s = s.sort_values("point")
            x, y = s["env_steps"].to_numpy(), s["mean"].to_numpy()
            lo, hi = s["min"].to_numpy(), s["max"].to_numpy()
            ax.plot(x, y, color=colors[m], label=display_name(m), marker="o", markersize=3)
            ax.fill_between(x, lo, hi, color=colors[m], alpha=0.2, linewidth=0)
            seeds.append(int(s["n_seeds"].max()))
            values += [lo, hi]
            finals.append(y[-1])
        ax.set_title(benchmark_label(env, domain))
        ax.set_xlabel("env steps")
        ax.set_ylabel(f"team return (mean, band: range\nover {_seeds_text(seeds)})")
        if values and (linthresh := symlog_threshold(np.concatenate(values), np.array(finals))):
            ax.set_yscale("symlog", linthresh=linthresh)
            ax.set_ylabel(ax.get_ylabel() + f"; symlog, linear within ±{linthresh:g}")
        ax.grid(alpha=0.3)
    by_label = {}  # one legend entry per method, from whichever subplot has it
    for ax in axes.ravel():
        for h, label in zip(*ax.get_legend_handles_labels()):
            by_label.setdefault(label, h)
    handles = [by_label[display_name(m)] for m in plan.methods if display_name(m) in by_label]
    if handles:
        fig.legend(handles=handles, loc="outside lower center", ncols=min(len(handles), 6))
    return fig


def _method_boxes(
    ax: Any, plan: Plan, values: Sequence[np.ndarray], colors: dict[str, Any], *, jitter: np.random.Generator | None
) -> None:
    """One box per method (x = its index in the plan) of ``values[i]`` (empty: no box), with the points
    drawn over it, spread sideways by ``jitter`` when given; x axis labelled by method."""
    pos = [i for i, v in enumerate(values) if len(v)]
    data = [values[i] for i in pos]
    if data:
        boxes = ax.boxplot(
            data, positions=pos, widths=0.5, patch_artist=True, showfliers=False, medianprops={"color": "black"}
        )
        for patch, i in zip(boxes["boxes"], pos):
            patch.set_facecolor(colors[plan.methods[i]])
            patch.set_alpha(0.35)
        for vals, i in zip(data, pos):
            x = i + (jitter.uniform(-0.08, 0.08, len(vals)) if jitter is not None else np.zeros(len(vals)))
            ax.scatter(x, vals, color=colors[plan.methods[i]], s=14, zorder=3)
    ax.set_xticks(range(len(plan.methods)), [display_name(m) for m in plan.methods], rotation=20)
    ax.set_xlim(-0.6, len(plan.methods) - 0.4)


def plot_boxplot(plan: Plan, results: pd.DataFrame, path: Path) -> Path:
    """``boxplot.png``: per benchmark, per method, the box of the per-seed final returns (raw)."""
    fig, axes = _figure(plan, f"{plan.name}: final greedy team return per seed (mean over episodes)")
    colors = _colors(plan.methods)
    per_seed = per_seed_means(results) if len(results) else results
    rng = np.random.default_rng(0)
    for (r, env), (c, domain) in ((x, y) for x in enumerate(plan.envs) for y in enumerate(OOD_DOMAINS)):
        ax = axes[r, c]
        values = [np.array([])] * len(plan.methods)
        if len(per_seed):
            cell = per_seed[(per_seed["env"] == env) & (per_seed["domain"] == domain)]
            values = [cell.loc[cell["method"] == m, "team_return"].to_numpy() for m in plan.methods]
        _method_boxes(ax, plan, values, colors, jitter=rng)
        ax.set_title(benchmark_label(env, domain))
        ax.set_ylabel("team return")
        ax.grid(alpha=0.3, axis="y")
    _save_png(fig, path)
    return path


def plot_uncertainty(plan: Plan, results: pd.DataFrame, path: Path) -> Path:
    """``uncertainty.png``: left, per (method, OOD benchmark) the std over seeds of the per-seed mean returns
    against their mean, one least-squares line per method (slope in the legend) and one over all
    points (slope in the title); right, per method the box of those stds over the benchmarks.

    The points are :func:`~rllib_ff.benchmark.stats.uncertainty_points`, the lines
    :func:`~rllib_ff.benchmark.stats.fit_slope` (so a test can recompute what is drawn), drawn
    where they are >= 0.
    """
    _save_png(uncertainty_figure(plan, results), path)
    return path


def _nonnegative_line(ax: Any, lo: float, hi: float, slope: float, intercept: float, **style: Any) -> None:
    """The line ``slope * x + intercept`` over ``[lo, hi]``, only where it is >= 0."""
    xs = np.linspace(lo, hi, 200)
    ys = slope * xs + intercept
    keep = ys >= 0
    if keep.any():
        ax.plot(xs[keep], ys[keep], **style)


def uncertainty_figure(plan: Plan, results: pd.DataFrame) -> Any:
    """The figure of ``uncertainty.png``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    points = uncertainty_points(results)
    slope_all, intercept_all = fit_slope(points["mean"], points["std"])
    fig = Figure(figsize=(11.0, 4.4), layout="constrained")
    FigureCanvasAgg(fig)
    scatter, box = fig.subplots(1, 2, gridspec_kw={"width_ratios": [3, 2]})
    fig.suptitle(f"{plan.name}: uncertainty over seeds vs mean team return (OOD benchmarks)")
    colors = _colors(plan.methods)
    span = np.array([points["mean"].min(), points["mean"].max()]) if len(points) else np.array([])
    for m in plan.methods:
        p = points[points["method"] == m]
        if p.empty:
            continue
        slope, intercept = fit_slope(p["mean"], p["std"])
        name = display_name(m)
        label = f"{name} (slope {slope:.3f})" if np.isfinite(slope) else f"{name} (no line: <2 distinct means)"
        scatter.scatter(p["mean"], p["std"], color=colors[m], s=22, zorder=3, label=label)
        if np.isfinite(slope):
            _nonnegative_line(
                scatter, p["mean"].min(), p["mean"].max(), slope, intercept, color=colors[m], linewidth=1.2
            )
    if np.isfinite(slope_all):
        _nonnegative_line(
            scatter, *span, slope_all, intercept_all, color="black", linestyle="--", linewidth=1, label="all"
        )
    all_text = f"{slope_all:.3f}" if np.isfinite(slope_all) else "n/a"
    scatter.set_title(f"per (method, benchmark); least-squares slope over all points {all_text}")
    scatter.set_xlabel("mean team return over seeds")
    scatter.set_ylabel("std over seeds (ddof=0)")
    scatter.grid(alpha=0.3)
    if len(points):
        scatter.legend(fontsize=8)
    values = [points.loc[points["method"] == m, "std"].to_numpy() for m in plan.methods]
    _method_boxes(box, plan, values, colors, jitter=None)
    box.set_title("per-benchmark std over seeds, by method")
    box.set_ylabel("std over seeds (ddof=0)")
    box.grid(alpha=0.3, axis="y")
    for ax in (scatter, box):
        ax.set_ylim(bottom=0)
    return fig
