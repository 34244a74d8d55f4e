"""Readable logs: progress text with an ETA, and the one filter of known-harmless Ray/RLlib warnings.

:func:`format_duration` writes seconds as ``42s`` / ``3m05s`` / ``2h07m``; :func:`progress_text`
gives ``elapsed 3m05s  1234 steps/s  ETA 12m40s`` for a run at ``done`` of ``total`` env steps
(plain text, one line, for log files: no carriage returns, no bars).

:data:`KNOWN_HARMLESS` lists, by logger name and message pattern, the warnings Ray and RLlib print
for every run of this project that say nothing about it (QMIX is meant to run on the new API stack;
our RLModules take RLlib's own constructor path; no GPU monitor is wanted; Ray's token-auth
notice). :func:`install_log_filters` attaches one :class:`logging.Filter` to exactly those loggers
(a filter on a logger sees only that logger's own records), so every other warning, of these loggers
too, still prints. ``import rllib_ff`` installs it, also in Ray's worker processes, which import
the package to build our env runners. ``RLLIB_FF_SHOW_ALL_WARNINGS=1`` turns the filter off.
"""

from __future__ import annotations

import logging
import math
import os
import re
from collections.abc import Mapping

#: logger name -> regular expressions of its messages that are dropped (``re.search``).
KNOWN_HARMLESS: Mapping[str, tuple[str, ...]] = {
    "ray.rllib.algorithms.algorithm_config": (r"^You are running \w+ on the new API stack!",),
    "ray._common.deprecation": (r"`RLModule\(config=\[RLModuleConfig object\]\)` has been deprecated",),
    "ray.tune.utils.util": (r"^Install gputil for GPU system monitoring",),
    "ray._private.authentication.authentication_token_setup": (r"^Token authentication is enabled",),
}
#: Set to 1 to see every warning (no filter installed).
SHOW_ALL_ENV = "RLLIB_FF_SHOW_ALL_WARNINGS"


class _DropMatching(logging.Filter):
    def __init__(self, patterns: tuple[str, ...]) -> None:
        super().__init__()
        self.patterns = tuple(re.compile(p) for p in patterns)

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        return not any(p.search(message) for p in self.patterns)


def install_log_filters(known: Mapping[str, tuple[str, ...]] = KNOWN_HARMLESS) -> None:
    """Attach the filter of ``known`` to each of its loggers, once (idempotent)."""
    if os.environ.get(SHOW_ALL_ENV) == "1":
        return
    for name, patterns in known.items():
        logger = logging.getLogger(name)
        if not any(isinstance(f, _DropMatching) for f in logger.filters):
            logger.addFilter(_DropMatching(patterns))


def format_duration(seconds: float) -> str:
    """``42s``, ``3m05s``, ``2h07m`` (``?`` for a negative or non-finite value)."""
    if not math.isfinite(seconds) or seconds < 0:
        return "?"
    s = round(seconds)
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{s % 3600 // 60:02d}m"


def progress_text(*, elapsed_s: float, done: int, total: int, since_s: float = 0.0, since_done: int = 0) -> str:
    """``elapsed 3m05s  1234 steps/s  ETA 12m40s`` at ``done`` of ``total`` env steps.

    The rate (and so the ETA) counts only the steps and seconds after ``since_done`` / ``since_s``
    (a resumed run's starting point), so a resume does not report an inflated rate.
    """
    span, steps = elapsed_s - since_s, done - since_done
    rate = steps / span if span > 0 and steps > 0 else float("nan")
    left = max(total - done, 0)
    eta = "0s" if left == 0 else format_duration(left / rate) if math.isfinite(rate) else "?"
    rate_text = f"{rate:.0f}" if math.isfinite(rate) else "?"
    return f"elapsed {format_duration(elapsed_s)}  {rate_text} steps/s  ETA {eta}"
