"""Shared fixtures: the 18 (env, domain) pairs, small rollout helpers and a YAML comment check."""

from __future__ import annotations

import itertools
import os
import re
from collections.abc import Collection

import numpy as np
import pytest

os.environ.setdefault("OMP_NUM_THREADS", "1")

import mpev2

PAIRS = list(itertools.product(mpev2.ENVS, mpev2.DOMAINS))


def pair_id(pair: tuple[str, str]) -> str:
    return f"{pair[0]}-{pair[1]}"


def random_episode(env, rng: np.random.Generator, seed: int | None = None):
    """Run one episode with uniform random actions; yields ``(obs, rewards, terms, truncs, infos)``."""
    obs, infos = env.reset(seed=seed)
    yield obs, None, None, None, infos
    while env.agents:
        actions = {a: int(rng.integers(0, 5)) for a in env.agents}
        out = env.step(actions)
        yield out


@pytest.fixture(scope="module")
def ray_session():
    """A local 2-CPU ray for one test module (left alone if one is already running)."""
    import ray

    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    if started:
        ray.shutdown()


@pytest.fixture(params=PAIRS, ids=pair_id)
def pair(request) -> tuple[str, str]:
    return request.param


# ---------------------------------------------------------------------------- YAML comments
KEY_LINE = re.compile(r"^(?P<indent>\s*)(?P<key>[A-Za-z_][\w]*):(?P<rest>.*)$")
VALUE_COMMENT = re.compile(r"^(?P<value>.*?)(?:(?:^|\s+)#\s*(?P<comment>.*))?$")


def uncommented_keys(text: str, name: str, *, headers: Collection[str], header_comments: bool) -> tuple[list[str], int]:
    """``(problems, n_key_lines)`` for a YAML file whose every key should carry a ``# comment``.

    A key line is ``key: value  # comment``; a top-level ``key:`` with no value opens a block and
    must be one of ``headers`` (its comment is required only with ``header_comments``). Flow-style
    mappings (``{a: 1}``) count as one key line. ``n_key_lines`` counts all key lines, headers too,
    so callers can check that every key of the parsed file sits on its own line.
    """
    problems, n = [], 0
    for lineno, line in enumerate(text.splitlines(), 1):
        m = KEY_LINE.match(line)
        if not m or line.lstrip().startswith("#"):
            continue
        n += 1
        vc = VALUE_COMMENT.match(m["rest"])
        value, comment = vc["value"].strip(), (vc["comment"] or "").strip()
        if not m["indent"] and not value:
            if m["key"] not in headers:
                problems.append(f"{name}:{lineno}: unknown section header {line!r}; allowed: {sorted(headers)}")
            elif header_comments and not comment:
                problems.append(f"{name}:{lineno}: no comment on header {line.strip()!r}")
            continue
        if not comment:
            problems.append(f"{name}:{lineno}: no comment on {line.strip()!r}")
    return problems, n
