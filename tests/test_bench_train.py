"""End-to-end smoke test of ``scripts/bench_train.py``: a 3 s window of QMIX-MLP on MPEv2 Spread.

Slow (ray start, one algorithm build, a short warm-up and two 3 s windows: well under 60 s on
2 idle CPUs).
"""

from __future__ import annotations

import importlib.util
import os
import re
import sys
from pathlib import Path
from types import ModuleType

import pytest

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before ray starts its worker processes

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "bench_train.py"


def load_bench_train() -> ModuleType:
    spec = importlib.util.spec_from_file_location("_script_bench_train", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look the module up while the class is built
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_bench_train_prints_throughput_sampling_and_memory(capsys: pytest.CaptureFixture[str]) -> None:
    bench = load_bench_train()
    assert bench.main(["--seconds", "3", "--warmup-iters", "2", "--methods", "qmix_mlp"]) == 0
    out = capsys.readouterr().out
    num = r"[\d,]+"
    m = re.search(
        rf"^end-to-end qmix_mlp: ({num}) env steps/s \(({num}) env steps in [\d.]+ s of algo\.train\(\), "
        rf"(\d+) iterations, (\d+) learner updates in the window",
        out,
        re.M,
    )
    assert m, out
    assert int(m.group(2).replace(",", "")) > 0
    assert int(m.group(4)) >= 1, "no learner update in the measured window"
    assert re.search(rf"^sampling-only qmix_mlp: {num} env steps/s ", out, re.M), out
    assert re.search(r"^ratio end-to-end / sampling-only qmix_mlp: \d+\.\d\d$", out, re.M), out
    assert re.search(
        rf"^memory qmix_mlp: driver peak RSS {num} MiB, env runner peak RSS {num} MiB, total {num} MiB$", out, re.M
    ), out
    assert re.search(
        r"^target >= 600 env steps/s end-to-end \(paper GPU rig: 646\), stretch 1,500: "
        r"qmix_mlp (MET|NOT MET); stretch (MET|NOT MET)$",
        out,
        re.M,
    ), out


def test_summary_reports_medians_and_ff_overhead_per_repeat() -> None:
    """``--repeats``: the table holds per-method medians; FF's overhead is computed from them."""
    bench = load_bench_train()

    def result(method: str, baseline: str | None, rate: float, dropout_share: float = 0.0) -> object:
        r = bench.Result(method, baseline, steps=int(rate * 10), wall_s=10.0, sample_steps=int(rate * 11))
        r.sample_wall_s = 10.0
        r.runner_s = {bench.R_SAMPLE: 4.0}
        r.dropout_s = 4.0 * dropout_share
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


@pytest.mark.parametrize("argv", [["--repeats", "0"], ["--seconds", "0"], ["--methods", "qmix_gru"]])
def test_bad_arguments_are_refused(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        load_bench_train().parse_args(argv)
    err = capsys.readouterr().err
    assert argv[0] in err or "invalid choice" in err, err
