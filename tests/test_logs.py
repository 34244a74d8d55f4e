"""Readable output, without Ray: the progress line's ETA text, the known-harmless warning filter
(by logger and message: other messages of those loggers still print) and the sweep summary's
columns (never run together)."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest

from rllib_ff.configs import load_sweep_config
from rllib_ff.logs import KNOWN_HARMLESS, format_duration, install_log_filters, progress_text
from rllib_ff.sweep import format_summary

ROOT = Path(__file__).resolve().parents[1]


def test_durations_and_eta_read_well_in_a_log() -> None:
    assert [format_duration(s) for s in (0, 42.4, 185, 3599.6, 7620, -1, float("nan"))] == [
        "0s", "42s", "3m05s", "1h00m", "2h07m", "?", "?"
    ]  # fmt: skip
    assert progress_text(elapsed_s=100, done=100_000, total=1_000_000) == "elapsed 1m40s  1000 steps/s  ETA 15m00s"
    assert progress_text(elapsed_s=100, done=1_000_000, total=1_000_000).endswith("ETA 0s")
    assert progress_text(elapsed_s=0, done=0, total=10) == "elapsed 0s  ? steps/s  ETA ?"
    # A run resumed at 500k after 1000 s: the rate counts the 100 s and 100k steps since.
    text = progress_text(elapsed_s=1100, done=600_000, total=1_000_000, since_s=1000, since_done=500_000)
    assert text == "elapsed 18m20s  1000 steps/s  ETA 6m40s"


def test_known_harmless_warnings_are_dropped_by_logger_and_message(caplog: pytest.LogCaptureFixture) -> None:
    install_log_filters()
    install_log_filters()  # idempotent: one filter per logger
    name = "ray.rllib.algorithms.algorithm_config"
    logger = logging.getLogger(name)
    assert sum(type(f).__name__ == "_DropMatching" for f in logger.filters) == 1
    with caplog.at_level(logging.WARNING):
        logger.propagate, before = True, logger.propagate  # Ray's loggers stop at "ray"; let caplog see them
        try:
            logger.warning("You are running QMIX on the new API stack! This is the new default ...")
            logger.warning("Something else about the config")
            logging.getLogger("ray.tune.utils.util").warning("Install gputil for GPU system monitoring.")
            logging.getLogger("some.other.logger").warning("You are running QMIX on the new API stack!")
        finally:
            logger.propagate = before
    messages = [r.getMessage() for r in caplog.records]
    assert "Something else about the config" in messages
    assert "You are running QMIX on the new API stack!" in messages, "another logger's record is kept"
    assert not any(m.startswith("You are running QMIX on the new API stack! This") for m in messages)
    assert not any("gputil" in m for m in messages)
    assert set(KNOWN_HARMLESS) >= {name, "ray.tune.utils.util", "ray._common.deprecation"}


def test_sweep_summary_columns_are_apart() -> None:
    cfg = load_sweep_config(ROOT / "tune_configs" / "spread" / "ff_mlp.yaml")  # search keys lr, rnn_hidden_dim
    learned = {"env_steps": 800, "num_gradient_updates": 32, "td_loss": 0.00123456, "train_team_return_mean": -300.5}
    rows = [
        {"lr": 0.0003, "rnn_hidden_dim": 128, **learned, cfg.metric: -251.80808, "status": "ok"},
        {"lr": 0.0005, "rnn_hidden_dim": 64, cfg.metric: None, "status": "unfinished"},  # no report yet
    ]
    header, first, second = format_summary(rows, cfg)
    assert header.split() == [
        "lr", "rnn_hidden_dim", "env_steps", "updates", "td_loss", "train_return", "metric", "status"
    ]  # fmt: skip
    assert first.split() == ["0.0003", "128", "800", "32", "0.001235", "-300.5", "-251.81", "ok"]
    assert second.split() == ["0.0005", "64", "nan", "nan", "nan", "nan", "nan", "unfinished"]
    assert "lrrnn" not in header
