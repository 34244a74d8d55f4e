"""The paper-style results pipeline: train every (env, method, seed) of a plan, evaluate OOD, report.

    python scripts/benchmark.py plans/small.yaml [--out runs/benchmark] [--storage DIR] [--only-report]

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
``rllib_ff.rollout.EVAL_SEED_OFFSET``). ``overrides`` is optional (default ``{}``); it may not
set ``backbone`` or ``flicker_fusion`` (those define the methods); :meth:`Plan.check_configs`
builds and validates every run's ``QMIXConfig`` before any training starts.

What :func:`run_benchmark` does, for each env, seed and method (in that nesting, so that an
interrupted benchmark has the methods equally far), each run a Ray Tune trial of its own, as many
at once as the Ray cluster fits (:mod:`rllib_ff.benchmark.trials`: scheduling, retries, the
``trial.json`` record of where and when a run trained, the storage folder and collecting from it):

1. trains ``build_config(env, method, seed=seed, overrides=plan.overrides)`` in-domain with
   ``rllib_ff.experiment.run(..., eval_domains=("in_domain", "ood1", "ood2"))`` into
   ``<out>/<name>/runs/<env>/<method>/seed<seed>/`` (``eval.csv``: the periodic greedy
   evaluation in every domain; ``checkpoint``, saved at every periodic evaluation; ``run.json``:
   the run's spec; ``trial.json``: the trial's node and start/end time). A finished run (its
   checkpoint says so: ``rllib_ff.run_folder.is_finished``) with its final evaluation is skipped
   (not even scheduled); an unfinished one (killed mid-training, or a failed attempt) is trained
   again from its start, so each run's data comes from one uninterrupted training; if its
   ``run.json`` differs from the plan's spec for it, that is a ``ValueError`` (use another name);
2. evaluates the final checkpoint with :func:`rllib_ff.evaluate` (the agent module alone,
   greedy, FlickerFusion's dropout for FF methods) in ood1, ood2 and in_domain (for reference),
   ``eval.episodes`` episodes each with reset seeds ``eval.seed + i``, the same for every run,
   into ``final_eval.json`` (skipped when it exists for the same episodes and seed); a run of a
   method without FlickerFusion is evaluated a second time, on the same episodes, through
   FlickerFusion's domain-aware view (``returns_ff_eval``, :data:`FF_EVAL_RETURNS`: the
   evaluation-time-dropout-only row ``<method>+ff_eval`` of the report). A finished run whose
   ``final_eval.json`` lacks a part is scheduled again and only evaluated;

then, once every run is done (a run that still fails after Tune's retries is named in
:class:`BenchmarkFailed`, and no report is written), :func:`write_reports` writes, each file
atomically, into ``<out>/<name>/``:

- ``results.csv``: one row per env, domain, method, seed and episode of the final evaluation:
  ``env, domain, benchmark, method, seed, episode, eval_seed, team_return, env_steps``
  (``benchmark`` = ``"<env> OOD1"``, ``"<env> OOD2"`` or ``"<env> in-domain"``; ``eval_seed`` the
  episode's reset seed; ``env_steps`` the run's training env steps; ``team_return`` the
  episode's team return, the paper's metric; ``method`` ``<method>+ff_eval`` for a dropout-only
  evaluation, which the tables show as a row after its method and the figures leave out);
- ``curves.csv``: the periodic evaluations of all runs, long form: ``env, method, seed, point,
  env_steps, domain, team_return_mean, team_return_std`` (``point``: the evaluation's index in
  its run, 0 = before training);
- ``table.md``: paper Table 1 style: rows = methods (plan order), columns = benchmarks
  ``<env> OOD1``, ``<env> OOD2`` (plan order). A cell is ``mean ± std`` over the seeds of each
  seed's mean episode return (std with ``ddof=0``: the seeds are the whole population reported),
  two decimals. Per column the best (highest) mean is **bold** and the second <u>underlined</u>,
  compared on the printed (rounded) means: tied methods share the mark, and "second" is the next
  lower printed value (dense ranking; so with a tie for best the next value is underlined, and
  when all tie nobody is underlined). Then every method after the first against the first (the
  baseline) per OOD benchmark (:func:`difference_summary`): both means, their difference with
  Welch's standard error over seeds, and in how many benchmarks the method is at or above the
  baseline. A last table gives the in-domain results for reference;
- ``iqm.md``: the interquartile mean (:func:`iqm`: the mean of the middle 50 % of the sorted
  values, ``floor(n/4)`` cut at each end, as ``scipy.stats.trim_mean(x, 0.25)`` and rliable) of
  all episode returns of all seeds pooled, per method and benchmark, with a 95 % percentile
  bootstrap CI (:func:`iqm_bootstrap_ci`: 2000 resamples, hierarchical: seeds with replacement,
  then episodes with replacement within each drawn seed; fixed rng seed, so reproducible; not
  ``scipy.stats.bootstrap``, which resamples one level only); marks as in ``table.md``, on the
  printed IQM;
- ``curves.png``: one subplot per benchmark (rows = envs, columns = OOD1 / OOD2): per method the
  mean over seeds of the periodic greedy evaluation return in that OOD domain against env steps
  (the mean over seeds of each point's env steps), shaded over the range of the seeds (lowest to
  highest seed at each point; :mod:`rllib_ff.benchmark.plots`);
- ``boxplot.png``: one subplot per benchmark: per method a box (quartiles, whiskers 1.5 IQR) of
  the per-seed final returns (each seed's mean over the final evaluation's episodes; raw team
  returns, not normalised: each benchmark has its own axis), with the per-seed values as dots;
- ``uncertainty.png``: left, one point per (method, OOD benchmark): x the mean over seeds of the
  per-seed mean returns, y their std over seeds (``ddof=0``, as in ``table.md``), with one
  least-squares line per method (its slope, std per unit of mean return, in the legend) and one
  over all points (its slope in the title); right, per method a box of those stds over the
  benchmarks. The plotted points are :func:`uncertainty_points` and the lines
  :func:`fit_slope` (so a test recomputes them from ``results.csv``).

Plots use matplotlib's Agg backend through ``matplotlib.figure.Figure`` (no pyplot, no display).
``write_reports(plan, out, allow_missing=True)`` (``--only-report``) reports the finished runs
present and names the missing ones; every run it reports must be the plan's (``run.json`` equal to
:meth:`Plan.run_spec`, ``final_eval.json`` with the plan's episodes and seed), else a ``ValueError``
names the run, the field, the plan's value and the data's
(:func:`~rllib_ff.benchmark.report.check_run_against_plan`).

Modules (each imports only those before it): ``plan`` (the schema: :class:`Plan`,
:func:`parse_plan`, :func:`load_plan`, and the run folders' layout, :func:`run_dir`), ``stats``
(IQM through ``scipy.stats.trim_mean``, the bootstrap CI, per-seed summaries), ``plots``,
``report`` (tables, :func:`collect`, :func:`write_reports`), ``run`` (one run's folder:
:func:`check_run_spec`, :func:`run_done`, :func:`train_run`, :func:`evaluate_run`) and ``trials``
(:func:`run_benchmark` on Ray Tune). Every public name is re-exported here.
"""

from rllib_ff.benchmark.plan import (
    BUDGET_FROM_DEFAULTS,
    DEFAULT_EVAL,
    DOMAIN_LABELS,
    EVAL_DOMAINS,
    EVAL_KEYS,
    FF_EVAL_RETURNS,
    FINAL_EVAL,
    METHOD_KEYS,
    NAME_RE,
    OOD_DOMAINS,
    PLAN_KEYS,
    REQUIRED_KEYS,
    RUN_SPEC,
    RUNS_DIR,
    Budget,
    EvalSpec,
    Plan,
    benchmark_label,
    load_plan,
    parse_plan,
    run_dir,
)
from rllib_ff.benchmark.plots import plot_boxplot, plot_curves, plot_uncertainty
from rllib_ff.benchmark.report import (
    BEST,
    BOXPLOT_PNG,
    CURVE_COLUMNS,
    CURVES_CSV,
    CURVES_PNG,
    DECIMALS,
    IQM_MD,
    MISSING,
    REPORT_FILES,
    RESULT_COLUMNS,
    RESULTS_CSV,
    SECOND,
    TABLE_MD,
    UNCERTAINTY_PNG,
    collect,
    fmt,
    format_differences,
    format_iqm_table,
    format_table,
    mark,
    parse_markdown_table,
    rank_marks,
    write_reports,
)
from rllib_ff.benchmark.run import check_run_spec, evaluate_run, final_eval, run_done, train_run
from rllib_ff.benchmark.stats import (
    BOOTSTRAP_RESAMPLES,
    BOOTSTRAP_SEED,
    IQM_TRIM,
    curve_summary,
    difference_summary,
    fit_slope,
    iqm,
    iqm_bootstrap_ci,
    iqm_summary,
    per_seed_means,
    seed_summary,
    uncertainty_points,
)
from rllib_ff.benchmark.trials import (
    DEFAULT_MAX_FAILURES,
    TRIAL_RECORD,
    TUNE_DIR,
    BenchmarkFailed,
    benchmark_trial,
    check_storage,
    collect_runs,
    parse_run_name,
    run_benchmark,
    run_name,
)

__all__ = [
    "BEST",
    "BOOTSTRAP_RESAMPLES",
    "BOOTSTRAP_SEED",
    "BOXPLOT_PNG",
    "BUDGET_FROM_DEFAULTS",
    "CURVES_CSV",
    "CURVES_PNG",
    "CURVE_COLUMNS",
    "DECIMALS",
    "DEFAULT_EVAL",
    "DEFAULT_MAX_FAILURES",
    "DOMAIN_LABELS",
    "EVAL_DOMAINS",
    "EVAL_KEYS",
    "FF_EVAL_RETURNS",
    "FINAL_EVAL",
    "IQM_MD",
    "IQM_TRIM",
    "METHOD_KEYS",
    "MISSING",
    "NAME_RE",
    "OOD_DOMAINS",
    "PLAN_KEYS",
    "REPORT_FILES",
    "REQUIRED_KEYS",
    "RESULTS_CSV",
    "RESULT_COLUMNS",
    "RUNS_DIR",
    "RUN_SPEC",
    "SECOND",
    "TABLE_MD",
    "TRIAL_RECORD",
    "TUNE_DIR",
    "UNCERTAINTY_PNG",
    "BenchmarkFailed",
    "Budget",
    "EvalSpec",
    "Plan",
    "benchmark_label",
    "benchmark_trial",
    "check_run_spec",
    "check_storage",
    "collect",
    "collect_runs",
    "curve_summary",
    "difference_summary",
    "evaluate_run",
    "final_eval",
    "fit_slope",
    "fmt",
    "format_differences",
    "format_iqm_table",
    "format_table",
    "iqm",
    "iqm_bootstrap_ci",
    "iqm_summary",
    "load_plan",
    "mark",
    "parse_markdown_table",
    "parse_plan",
    "parse_run_name",
    "per_seed_means",
    "plot_boxplot",
    "plot_curves",
    "plot_uncertainty",
    "rank_marks",
    "run_benchmark",
    "run_dir",
    "run_done",
    "run_name",
    "seed_summary",
    "train_run",
    "uncertainty_points",
    "write_reports",
]
