"""Tests of ``scripts/bench_train.py``: a 3 s window of QMIX-MLP on MPEv2 Spread end to end (slow:
ray start, one algorithm build, a short warm-up, two 3 s windows and a 100-episode replay fill,
well under 60 s on 2 idle CPUs), and its arithmetic and argument parsing on their own.
"""

from __future__ import annotations

import os
import re
from types import ModuleType

import conftest
import pytest
from conftest import load_script

from rllib_ff.perf import probe, totals

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before ray starts its worker processes


def load_bench_train() -> ModuleType:
    return load_script("bench_train", register=True)  # dataclasses need it in sys.modules


@pytest.mark.long
@pytest.mark.slow
def test_bench_train_prints_throughput_sampling_and_memory(capsys: pytest.CaptureFixture[str]) -> None:
    bench = load_bench_train()
    argv = ["--seconds", "3", "--warmup-iters", "2", "--methods", "qmix_mlp", "--full-replay"]
    argv += ["--set", "num_updates_per_iteration=2", "replay_buffer_config={capacity: 100}"]
    assert bench.main(argv) == 0
    out = capsys.readouterr().out
    num = r"[\d,]+"
    assert "2 update(s)/iteration, replay capacity 100 episodes" in out, out
    m = re.search(
        rf"^end-to-end qmix_mlp: ({num}) env steps/s \(({num}) env steps in [\d.]+ s of algo\.train\(\), "
        rf"(\d+) iterations, (\d+) learner updates in the window",
        out,
        re.M,
    )
    assert m, out
    steps, iters, updates = (int(m.group(k).replace(",", "")) for k in (2, 3, 4))
    assert steps > 0
    assert updates == 2 * iters, "num_updates_per_iteration from --set is what the loop runs"
    assert re.search(rf"^sampling-only qmix_mlp: {num} env steps/s ", out, re.M), out
    m = re.search(
        rf"^learner qmix_mlp: median update ([\d.]+) ms \((\d+) updates\), ([\d.]+) updates per 1000 env steps "
        rf"-> learner-bound ceiling ({num}) env steps/s$",
        out,
        re.M,
    )
    assert m, out
    assert float(m.group(1)) > 0 and int(m.group(2)) == updates
    assert float(m.group(3)) == pytest.approx(1e3 * updates / steps, abs=0.01)
    assert re.search(r"^ratio end-to-end / sampling-only qmix_mlp: \d+\.\d\d$", out, re.M), out
    # One torch thread per process on 2 CPUs: the learner and the runner do not oversubscribe.
    assert "threads qmix_mlp: torch.get_num_threads() driver (learner) 1, env runner 1" in out, out
    assert re.search(r"^fraction of min\(sampling-only, learner ceiling\) reached qmix_mlp: \d+\.\d\d$", out, re.M)
    assert re.search(
        rf"^memory qmix_mlp: driver peak RSS {num} MiB, env runner peak RSS {num} MiB, total {num} MiB$", out, re.M
    ), out
    assert re.search(
        rf"^memory qmix_mlp with a full replay \(100 episodes\): driver peak RSS {num} MiB, "
        rf"env runner peak RSS {num} MiB, total {num} MiB$",
        out,
        re.M,
    ), out
    # Agents per env step from RLlib's per-agent step counts: in-domain Spread has 1 to 4 agents.
    m = re.search(r"^qmix_mlp\s.*\s(\d+\.\d{3})\s+(\d+\.\d)$", out, re.M)
    assert m and 1.0 <= float(m.group(1)) <= 4.0, out
    assert float(m.group(2)) > 0, "the machine probe's column"
    assert re.search(r"^machine probe qmix_mlp: \d+\.\d ms before the build, \d+\.\d ms after the stop ", out, re.M), (
        out
    )
    assert re.search(
        r"^target spread mlp >= 1,000 env steps/s end-to-end, stretch 1,300: "
        r"qmix_mlp (MET|NOT MET); stretch (MET|NOT MET)$",
        out,
        re.M,
    ), out


def test_learner_ceiling_and_fraction() -> None:
    bench = load_bench_train()
    # 8 updates of 50 ms per 800 env steps: the learner alone could run 2,000 env steps/s.
    r = bench.Result("qmix_mlp", None, steps=8000, wall_s=10.0, updates=80, update_ms=[40.0, 50.0, 60.0])
    r.sample_steps, r.sample_wall_s = 15000, 10.0
    assert r.updates_per_step == pytest.approx(0.01)
    assert r.learner_ceiling == pytest.approx(2000.0)
    assert r.fraction == pytest.approx(800.0 / 1500.0)  # the sampler (1,500) is the slower side


def test_set_overrides_are_yaml_scalars() -> None:
    """The one ``--set`` parser of every script (rllib_ff.configs.parse_set_items, YAML 1.2): here,
    in bench_update.py and in train.py the same items give the same values (``no`` a string)."""
    bench = load_bench_train()
    items = ["lr=1e-3", "num_updates_per_iteration=8", "double_q=false", "overlap_sampling=no"]
    args = bench.parse_args(["--env", "tag", "--set", *items])
    assert args.env == "tag"
    assert args.overrides == {"lr": 1e-3, "num_updates_per_iteration": 8, "double_q": False, "overlap_sampling": "no"}
    assert isinstance(args.overrides["lr"], float)
    from rllib_ff.configs import parse_set_items

    assert parse_set_items(items) == args.overrides
    for path in [*conftest.SCRIPTS.glob("*.py"), *(conftest.SCRIPTS.parent / "rllib_ff").rglob("*.py")]:
        source = path.read_text()
        assert "def parse_set(" not in source and "yaml.safe_load" not in source, path


def test_summary_reports_medians_and_ff_overhead_per_repeat() -> None:
    """``--repeats``: the table holds per-method medians; FF's overhead is computed from them."""
    bench = load_bench_train()

    def result(method: str, baseline: str | None, rate: float, dropout_share: float = 0.0) -> object:
        agents = 2.2 if method.startswith("ff_") else 2.0  # FF's training compositions: 10% more agents
        r = bench.Result(
            method,
            baseline,
            steps=int(rate * 10),
            agent_steps=int(agents * rate * 10),
            wall_s=10.0,
            sample_steps=int(rate * 11),
        )
        r.sample_wall_s = 10.0
        r.runner_s = {totals.R_SAMPLE: 4.0}
        r.dropout_s = 4.0 * dropout_share
        r.probe_ms = (rate / 100, rate / 100 + 2.0)  # e.g. qmix_mlp at 1000: 10 and 12 ms
        return r

    results = [
        result("qmix_mlp", None, 1000.0),
        result("ff_mlp", "qmix_mlp", 900.0, 0.03),
        result("qmix_mlp", None, 1100.0),
        result("ff_mlp", "qmix_mlp", 1050.0, 0.02),
        result("qmix_mlp", None, 1200.0),
        result("ff_mlp", "qmix_mlp", 1150.0, 0.04),
    ]
    lines: list[str] = []
    bench.report_summary(results, lines.append)
    text = "\n".join(lines)
    assert "medians over 3 repeats" in text
    assert re.search(r"^qmix_mlp\s+1,100\s", text, re.M) and re.search(r"^ff_mlp\s+1,050\s", text, re.M), text
    # Median rates 1100 vs 1050: +4.8% wall time per env step; per repeat 1000/900, 1100/1050, 1200/1150.
    assert "overhead ff_mlp vs qmix_mlp (wall time per env step): +4.8% end-to-end" in text
    assert "(per repeat, end-to-end: +11.1%, +4.8%, +4.3%)" in text
    assert "EntityDropout itself: 3.0% of the runner's sample time" in text
    # Per agent step: 2.0 * 1100 = 2200 against 2.2 * 1050 = 2310 agent steps/s, -4.8%.
    assert "per agent step: -4.8% end-to-end; ff_mlp's training episodes have +10.0% agents per env step" in text
    # Agents per step, then the probe: the median over repeats of each repeat's mean (11, 12, 13 ms).
    assert re.search(r"^qmix_mlp\s.*\s2\.000\s+12\.0$", text, re.M), text
    assert re.search(r"^ff_mlp\s.*\s2\.200\s+11\.5$", text, re.M), text
    assert "machine probe over the run: 9.0 to 14.0 ms (median 11.8;" in text


def test_machine_probe_times_the_same_work() -> None:
    """The probe is a real packed-GRU pass (positive, finite ms), leaves torch's thread count and
    global RNG as it found them, and does the same work every call (same output gradient)."""
    import torch

    threads = torch.get_num_threads()
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    ms = [probe.machine_probe() for _ in range(2)]
    assert all(0 < x < 60_000 for x in ms), ms
    assert torch.get_num_threads() == threads
    torch.testing.assert_close(torch.rand(3), expected)  # the probe's init did not draw from it


def test_agent_steps_of_a_result() -> None:
    """RLlib's per-agent lifetime counts (new API stack) are summed; a plain count is taken as is."""
    assert totals.agent_step_total({"agent_0": 300, "agent_1": 200.0}) == 500
    assert totals.agent_step_total(42) == 42 and totals.agent_step_total(None) == 0


@pytest.mark.parametrize(
    "argv",
    [
        ["--repeats", "0"],
        ["--seconds", "0"],
        ["--methods", "qmix_gru"],
        ["--env", "pong"],
        ["--set", "lr"],
        ["--compositions", "mixed"],
    ],
)
def test_bad_arguments_are_refused(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        load_bench_train().parse_args(argv)
    err = capsys.readouterr().err
    assert argv[0] in err or "invalid choice" in err, err


@pytest.mark.parametrize("compositions", ["own", "uniform", "flicker_fusion"])
def test_compositions_give_every_method_the_same_training_weights(compositions: str) -> None:
    """``--compositions own`` keeps each method's training reset weights (FlickerFusion: the
    reference's, set at validation; QMIX: uniform, the env's default); a scheme applies to every
    method, FlickerFusion included."""
    bench = load_bench_train()
    assert bench.parse_args(["--compositions", compositions]).compositions == compositions
    weights = {}
    for method in ("qmix_mlp", "ff_mlp"):
        config = bench.training_config("spread", method, {}, compositions)
        config.validate()
        weights[method] = config.env_config.get("composition_weights", "uniform")
    if compositions == "own":
        assert weights == {"qmix_mlp": "uniform", "ff_mlp": "flicker_fusion"}
    else:
        assert weights == {"qmix_mlp": compositions, "ff_mlp": compositions}
