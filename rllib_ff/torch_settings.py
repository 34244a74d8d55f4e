"""Process-wide torch settings of rllib_ff's learner and env-runner processes.

RLlib seeds torch in every seeded Learner and EnvRunner (``update_global_seed_if_necessary``),
and on a CPU build that seeding also calls ``torch.use_deterministic_algorithms(True)``. With
that mode on, torch by default fills the memory of every new uninitialised tensor
(``torch.empty``, ``new_empty``, ``empty_like``) with NaN
(``torch.utils.deterministic.fill_uninitialized_memory``), a debugging aid that makes a read of
memory nobody wrote show up as NaN. Its cost is one extra pass over every new tensor, a few
percent of a QMIX learner update (results/throughput/README.md, "Numbers behind design
choices"), most of it in the packed GRU's and the attention encoder's preallocated buffers, which
are written before they are read.

:func:`skip_empty_tensor_fill` turns only that fill off; deterministic algorithms stay on, so
seeded runs stay reproducible (the seeded-run tests check that two runs with one seed give the
same results). It is a setting of the whole process, made after RLlib's seeding.
"""

from __future__ import annotations

import torch

__all__ = ["skip_empty_tensor_fill"]


def skip_empty_tensor_fill() -> None:
    """Stop torch from filling new uninitialised tensors with NaN under deterministic algorithms."""
    torch.utils.deterministic.fill_uninitialized_memory = False
