"""Seeded learners and env runners keep torch's deterministic algorithms but not its NaN fill of new
tensors (rllib_ff.torch_settings)."""

from __future__ import annotations

import pytest
import torch
from conftest import TINY_WIDTHS

from rllib_ff.experiment import build_config


@pytest.fixture
def fill_restored():
    before = (torch.are_deterministic_algorithms_enabled(), torch.utils.deterministic.fill_uninitialized_memory)
    yield
    torch.use_deterministic_algorithms(before[0])
    torch.utils.deterministic.fill_uninitialized_memory = before[1]


@pytest.mark.parametrize("part", ["learner", "env_runner"])
def test_seeded_parts_turn_off_only_the_nan_fill(part: str, fill_restored) -> None:
    cfg = build_config("spread", "qmix_mlp", seed=3, num_env_runners=0, overrides={**TINY_WIDTHS})
    cfg.validate()
    torch.use_deterministic_algorithms(False)
    torch.utils.deterministic.fill_uninitialized_memory = True
    if part == "learner":
        cfg.build_learner()
    else:
        cfg.env_runner_cls(config=cfg).stop()
    assert torch.are_deterministic_algorithms_enabled()  # RLlib's seeding, kept
    assert torch.utils.deterministic.fill_uninitialized_memory is False
    x = torch.full((1 << 16,), 7.0)
    del x  # its block is free again, holding 7.0s (or other leftovers)
    assert not torch.isnan(torch.empty(1 << 16)).all()  # the fill would make every element NaN
