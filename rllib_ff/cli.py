"""Argument types shared by the command-line scripts (``scripts/*.py``).

Each rejects bad input at parse time with argparse's usual "argument --x: ..." message, which
names the flag and the allowed values, before Ray or any model starts.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def int_at_least(minimum: int) -> Callable[[str], int]:
    """An argparse ``type``: an int ``>= minimum``."""

    def parse(value: str) -> int:
        try:
            n = int(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an int >= {minimum}, got {value!r}") from None
        if n < minimum:
            raise argparse.ArgumentTypeError(f"expected an int >= {minimum}, got {n}")
        return n

    parse.__name__ = f"int >= {minimum}"  # argparse names the type in some messages
    return parse


#: ``type=`` for counts that must be positive (steps, episodes, intervals, fps).
positive_int = int_at_least(1)
#: ``type=`` for seeds and counts that may be zero (env runners, retries).
non_negative_int = int_at_least(0)


def output_path(value: str) -> str:
    """An argparse ``type`` for ``--out``: any path but the empty (or blank) string, which would
    silently mean the current folder."""
    if not value.strip():
        raise argparse.ArgumentTypeError(
            f"expected a path, got {value!r} (an empty --out would write into the current folder; give '.' for that)"
        )
    return value


output_path.__name__ = "path"


def non_negative_float(value: str) -> float:
    """An argparse ``type``: a finite float ``>= 0`` (e.g. ``--num-gpus-per-learner 0.5``)."""
    try:
        x = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {value!r}") from None
    if not math.isfinite(x) or x < 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {value!r}")
    return x


non_negative_float.__name__ = "number >= 0"
