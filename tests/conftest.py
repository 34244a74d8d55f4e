"""Shared fixtures: the 18 (env, domain) pairs and small rollout helpers."""

from __future__ import annotations

import itertools
import os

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
