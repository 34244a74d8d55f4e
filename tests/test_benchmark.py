"""The benchmark pipeline (``rllib_ff.benchmark``, ``scripts/benchmark.py``).

Unit tests on hand-made results (no training): the table's mean ± std over seeds, bold/underline
placement with ties, the IQM against hand computations, the bootstrap CI, plan validation (every
bad plan names the file and the field), the report writer on fake run folders and the points of
``uncertainty.png``. End to end (``long``), through Ray Tune, on one tiny plan (2 envs x 2 methods x
1 seed, trained once by a module fixture on a 2-CPU Ray, one trial at a time): the real script's
outputs, ``table.md`` recomputed from ``results.csv`` with pandas; a run killed mid-training trained
again from its start (finished runs not scheduled, the same ``results.csv``); a failing run
retried, then named with a non-zero exit while the other runs are kept; and on a two-node
``ray.cluster_utils.Cluster`` two trials at once on different nodes, with the sequential run's
``results.csv``. About 3.5 minutes on 2 CPUs busy with other training jobs (load ~12).
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import conftest
import mpev2
import numpy as np
import pandas as pd
import pytest
import yaml
from conftest import load_script
from PIL import Image

import rllib_ff.benchmark as bm
import rllib_ff.benchmark.plots as bm_plots
from rllib_ff.configs import FF_EVAL_SUFFIX, METHODS
from rllib_ff.experiment import CSV_FIELDS, build_config, csv_fields, run
from rllib_ff.run_folder import EVAL_CSV, RUN_STATE, is_finished

ROOT = Path(__file__).resolve().parents[1]
PLANS = ROOT / "plans"

GOOD_PLAN = {
    "name": "t",
    "envs": ["spread"],
    "methods": ["qmix_mlp", "ff_mlp"],
    "seeds": [0, 1],
    "budget": {"total_env_steps": 800, "test_interval": 400, "test_episodes": 2},
    "eval": {"episodes": 3, "seed": 50000},
    "overrides": {"rnn_hidden_dim": 16},
}


def write_plan(tmp_path: Path, data, name: str = "plan.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data) if not isinstance(data, str) else data)
    return path


def frame(rows: list[tuple]) -> pd.DataFrame:
    """results rows ``(env, domain, method, seed, [returns...])`` -> a results.csv-like frame."""
    out = []
    for env, domain, method, seed, returns in rows:
        for i, r in enumerate(returns):
            out.append(
                {"env": env, "domain": domain, "method": method, "seed": seed, "episode": i, "team_return": float(r)}
            )
    return pd.DataFrame(out)


# ====================================================================== statistics
def test_iqm_matches_hand_computation() -> None:
    # 8 values: floor(8/4) = 2 cut at each end -> mean of the middle four.
    vals = [100.0, -100.0, 3.0, 1.0, 50.0, 2.0, -50.0, 4.0]
    assert bm.iqm(vals) == pytest.approx((1 + 2 + 3 + 4) / 4)
    assert bm.iqm(np.arange(1, 9)) == pytest.approx(4.5)
    # 5 values: one cut at each end; 3 values: none cut (floor(3/4) = 0).
    assert bm.iqm([10, 0, 1, 2, -10]) == pytest.approx(1.0)
    assert bm.iqm([1, 2, 6]) == pytest.approx(3.0)
    scipy_stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(0)
    for n in (4, 7, 10, 30):
        x = rng.normal(size=n)
        assert bm.iqm(x) == pytest.approx(scipy_stats.trim_mean(x, 0.25))


def test_iqm_bootstrap_ci() -> None:
    assert bm.iqm_bootstrap_ci(np.full((2, 5), -3.0)) == (-3.0, -3.0)
    data = np.random.default_rng(1).normal(size=(3, 15))
    lo, hi = bm.iqm_bootstrap_ci(data)
    assert lo < bm.iqm(data) < hi
    assert bm.iqm_bootstrap_ci(data) == (lo, hi)  # fixed rng seed: reproducible
    with pytest.raises(ValueError, match="seeds, episodes"):
        bm.iqm_bootstrap_ci([1.0, 2.0])


@pytest.mark.parametrize(
    ("values", "marks"),
    [
        ([1.0, 3.0, 2.0], ["", "best", "second"]),
        ([3.0, 3.0, 2.0, 1.0], ["best", "best", "second", ""]),  # tie for best: next value is second
        ([3.0, 2.0, 2.0, 1.0], ["best", "second", "second", ""]),  # tie for second
        ([2.0, 2.0], ["best", "best"]),  # all equal: nobody second
        ([5.0], ["best"]),
        ([-1.004, -1.001, -2.0], ["best", "best", "second"]),  # compared as printed (2 decimals)
        ([float("nan"), -4.0, -5.0], ["", "best", "second"]),
    ],
)
def test_rank_marks(values, marks) -> None:
    assert bm.rank_marks(values) == marks


def test_table_mean_std_over_seeds_and_marks() -> None:
    results = frame(
        [
            # spread OOD1: a: seed means 2 and 6 -> 4.00 ± 2.00; b: 1 and 1 -> 1.00 ± 0.00; c: 5, 3 -> 4.00 ± 1.00
            ("spread", "ood1", "a", 0, [1, 3]),
            ("spread", "ood1", "a", 1, [5, 7]),
            ("spread", "ood1", "b", 0, [0, 2]),
            ("spread", "ood1", "b", 1, [1, 1]),
            ("spread", "ood1", "c", 0, [5, 5]),
            ("spread", "ood1", "c", 1, [2, 4]),
            # spread OOD2: a -10, b -20, c -30 (one seed each... plus a second seed of a)
            ("spread", "ood2", "a", 0, [-10, -10]),
            ("spread", "ood2", "a", 1, [-12, -8]),
            ("spread", "ood2", "b", 0, [-20]),
            ("spread", "ood2", "c", 0, [-30]),
            # tag OOD1 only for a and b (c missing -> "n/a"); tag OOD2 missing for all
            ("tag", "ood1", "a", 0, [-1.5]),
            ("tag", "ood1", "b", 0, [-0.5]),
        ]
    )
    text = bm.format_table(results, ["a", "b", "c"], ["spread", "tag"])
    table = bm.parse_markdown_table(text)
    assert list(table.columns) == ["spread OOD1", "spread OOD2", "tag OOD1", "tag OOD2"]
    assert list(table.index) == ["a", "b", "c"]
    assert table.loc["a", "spread OOD1"] == "4.00 ± 2.00"
    assert table.loc["b", "spread OOD1"] == "1.00 ± 0.00"
    assert table.loc["c", "spread OOD1"] == "4.00 ± 1.00"
    assert table.loc["a", "spread OOD2"] == "-10.00 ± 0.00"
    assert table.loc["c", "tag OOD1"] == bm.MISSING and table.loc["a", "tag OOD2"] == bm.MISSING
    rows = {ln.split("|")[1].strip(): [c.strip() for c in ln.split("|")[2:-1]] for ln in text.splitlines()[2:]}
    # a and c tie for best on spread OOD1 (both bold), b is second.
    assert rows["a"][0] == "**4.00 ± 2.00**" and rows["c"][0] == "**4.00 ± 1.00**"
    assert rows["b"][0] == "<u>1.00 ± 0.00</u>"
    assert rows["a"][1].startswith("**") and rows["b"][1].startswith("<u>") and rows["c"][1] == "-30.00 ± 0.00"
    assert rows["b"][2] == "**-0.50 ± 0.00**" and rows["a"][2] == "<u>-1.50 ± 0.00</u>"
    # The same numbers from pandas directly.
    per_seed = results.groupby(["env", "domain", "method", "seed"])["team_return"].mean()
    stats = per_seed.groupby(["env", "domain", "method"]).agg(["mean", lambda s: s.std(ddof=0)])
    assert stats.loc[("spread", "ood1", "a")].tolist() == pytest.approx([4.0, 2.0])


def test_iqm_table_pools_episodes_of_all_seeds() -> None:
    a0, a1 = [0, 1, 2, 3], [4, 5, 6, 100]
    results = frame([("spread", d, "a", s, r) for d in bm.OOD_DOMAINS for s, r in ((0, a0), (1, a1))])
    summary = bm.iqm_summary(results)
    assert summary["iqm"].tolist() == pytest.approx([bm.iqm(a0 + a1)] * 2)
    assert bm.iqm(a0 + a1) == pytest.approx((2 + 3 + 4 + 5) / 4)
    table = bm.parse_markdown_table(bm.format_iqm_table(results, ["a"], ["spread"]))
    assert table.loc["a", "spread OOD1"].startswith("3.50 [")


# ====================================================================== plans
@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"colour": 1}, "colour"),
        ({"name": None}, "name"),
        ({"name": "a/b"}, "name"),
        ({"envs": ["mars"]}, "envs"),
        ({"envs": []}, "envs"),
        ({"methods": ["qmix_lstm"]}, "methods"),
        ({"methods": ["ff_mlp", "ff_mlp"]}, "methods"),
        ({"seeds": [-1]}, "seeds"),
        ({"seeds": [0, 0]}, "seeds"),
        ({"seeds": "0"}, "seeds"),
        ({"budget": {"total_env_steps": 800, "test_interval": 400}}, "budget.test_episodes"),
        ({"budget": {"total_env_steps": 0, "test_interval": 400, "test_episodes": 2}}, "budget.total_env_steps"),
        ({"budget": {"total_env_steps": 1, "test_interval": 1, "test_episodes": 1, "x": 1}}, "budget"),
        ({"budget": "paper"}, "budget"),
        ({"eval": {"episodes": 0}}, "eval.episodes"),
        ({"eval": {"episodes": 3, "seed": 1}}, "eval.seed"),  # overlaps training seed 1
        ({"eval": {"episodes": 3, "seed": 10000}}, "eval.seed"),  # overlaps periodic eval seeds
        ({"eval": {"runs": 3}}, "eval"),
        ({"overrides": {"backbone": "attention"}}, "overrides.backbone"),
        ({"overrides": {"flicker_fusion": {"enabled": True}}}, "overrides.flicker_fusion"),
        ({"overrides": {"refil_lambda": 0.5}}, "overrides.refil_lambda"),
        ({"overrides": {"learning_rate": 0.1}}, "overrides.learning_rate"),
        ({"overrides": [1]}, "overrides"),
    ],
)
def test_bad_plan_names_file_and_field(tmp_path: Path, change: dict, field: str) -> None:
    data = {**GOOD_PLAN, **change}
    path = write_plan(tmp_path, data)
    with pytest.raises(ValueError) as info:
        bm.load_plan(path)
    msg = str(info.value)
    assert str(path) in msg and f": {field}:" in msg


@pytest.mark.parametrize("key", bm.REQUIRED_KEYS)
def test_plan_missing_key(tmp_path: Path, key: str) -> None:
    path = write_plan(tmp_path, {k: v for k, v in GOOD_PLAN.items() if k != key})
    with pytest.raises(ValueError, match=rf"plan\.yaml: {key}: is missing"):
        bm.load_plan(path)


def test_plan_not_yaml_or_not_a_mapping(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="not valid YAML"):
        bm.load_plan(write_plan(tmp_path, "name: [unclosed"))
    with pytest.raises(ValueError, match="top level"):
        bm.load_plan(write_plan(tmp_path, "- 1\n- 2\n"))
    with pytest.raises(ValueError, match="cannot read"):
        bm.load_plan(tmp_path / "missing.yaml")


def test_plan_bad_override_value_fails_before_training(tmp_path: Path) -> None:
    plan = bm.load_plan(write_plan(tmp_path, {**GOOD_PLAN, "overrides": {"lr": -1.0}}))
    with pytest.raises(ValueError, match=r"plan\.yaml: overrides: .*lr"):
        plan.check_configs()


def test_good_plan(tmp_path: Path) -> None:
    plan = bm.load_plan(write_plan(tmp_path, GOOD_PLAN))
    assert plan.envs == ("spread",) and plan.methods == ("qmix_mlp", "ff_mlp") and plan.seeds == (0, 1)
    assert plan.budget("spread") == bm.Budget(800, 400, 2)
    assert plan.evaluation == bm.EvalSpec(3, 50000) and dict(plan.overrides) == {"rnn_hidden_dim": 16}
    assert plan.runs() == [
        ("spread", "qmix_mlp", 0),
        ("spread", "ff_mlp", 0),
        ("spread", "qmix_mlp", 1),
        ("spread", "ff_mlp", 1),
    ]
    assert plan.benchmarks() == [("spread", "ood1"), ("spread", "ood2")]
    plan.check_configs()
    minimal = {k: GOOD_PLAN[k] for k in bm.REQUIRED_KEYS}
    plan = bm.load_plan(write_plan(tmp_path, minimal))
    assert plan.evaluation == bm.EvalSpec(15, 50000) and dict(plan.overrides) == {}


def test_shipped_plans() -> None:
    small = bm.load_plan(PLANS / "small.yaml")
    assert small.name == "small" and small.envs == ("spread",) and small.methods == ("qmix_mlp", "ff_mlp")
    assert len(small.seeds) == 2 and small.budget("spread") == bm.Budget(40000, 20000, 5)
    small.check_configs()
    paper = bm.load_plan(PLANS / "paper.yaml")
    assert set(paper.envs) == set(mpev2.ENVS) and set(paper.methods) == set(METHODS) and len(paper.seeds) == 5
    assert all(paper.budget(env) == bm.Budget(3_000_000, 20_000, 15) for env in mpev2.ENVS)
    assert dict(paper.overrides) == {}
    evidence = bm.load_plan(PLANS / "evidence.yaml")
    assert evidence.envs == ("spread", "tag") and evidence.methods == ("qmix_mlp", "ff_mlp")
    assert evidence.seeds == (0, 1, 2) and dict(evidence.overrides) == {}, "the defaults, no short-budget schedule"
    assert all(evidence.budget(env).total_env_steps == 1_000_000 for env in evidence.envs)
    assert evidence.evaluation == bm.EvalSpec(30, 50000)
    evidence.check_configs()
    ref = bm.load_plan(PLANS / "reference_tag.yaml")
    assert ref.envs == ("tag",) and ref.methods == ("qmix_mlp", "ff_mlp") and ref.seeds == (1, 2)
    assert ref.budget("tag").total_env_steps == 1_000_000 and dict(ref.overrides) == {"absent_agents": "masked"}
    absent = bm.load_plan(PLANS / "reference_tag_absent.yaml")
    # The A/B differs from reference_tag's runs in the absent-agent rule only.
    assert dict(absent.overrides) == {"absent_agents": "reference"} and absent.methods == ref.methods
    assert (absent.budgets, absent.evaluation) == (ref.budgets, ref.evaluation) and set(absent.seeds) <= set(ref.seeds)
    for plan in (ref, absent):
        plan.check_configs()
    table = bm.load_plan(PLANS / "table.yaml")  # the paper's Table 1, MLP backbone (results/table/)
    assert set(table.envs) == set(mpev2.ENVS) and table.methods == ("qmix_mlp", "ff_mlp")
    assert table.seeds == (0, 1, 2) and dict(table.overrides) == {}, "the defaults, nothing tuned for one method"
    assert all(table.budget(env).total_env_steps == 1_000_000 for env in table.envs)
    assert table.evaluation == evidence.evaluation
    table.check_configs()
    shipped = ("small", "paper", "evidence", "reference_tag", "reference_tag_absent", "table")
    assert sorted(PLANS.glob("*.yaml")) == sorted(PLANS / f"{n}.yaml" for n in shipped)
    for path in sorted(PLANS.glob("*.yaml")):
        lines = path.read_text().splitlines()
        top = [ln.split(":")[0] for ln in lines if ln and not ln.startswith(("#", " "))]
        assert top == list(bm.PLAN_KEYS)
        keys = [ln for ln in lines if re.match(r"\s*\w+:", ln)]
        assert all(" # " in ln for ln in keys), f"{path}: every key has a comment"


def test_run_rejects_unknown_eval_domains() -> None:
    config = build_config("spread", "qmix_mlp")
    for bad, words in ((("in_domain", "ood3"), "unknown domain"), ("ood1", "non-empty sequence"), ((), "non-empty")):
        with pytest.raises(ValueError, match=words) as info:
            run(config, total_env_steps=10, test_interval=10, eval_domains=bad)
        assert "eval_domains" in str(info.value)
    with pytest.raises(ValueError, match="twice"):
        run(config, total_env_steps=10, test_interval=10, eval_domains=("ood1", "ood1"))
    assert csv_fields()[: len(CSV_FIELDS)] == CSV_FIELDS
    assert csv_fields(("ood2",))[len(CSV_FIELDS) :] == ("eval_ood2_team_return_mean", "eval_ood2_team_return_std")


# ====================================================================== reports (no training)
def fake_runs(bench: Path, plan: bm.Plan, rng: np.random.Generator, skip: tuple = (), ff_eval: bool = False) -> None:
    """Run folders with a final evaluation and an eval.csv (no checkpoint); ``ff_eval``: the runs
    without FlickerFusion also get their dropout-only evaluation."""
    from rllib_ff.configs import has_flicker_fusion

    for env, method, seed in plan.runs():
        if (env, method, seed) in skip:
            continue
        out = bm.run_dir(bench, env, method, seed)
        out.mkdir(parents=True)
        returns = {d: rng.normal(-100, 10, plan.evaluation.episodes).tolist() for d in bm.EVAL_DOMAINS}
        done = {"episodes": plan.evaluation.episodes, "seed": plan.evaluation.seed, "returns": returns}
        if ff_eval and not has_flicker_fusion(method):
            done[bm.FF_EVAL_RETURNS] = {
                d: rng.normal(-90, 10, plan.evaluation.episodes).tolist() for d in bm.EVAL_DOMAINS
            }
        (out / bm.FINAL_EVAL).write_text(json.dumps(done))
        (out / bm.RUN_SPEC).write_text(json.dumps(plan.run_spec(env, method, seed)))
        rows = {"env_steps": [0, 400, 800]}
        for c in CSV_FIELDS[1:]:
            rows[c] = [0.0, 1.0, 2.0]
        for d in bm.EVAL_DOMAINS:
            rows[f"eval_{d}_team_return_mean"] = rng.normal(-100, 10, 3)
            rows[f"eval_{d}_team_return_std"] = [1.0, 1.0, 1.0]
        pd.DataFrame(rows).to_csv(out / EVAL_CSV, index=False)


def finish_fake_runs(bench: Path, plan: bm.Plan) -> None:
    """Mark :func:`fake_runs`' runs finished (a run state saying so), as a trained run's checkpoint does."""
    from rllib_ff.run_folder import CHECKPOINT_DIR

    for r in plan.runs():
        out = bm.run_dir(bench, *r)
        (out / CHECKPOINT_DIR).mkdir(exist_ok=True)
        state = {"rows": [], "env_steps": 800, "next_test": 1200, "finished": True}
        (out / CHECKPOINT_DIR / RUN_STATE).write_text(json.dumps(state))


def test_qmix_runs_get_the_dropout_only_evaluation_row(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A run without FlickerFusion is also evaluated through FlickerFusion's domain-aware view (same
    episodes and reset seeds) into ``returns_ff_eval``; until it has that, it is not done (scheduled
    again, which evaluates without training; its earlier returns are kept); the report gives it a row
    ``qmix_mlp+ff_eval`` ("QMIX-MLP + FF eval") in every table, compared with the baseline, and
    leaves it out of the figures."""
    import rllib_ff.evaluation as evaluation
    from rllib_ff.benchmark.run import evaluate_run

    plan = bm.load_plan(write_plan(tmp_path, GOOD_PLAN))
    bench = tmp_path / "out" / plan.name
    fake_runs(bench, plan, np.random.default_rng(0))
    finish_fake_runs(bench, plan)
    qmix, ff = bm.run_dir(bench, "spread", "qmix_mlp", 0), bm.run_dir(bench, "spread", "ff_mlp", 0)
    before = json.loads((qmix / bm.FINAL_EVAL).read_text())
    assert not bm.run_done(plan, qmix, "qmix_mlp") and bm.run_done(plan, ff, "ff_mlp")
    calls = []

    class Result:
        def __init__(self, returns: list[float]) -> None:
            self.returns = returns

    def fake_evaluate(checkpoint, env, domain, *, episodes, seed, dropout=None):
        calls.append((domain, episodes, seed, dropout))
        return Result([7.0] * episodes)

    monkeypatch.setattr(evaluation, "evaluate", fake_evaluate)
    assert evaluate_run(plan, "spread", "ff_mlp", ff, log=lambda s: None) == json.loads(
        (ff / bm.FINAL_EVAL).read_text()
    )
    assert calls == [], "a FlickerFusion run's complete final evaluation is reused"
    for seed in plan.seeds:
        evaluate_run(plan, "spread", "qmix_mlp", bm.run_dir(bench, "spread", "qmix_mlp", seed), log=lambda s: None)
    assert calls == [(d, 3, 50000, {"mode": "domain_aware"}) for _ in plan.seeds for d in bm.EVAL_DOMAINS]
    after = json.loads((qmix / bm.FINAL_EVAL).read_text())
    assert after["returns"] == before["returns"] and after["returns_ff_eval"] == {d: [7.0] * 3 for d in bm.EVAL_DOMAINS}
    assert bm.run_done(plan, qmix, "qmix_mlp")

    bm.write_reports(plan, bench, log=lambda s: None)
    results = pd.read_csv(bench / bm.RESULTS_CSV)
    assert set(results["method"]) == {"qmix_mlp", "qmix_mlp+ff_eval", "ff_mlp"}
    row = results[results["method"] == "qmix_mlp+ff_eval"]
    assert len(row) == len(plan.seeds) * 3 * 3 and set(row["team_return"]) == {7.0}
    table = (bench / bm.TABLE_MD).read_text()
    rows = [line.split("|")[1].strip() for line in table.splitlines() if line.startswith("| ") and "OOD1" not in line]
    assert rows[:3] == ["qmix_mlp", "qmix_mlp+ff_eval", "ff_mlp"], rows
    assert "## qmix_mlp+ff_eval against qmix_mlp" in table and "FlickerFusion at evaluation only" in table
    assert "qmix_mlp+ff_eval" in (bench / bm.IQM_MD).read_text()
    from rllib_ff.configs import display_name

    assert display_name("qmix_mlp+ff_eval") == "QMIX-MLP + FF eval"


def test_collected_runs_leave_their_lock_behind(tmp_path: Path) -> None:
    """Run folders collected from ``--storage`` into ``--out`` are finished records: their ``run.lock``
    (the trainer's pid and host) is not copied, everything else is."""
    from rllib_ff.benchmark.trials import collect_runs
    from rllib_ff.run_folder import LOCK_FILE

    plan = bm.load_plan(write_plan(tmp_path, GOOD_PLAN))
    storage, bench = tmp_path / "storage" / plan.name, tmp_path / "out" / plan.name
    fake_runs(storage, plan, np.random.default_rng(0), ff_eval=True)
    finish_fake_runs(storage, plan)
    for r in plan.runs():
        (bm.run_dir(storage, *r) / LOCK_FILE).write_text("pid 1 host elsewhere\n")
    assert collect_runs(plan, storage, bench, log=lambda s: None) == len(plan.runs())
    for r in plan.runs():
        src, dst = bm.run_dir(storage, *r), bm.run_dir(bench, *r)
        assert not (dst / LOCK_FILE).exists(), r
        copied = {p.relative_to(dst) for p in dst.rglob("*")}
        assert copied == {p.relative_to(src) for p in src.rglob("*")} - {Path(LOCK_FILE)}, r


def test_write_reports_from_fake_runs(tmp_path: Path) -> None:
    plan = bm.load_plan(write_plan(tmp_path, {**GOOD_PLAN, "envs": ["spread", "tag"]}))
    bench = tmp_path / "out" / plan.name
    fake_runs(bench, plan, np.random.default_rng(0), skip=(("tag", "ff_mlp", 1),))
    with pytest.raises(ValueError, match="tag/ff_mlp/seed1"):
        bm.write_reports(plan, bench)
    paths = bm.write_reports(plan, bench, allow_missing=True, log=lambda s: None)
    assert set(paths) == set(bm.REPORT_FILES) and all(p.is_file() for p in paths.values())
    assert "Missing runs (1)" in (bench / bm.TABLE_MD).read_text()
    results = pd.read_csv(bench / bm.RESULTS_CSV)
    assert len(results) == (len(plan.runs()) - 1) * 3 * plan.evaluation.episodes
    assert set(results["benchmark"]) == {
        f"{e} {lab}" for e in ("spread", "tag") for lab in ("OOD1", "OOD2", "in-domain")
    }
    assert (results["eval_seed"] == plan.evaluation.seed + results["episode"]).all()
    curves = pd.read_csv(bench / bm.CURVES_CSV)
    assert len(curves) == (len(plan.runs()) - 1) * 3 * 3
    for png in (bm.CURVES_PNG, bm.BOXPLOT_PNG, bm.UNCERTAINTY_PNG):
        with Image.open(bench / png) as im:
            im.verify()
    # The script's --only-report path writes the same files.
    os.remove(bench / bm.TABLE_MD)
    assert load_script("benchmark").main([str(plan.source), "--out", str(tmp_path / "out"), "--only-report"]) == 0
    assert (bench / bm.TABLE_MD).is_file()


@pytest.mark.parametrize(
    ("edit", "words"),
    [
        (
            {"budget": {"total_env_steps": 2000, "test_interval": 400, "test_episodes": 2}},
            ["budget.total_env_steps", "2000", "800"],
        ),
        ({"overrides": {"lr": 0.001}}, ["run.overrides.lr", "None", "0.001"]),
        ({"eval": {"episodes": 7, "seed": 50000}}, ["final_eval.episodes", "7", "3", bm.FINAL_EVAL]),
        ({"eval": {"episodes": 3, "seed": 9}}, ["final_eval.seed", "9", "50000"]),
    ],
)
def test_only_report_refuses_data_of_another_plan(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], edit: dict, words: list[str]
) -> None:
    """Runs made under one plan, reported with a plan whose budget, overrides or final evaluation
    changed: ``collect`` names the run, the field and both values; ``--only-report`` exits 2 with it."""
    made = {**GOOD_PLAN, "budget": {"total_env_steps": 800, "test_interval": 400, "test_episodes": 2}}
    made["eval"] = {"episodes": 3, "seed": 50000}
    plan = bm.load_plan(write_plan(tmp_path, made))
    bench = tmp_path / "out" / plan.name
    fake_runs(bench, plan, np.random.default_rng(0))
    changed = bm.load_plan(write_plan(tmp_path, {**made, **edit}))
    with pytest.raises(ValueError) as info:
        bm.collect(changed, bench)
    msg = str(info.value)
    assert msg.startswith(f"run spread/qmix_mlp/seed0 does not match plan {changed.source}: "), msg
    assert all(w in msg for w in words), msg
    with pytest.raises(SystemExit) as code:
        load_script("benchmark").main([str(changed.source), "--out", str(tmp_path / "out"), "--only-report"])
    err = capsys.readouterr().err
    assert code.value.code == 2 and "error: run " in err and words[0] in err and "Traceback" not in err, err
    assert not (bench / bm.TABLE_MD).exists(), "no report labelled with the new plan's numbers"


def test_figures_name_methods_label_the_band_and_keep_std_nonnegative(tmp_path: Path) -> None:
    """Read from the matplotlib objects: display names in legends and ticks, the band (the range over
    seeds, never beyond a seed's value) and its seeds in the y label, a symlog axis where early values
    dwarf the final ones, no uncertainty line below 0, and titles that say each thing once."""
    plan = bm.load_plan(write_plan(tmp_path, {**GOOD_PLAN, "envs": ["spread", "tag"], "seeds": [0, 1, 2]}))
    bench = tmp_path / "out" / plan.name
    fake_runs(bench, plan, np.random.default_rng(5))
    results, curves, _ = bm.collect(plan, bench)
    tag = curves["env"] == "tag"  # Tag's shape: -20000 early, a few hundred at the end
    curves.loc[tag, "team_return_mean"] = (
        np.where(curves.loc[tag, "point"] == 0, -20000.0, -300.0) + curves.loc[tag, "seed"]
    )
    fig = bm_plots.curves_figure(plan, curves)
    axes = fig.axes
    assert [t.get_text() for t in fig.legends[0].get_texts()] == ["QMIX-MLP", "FF-MLP"]
    assert all("band: range" in ax.get_ylabel() and "over 3 seeds" in ax.get_ylabel() for ax in axes)
    for ax in axes:  # each band's edges are the lowest and the highest seed's values
        env, domain = ax.get_title().split()
        panel = curves[(curves["env"] == env) & (curves["domain"] == domain.lower())]
        assert len(ax.collections) == len(plan.methods) and not panel.empty
        for band, method in zip(ax.collections, plan.methods):  # drawn in the plan's order
            method_curves = panel[panel["method"] == method]
            band_y = band.get_paths()[0].vertices[:, 1]
            by_point = method_curves.groupby("point")["team_return_mean"]
            assert band_y.min() == pytest.approx(by_point.min().min())
            assert band_y.max() == pytest.approx(by_point.max().max())
            assert {round(v, 6) for v in band_y} <= {round(v, 6) for v in method_curves["team_return_mean"]}
    scales = {ax.get_title(): ax.get_yscale() for ax in axes}
    assert scales == {"spread OOD1": "linear", "spread OOD2": "linear", "tag OOD1": "symlog", "tag OOD2": "symlog"}
    fig = bm_plots.uncertainty_figure(plan, results)
    scatter, box = fig.axes[:2]
    assert all(min(line.get_ydata()) >= 0 for line in scatter.get_lines()) and scatter.get_ylim()[0] == 0
    labels = [t.get_text() for t in scatter.get_legend().get_texts()]
    assert labels[0].startswith("QMIX-MLP (") and labels[1].startswith("FF-MLP (")
    assert [t.get_text() for t in box.get_xticklabels()] == ["QMIX-MLP", "FF-MLP"]
    for ax in fig.axes:  # no title repeats a part of itself, e.g. "qmix_attention (qmix_attention)"
        words = re.findall(r"[\w-]+", ax.get_title())
        assert not any(f"{w} ({w})" in ax.get_title() for w in words)


def test_uncertainty_points_and_slope_from_results_csv(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``uncertainty.png``'s points and slopes, recomputed from ``results.csv`` (pandas, numpy.polyfit)."""
    plan = bm.load_plan(write_plan(tmp_path, {**GOOD_PLAN, "envs": ["spread", "tag"], "seeds": [0, 1, 2]}))
    bench = tmp_path / "out" / plan.name
    fake_runs(bench, plan, np.random.default_rng(3))
    drawn: list[pd.DataFrame] = []
    real = bm_plots.uncertainty_points
    monkeypatch.setattr(bm_plots, "uncertainty_points", lambda r: drawn.append(real(r)) or drawn[-1])
    bm.write_reports(plan, bench, log=lambda s: None)
    assert len(drawn) == 1, "the plot draws uncertainty_points"
    results = pd.read_csv(bench / bm.RESULTS_CSV)
    ood = results[results["domain"].isin(bm.OOD_DOMAINS)]
    per_seed = ood.groupby(["benchmark", "method", "seed"])["team_return"].mean()
    g = per_seed.groupby(["benchmark", "method"])
    expected = pd.DataFrame({"mean": g.mean(), "std": g.std(ddof=0)})
    points = drawn[0].set_index(["benchmark", "method"]).sort_index()
    assert len(points) == 4 * 2  # (spread, tag) x (OOD1, OOD2) x methods
    pd.testing.assert_frame_equal(points[["mean", "std"]], expected.sort_index(), check_exact=False)
    slope, intercept = bm.fit_slope(points["mean"], points["std"])
    assert [slope, intercept] == pytest.approx(np.polyfit(expected["mean"], expected["std"], 1))
    for method in plan.methods:
        e = expected.xs(method, level="method")
        assert bm.fit_slope(e["mean"], e["std"])[0] == pytest.approx(np.polyfit(e["mean"], e["std"], 1)[0])
    assert all(np.isnan(bm.fit_slope([1.0, 1.0], [2.0, 3.0]))), "no line through one distinct x"
    with Image.open(bench / bm.UNCERTAINTY_PNG) as im:
        assert im.format == "PNG" and im.size[0] > 600


# ====================================================================== end to end
TINY_OVERRIDES = {
    **conftest.TINY_OVERRIDES,
    "replay_buffer_config": {"capacity": 50},
    "target_network_update_freq": 2,
    "epsilon": [[0, 1.0], [600, 0.05]],
}


def expected_table(results: pd.DataFrame, methods: list[str], envs: list[str]) -> pd.DataFrame:
    """table.md's cells recomputed independently from results.csv."""
    cells = {}
    ood = results[results["domain"].isin(["ood1", "ood2"])]
    per_seed = ood.groupby(["env", "domain", "method", "seed"])["team_return"].mean().reset_index()
    for (env, domain, method), g in per_seed.groupby(["env", "domain", "method"]):
        col = f"{env} {domain.upper()}"
        cells[method, col] = f"{g['team_return'].mean():.2f} ± {g['team_return'].std(ddof=0):.2f}"
    cols = [f"{e} {d}" for e in envs for d in ("OOD1", "OOD2")]
    return pd.DataFrame([[cells[m, c] for c in cols] for m in methods], index=methods, columns=cols)


#: The end-to-end plan: 2 envs x 2 methods x 1 seed, tiny networks, a few evaluation episodes.
TINY_PLAN = {
    "name": "tiny",
    "envs": ["spread", "tag"],
    "methods": ["qmix_mlp", "ff_mlp"],
    "seeds": [0],
    "budget": {"total_env_steps": 1000, "test_interval": 500, "test_episodes": 1},
    "eval": {"episodes": 3, "seed": 50000},
    "overrides": TINY_OVERRIDES,
}


def trial_records(bench: Path, plan: bm.Plan) -> dict[str, dict]:
    """``trial.json`` of every run of ``plan`` under ``bench``, by run name."""
    return {bm.run_name(*r): json.loads((bm.run_dir(bench, *r) / bm.TRIAL_RECORD).read_text()) for r in plan.runs()}


def overlapping(records: dict[str, dict]) -> list[tuple[str, str]]:
    """Pairs of runs whose trials ran at the same time (their [start, end] intervals overlap)."""
    names = sorted(records)
    return [
        (a, b)
        for i, a in enumerate(names)
        for b in names[i + 1 :]
        if records[a]["start"] < records[b]["end"] and records[b]["start"] < records[a]["end"]
    ]


def kill(out: Path) -> None:
    """Make the finished run in ``out`` look killed mid-training: a periodic checkpoint that is not
    finished, a partial ``eval.csv`` and no final evaluation."""
    state_path = out / "checkpoint" / RUN_STATE
    state = json.loads(state_path.read_text())
    assert state["finished"] and is_finished(out)
    state_path.write_text(json.dumps({**state, "finished": False, "rows": state["rows"][:1]}))
    (out / bm.FINAL_EVAL).unlink()
    fields = csv_fields(bm.EVAL_DOMAINS)
    (out / EVAL_CSV).write_text(",".join(fields) + "\n" + ",".join(["0"] * len(fields)) + "\n")
    assert not is_finished(out)


@pytest.fixture(scope="module")
def tiny_benchmark(ray_session: None, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """``(plan file, output root)`` of :data:`TINY_PLAN` trained by ``scripts/benchmark.py`` through
    Tune on the module's 2-CPU Ray: one trial at a time. Tests that change runs work on a copy."""
    root = tmp_path_factory.mktemp("tiny_benchmark")
    plan_path = write_plan(root, TINY_PLAN)
    assert load_script("benchmark").main([str(plan_path), "--out", str(root / "out")]) == 0
    return plan_path, root / "out"


def copy_benchmark(tiny_benchmark: tuple[Path, Path], tmp_path: Path) -> tuple[bm.Plan, Path, Path]:
    """``(plan, output root, bench folder)``: a copy of the fixture's benchmark in ``tmp_path``."""
    import shutil

    plan_path, out = tiny_benchmark
    shutil.copytree(out, tmp_path / "out")
    return bm.load_plan(plan_path), tmp_path / "out", tmp_path / "out" / TINY_PLAN["name"]


@pytest.mark.long
@pytest.mark.slow
def test_benchmark_end_to_end(tiny_benchmark: tuple[Path, Path], tmp_path: Path) -> None:
    """The script's outputs (report recomputed from ``results.csv``), one Tune trial at a time on 2
    CPUs (from the trial records), and a second call that schedules nothing."""
    plan_path, out = tiny_benchmark
    plan = bm.load_plan(plan_path)
    bench = out / "tiny"
    for name in ("results.csv", "table.md", "iqm.md", "curves.png", "boxplot.png", "uncertainty.png"):
        assert (bench / name).is_file(), name
    for png in ("curves.png", "boxplot.png", "uncertainty.png"):
        with Image.open(bench / png) as im:
            assert im.format == "PNG" and im.size[0] > 300 and im.size[1] > 200
            im.load()
    results = pd.read_csv(bench / "results.csv")
    # QMIX's checkpoint is also evaluated through FlickerFusion's view: the dropout-only row.
    rows = ["qmix_mlp", "qmix_mlp" + FF_EVAL_SUFFIX, "ff_mlp"]
    assert set(results["domain"]) == set(mpev2.DOMAINS) and set(results["method"]) == set(rows)
    assert len(results) == 2 * 3 * 3 * 3  # envs x method rows x domains x episodes
    assert not results.duplicated(["env", "domain", "method", "seed", "episode"]).any()
    assert (results["env_steps"] >= 1000).all()
    table = bm.parse_markdown_table((bench / "table.md").read_text())
    pd.testing.assert_frame_equal(table, expected_table(results, rows, ["spread", "tag"]))
    # Periodic evaluation in every domain: the curves' raw data.
    for env, method, seed in plan.runs():
        ev = pd.read_csv(bm.run_dir(bench, env, method, seed) / EVAL_CSV)
        assert list(ev.columns) == list(csv_fields(bm.EVAL_DOMAINS))
        assert ev["env_steps"].iloc[0] == 0 and ev["env_steps"].iloc[-1] >= 1000 and len(ev) == 3
        assert (ev["eval_in_domain_team_return_mean"] == ev["eval_team_return_mean"]).all()
    # Each run was a Tune trial; on 2 CPUs (a trial takes 2) they ran one after another.
    records = trial_records(bench, plan)
    assert all(r["trained"] and r["attempt"] == 1 and r["start"] < r["end"] for r in records.values())
    assert len({r["node_id"] for r in records.values()}) == 1 and not overlapping(records)
    assert len(list((bench / bm.TUNE_DIR).iterdir())) == 1, "one Tune experiment"
    # A second call schedules nothing (the runs are finished) and reuses the final evaluations.
    ckpt = bm.run_dir(bench, "spread", "qmix_mlp", 0) / "checkpoint"
    mtime = ckpt.stat().st_mtime_ns
    logs: list[str] = []
    bm.run_benchmark(plan, out, log=logs.append)
    assert ckpt.stat().st_mtime_ns == mtime
    assert sum("not trained again" in s for s in logs) == 4
    assert len(list((bench / bm.TUNE_DIR).iterdir())) == 1, "no Tune experiment when nothing is to train"
    pd.testing.assert_frame_equal(pd.read_csv(bench / "results.csv"), results)
    # A changed plan under the same name is refused rather than mixed in; so is a bad plan.
    changed = write_plan(tmp_path, {**TINY_PLAN, "overrides": {**TINY_OVERRIDES, "lr": 1e-3}}, "changed.yaml")
    with pytest.raises(ValueError, match="another spec"):
        bm.run_benchmark(bm.load_plan(changed), out, log=logs.append)
    with pytest.raises(SystemExit):
        load_script("benchmark").main([str(write_plan(tmp_path, {**TINY_PLAN, "envs": ["mars"]}, "bad.yaml"))])


@pytest.mark.long
@pytest.mark.slow
def test_killed_run_restarts_from_scratch_through_tune(tiny_benchmark: tuple[Path, Path], tmp_path: Path) -> None:
    """A run killed mid-training is trained again from its start (its curve rewritten whole, nothing
    of the killed attempt mixed in) as a Tune trial; the finished runs are not scheduled; the
    report has no duplicate rows and, seeded training being deterministic, equals the first one."""
    plan, out, bench = copy_benchmark(tiny_benchmark, tmp_path)
    results = pd.read_csv(bench / "results.csv")
    finished = {r: (bm.run_dir(bench, *r) / "checkpoint").stat().st_mtime_ns for r in plan.runs()}
    killed = bm.run_dir(bench, "spread", "ff_mlp", 0)
    kill(killed)
    logs: list[str] = []
    bm.run_benchmark(plan, out, log=logs.append)
    assert sum("not trained again" in s for s in logs) == 3 and is_finished(killed)
    assert sum("training it again from the start" in s for s in logs) == 1
    assert "1 of 4 runs to train" in "\n".join(logs)
    for r, mtime in finished.items():
        changed = (bm.run_dir(bench, *r) / "checkpoint").stat().st_mtime_ns != mtime
        assert changed == (r == ("spread", "ff_mlp", 0)), r
    ev = pd.read_csv(killed / EVAL_CSV)
    assert len(ev) == 3 and ev["env_steps"].iloc[0] == 0 and ev["env_steps"].iloc[-1] >= 1000
    assert (killed / bm.FINAL_EVAL).is_file()
    record = json.loads((killed / bm.TRIAL_RECORD).read_text())
    assert record["trained"] and record["end"] is not None
    again = pd.read_csv(bench / "results.csv")
    assert not again.duplicated(["env", "domain", "method", "seed", "episode"]).any()
    pd.testing.assert_frame_equal(again, results)


@pytest.mark.long
@pytest.mark.slow
def test_failing_run_is_retried_then_named(
    tiny_benchmark: tuple[Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    """A run whose training raises is retried (``--max-failures 1``: two attempts), then named in
    the script's final message with its error, and the exit status is 1; the other runs are kept:
    another unfinished run trains to its end in the same Tune run, the finished ones stay as they
    were, and no report is written."""
    import rllib_ff.benchmark.trials as trials

    plan, out, bench = copy_benchmark(tiny_benchmark, tmp_path)
    failing, other = bm.run_dir(bench, "spread", "qmix_mlp", 0), bm.run_dir(bench, "spread", "ff_mlp", 0)
    kill(failing)
    kill(other)
    kept = {r: (bm.run_dir(bench, *r) / "checkpoint").stat().st_mtime_ns for r in plan.runs()[2:]}  # tag's
    report = (bench / "results.csv").stat().st_mtime_ns
    real = trials.train_run

    def train_or_fail(plan, env, method, seed, out, **kwargs):  # shipped to the trials by value
        if (env, method) == ("spread", "qmix_mlp"):
            raise RuntimeError("injected failure at env step 10")
        return real(plan, env, method, seed, out, **kwargs)

    monkeypatch.setattr(trials, "train_run", train_or_fail)
    capsys.readouterr()
    code = load_script("benchmark").main([str(plan.source), "--out", str(out), "--max-failures", "1"])
    err = capsys.readouterr().err
    assert code == 1, err[-3000:]
    message = err[err.index("benchmark.py: ") :]
    assert "1 of 4 runs failed" in message and "up to 2 time(s)" in message
    assert "spread/qmix_mlp/seed0: RuntimeError: injected failure at env step 10" in message
    for name in ("spread/ff_mlp/seed0", "tag/qmix_mlp/seed0", "tag/ff_mlp/seed0"):
        assert name not in message
    error_file = re.search(r"Tune's log: (\S+error\.txt)", message)
    assert error_file and "injected failure" in Path(error_file[1]).read_text()
    record = json.loads((failing / bm.TRIAL_RECORD).read_text())
    assert record["attempt"] == 2 and "injected failure" in record["error"], record
    assert bm.run_done(plan, other, "ff_mlp") and json.loads((other / bm.TRIAL_RECORD).read_text())["trained"]
    assert not bm.run_done(plan, failing, "qmix_mlp")
    for r, mtime in kept.items():
        assert (bm.run_dir(bench, *r) / "checkpoint").stat().st_mtime_ns == mtime, r
    assert (bench / "results.csv").stat().st_mtime_ns == report, "no report while a run is missing"


@pytest.mark.long
def test_two_node_cluster_runs_trials_at_once(tiny_benchmark: tuple[Path, Path], tmp_path: Path) -> None:
    """On a two-node ``ray.cluster_utils.Cluster`` (``RAY_ADDRESS``, 2 CPUs per node: one trial per
    node) the plan's two runs still to train run at the same time on the two nodes (from their
    ``trial.json``), written under ``--storage`` and collected into ``--out``, whose ``results.csv``
    equals the sequential run's (the fixture's, one trial at a time). Of the other two runs one is
    already done in ``--out`` (not scheduled, not collected) and one in ``--storage`` (not
    scheduled, collected)."""
    import shutil
    import subprocess
    import sys

    plan_path, sequential = tiny_benchmark
    plan = bm.load_plan(plan_path)
    out, storage = tmp_path / "out", tmp_path / "storage"
    done_in_out, done_in_storage = ("spread", "qmix_mlp", 0), ("tag", "ff_mlp", 0)
    for root, r in ((out, done_in_out), (storage, done_in_storage)):
        shutil.copytree(bm.run_dir(sequential / "tiny", *r), bm.run_dir(root / "tiny", *r))
    with conftest.two_node_cluster() as (cluster, node_ids):
        env = {**os.environ, "RAY_ADDRESS": cluster.address, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
        cmd = [sys.executable, str(conftest.SCRIPTS / "benchmark.py"), str(plan_path), "--out", str(out)]
        done = subprocess.run(
            [*cmd, "--storage", str(storage)], env=env, capture_output=True, text=True, timeout=600, check=False
        )
        assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    bench, stored = out / "tiny", storage / "tiny"
    assert "2 of 4 runs to train" in done.stderr
    trained = [bm.run_name(*r) for r in plan.runs() if r not in (done_in_out, done_in_storage)]
    records = {k: v for k, v in trial_records(bench, plan).items() if k in trained}  # this run's two trials
    assert overlapping(records) == [tuple(sorted(trained))], records
    assert {r["node_id"] for r in records.values()} == node_ids, "one trial on each node"
    collected = trial_records(bench, plan)
    for r in plan.runs():  # the storage's runs collected into --out, the one done there left as it was
        record = bm.run_dir(stored, *r) / bm.TRIAL_RECORD
        assert record.is_file() == (r != done_in_out), r
        if record.is_file():
            assert json.loads(record.read_text()) == collected[bm.run_name(*r)], r
    assert not (bench / bm.TUNE_DIR).exists() and (stored / bm.TUNE_DIR).is_dir()
    parallel = pd.read_csv(bench / "results.csv")
    pd.testing.assert_frame_equal(parallel, pd.read_csv(sequential / "tiny" / "results.csv"))
    assert (bench / "table.md").read_text() == (sequential / "tiny" / "table.md").read_text()


def test_difference_against_the_baseline_by_hand() -> None:
    results = frame(
        [
            # spread OOD1: base seed means -10, -14 (mean -12, var 8); ff -8, -9 (mean -8.5, var 0.5)
            ("spread", "ood1", "base", 0, [-10, -10]),
            ("spread", "ood1", "base", 1, [-12, -16]),
            ("spread", "ood1", "ff", 0, [-8]),
            ("spread", "ood1", "ff", 1, [-9]),
            # spread OOD2: ff below the baseline, one seed each (no SE)
            ("spread", "ood2", "base", 0, [-5]),
            ("spread", "ood2", "ff", 0, [-7]),
        ]
    )
    diff = bm.difference_summary(results, baseline="base", method="ff").set_index("domain")
    assert diff.loc["ood1", "diff"] == pytest.approx(3.5)
    assert diff.loc["ood1", "se"] == pytest.approx(np.sqrt(8 / 2 + 0.5 / 2))
    assert diff.loc["ood2", "diff"] == pytest.approx(-2.0) and np.isnan(diff.loc["ood2", "se"])
    text = "\n".join(bm.format_differences(results, ["base", "ff"]))
    assert "at or above `base`'s in **1 of 2**" in text
    assert "| spread OOD1 | -12.00 | -8.50 | +3.50 ± 2.06 | 2 / 2 |" in text
    assert f"| spread OOD2 | -5.00 | -7.00 | -2.00 ± {bm.MISSING} | 1 / 1 |" in text
