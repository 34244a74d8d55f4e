"""Statistics of the final evaluation and of the curves (see the package docstring, :mod:`rllib_ff.benchmark`).

Why scipy and not rliable (the library that defined IQM for RL): scipy is already a dependency
(Ray needs it) and ``scipy.stats.trim_mean(x, 0.25)`` is exactly rliable's IQM (``floor(n/4)`` cut
at each end); rliable would pull in more (arch, seaborn, ...) for two functions.

Why not ``scipy.stats.bootstrap`` for the CI: it resamples the observations of one level (each
sample independently, along one axis); our CI resamples two nested levels (seeds, then episodes
within each drawn seed), which it cannot express. So the resampling stays here (numpy, fixed rng
seed), with scipy's ``trim_mean`` as the statistic of every resample.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd
from scipy import stats as sps

from rllib_ff.benchmark.plan import OOD_DOMAINS, benchmark_label

BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 0
#: The share cut at each end for the IQM (rliable's definition: the middle 50 %).
IQM_TRIM = 0.25


def iqm(values: Sequence[float] | np.ndarray) -> float:
    """Interquartile mean: mean of the sorted values with ``floor(n / 4)`` cut at each end."""
    x = np.asarray(values, dtype=float).ravel()
    if x.size == 0:
        return float("nan")
    return float(sps.trim_mean(x, IQM_TRIM))


def iqm_bootstrap_ci(
    per_seed: Sequence[Sequence[float]] | np.ndarray,
    *,
    confidence: float = 0.95,
    resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> tuple[float, float]:
    """Percentile bootstrap CI of the pooled IQM of ``per_seed`` (seeds x episodes).

    Each resample draws the seeds with replacement, then within each drawn seed its episodes
    with replacement, and takes the IQM of all drawn returns pooled (hierarchical: see the module
    docstring for why this is not ``scipy.stats.bootstrap``).
    """
    data = np.asarray(per_seed, dtype=float)
    if data.ndim != 2 or data.size == 0:
        raise ValueError(f"per_seed must be a non-empty (seeds, episodes) array, got shape {data.shape}")
    n_seeds, n_eps = data.shape
    rng = np.random.default_rng(seed)
    seed_idx = rng.integers(0, n_seeds, size=(resamples, n_seeds, 1))
    ep_idx = rng.integers(0, n_eps, size=(resamples, n_seeds, n_eps))
    stats = sps.trim_mean(data[seed_idx, ep_idx].reshape(resamples, n_seeds * n_eps), IQM_TRIM, axis=1)
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(stats, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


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


def difference_summary(
    results: pd.DataFrame, *, baseline: str, method: str, domains: Sequence[str] = OOD_DOMAINS
) -> pd.DataFrame:
    """``method`` against ``baseline`` per (env, domain in ``domains``), over training seeds.

    Columns ``env, domain, benchmark, baseline_mean, method_mean, diff`` (``method_mean -
    baseline_mean``, the means over seeds of the per-seed mean returns), ``se`` (Welch's standard
    error of that difference, ``sqrt(s_m^2 / n_m + s_b^2 / n_b)`` with the sample variances,
    ddof=1, of the per-seed means; NaN with fewer than two seeds of either), ``n_baseline``,
    ``n_method`` (seeds). Seeds are not paired: the two methods' runs share only their seed numbers.
    """
    per_seed = per_seed_means(results[results["domain"].isin(domains)])
    rows = []
    for (env, domain), grp in per_seed.groupby(["env", "domain"], sort=False):
        b = grp.loc[grp["method"] == baseline, "team_return"].to_numpy()
        m = grp.loc[grp["method"] == method, "team_return"].to_numpy()
        if not len(b) or not len(m):
            continue
        se = float("nan")
        if len(b) > 1 and len(m) > 1:
            se = float(np.sqrt(m.var(ddof=1) / len(m) + b.var(ddof=1) / len(b)))
        rows.append(
            {
                "env": env,
                "domain": domain,
                "benchmark": benchmark_label(env, domain),
                "baseline_mean": float(b.mean()),
                "method_mean": float(m.mean()),
                "diff": float(m.mean() - b.mean()),
                "se": se,
                "n_baseline": len(b),
                "n_method": len(m),
            }
        )
    return pd.DataFrame(rows)


def curve_summary(curves: pd.DataFrame) -> pd.DataFrame:
    """Per env, domain, method and evaluation point: mean env steps, and over seeds the mean, std
    (ddof=0), ``min`` and ``max`` of the seeds' greedy returns."""
    g = curves.groupby(["env", "domain", "method", "point"], sort=False)
    return pd.DataFrame(
        {
            "env_steps": g["env_steps"].mean(),
            "mean": g["team_return_mean"].mean(),
            "std": g["team_return_mean"].std(ddof=0),
            "min": g["team_return_mean"].min(),
            "max": g["team_return_mean"].max(),
            "n_seeds": g.size(),
        }
    ).reset_index()


def uncertainty_points(results: pd.DataFrame, *, domains: Sequence[str] = OOD_DOMAINS) -> pd.DataFrame:
    """The points of ``uncertainty.png``: one row per (env, domain in ``domains``, method), with ``benchmark``
    (its label), ``mean`` and ``std`` (ddof=0) over seeds of the per-seed mean returns (as
    :func:`seed_summary`) and ``n_seeds``."""
    points = seed_summary(results[results["domain"].isin(domains)])
    points.insert(2, "benchmark", [benchmark_label(e, d) for e, d in zip(points["env"], points["domain"])])
    return points


def fit_slope(x: Sequence[float] | np.ndarray, y: Sequence[float] | np.ndarray) -> tuple[float, float]:
    """``(slope, intercept)`` of the least-squares line ``y = slope * x + intercept``; NaNs with under two
    distinct ``x`` (no line through them)."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if x.size < 2 or np.unique(x).size < 2:
        return float("nan"), float("nan")
    fit = sps.linregress(x, y)
    return float(fit.slope), float(fit.intercept)
