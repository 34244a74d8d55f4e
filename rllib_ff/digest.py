"""Seeded short runs and a digest of what they learned: the check that a change moved no number.

A refactor that only moves code must leave every learning number as it was. :func:`weights_digest`
builds a method's config for an MPEv2 env (``rllib_ff.experiment.build_config``, training seed
``seed``), trains ``iterations`` iterations with the env runner in the driver process
(``num_env_runners=0``: one process, so the run is deterministic on one machine) and
:data:`DIGEST_OVERRIDES` (two parallel envs, a batch of two episodes: every iteration samples two
episodes, then does its gradient updates), and returns the SHA-256 over every learner module's weights (the agent
and the mixer with their target copies), in module and parameter-name order, with shapes and
dtypes. Equal digests mean bit-identical weights.

The digest depends on the machine (BLAS kernels differ between CPUs), so records are compared on
the machine that wrote them: ``scripts/weights_digest.py --out F`` records every method's digest
before a change, ``--check F`` after it (exit 1 naming the methods whose weights moved).
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

#: Overrides of every digest run: small enough for seconds per method, large enough to update.
DIGEST_OVERRIDES: Mapping[str, Any] = {"num_envs_per_env_runner": 2, "train_batch_size": 2}
#: Training iterations of a digest run (each samples, then updates; later batches reuse replayed episodes).
DIGEST_ITERATIONS = 3


def state_digest(weights: Mapping[str, Any]) -> str:
    """SHA-256 of a nested ``{name: array | mapping}`` state: names sorted at every level, each
    array's name, dtype, shape and bytes."""
    h = hashlib.sha256()

    def feed(prefix: str, value: Any) -> None:
        if isinstance(value, Mapping):
            for key in sorted(value, key=str):
                feed(f"{prefix}/{key}", value[key])
            return
        arr = np.ascontiguousarray(np.asarray(value))
        h.update(f"{prefix}|{arr.dtype.str}|{arr.shape}".encode())
        h.update(arr.tobytes())

    feed("", weights)
    return h.hexdigest()


def weights_digest(
    env: str,
    method: str,
    *,
    seed: int = 0,
    iterations: int = DIGEST_ITERATIONS,
    overrides: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Train ``method`` on ``env`` for ``iterations`` seeded iterations (see the module docstring);
    ``{"digest": sha256, "env_steps": ..., "num_gradient_updates": ...}``."""
    from rllib_ff.experiment import build_config
    from rllib_ff.qmix.constants import NUM_GRADIENT_UPDATES_LIFETIME

    config = build_config(
        env, method, seed=seed, overrides={**DIGEST_OVERRIDES, **(overrides or {})}, num_env_runners=0
    )
    algo = config.build_algo()
    try:
        result: Mapping[str, Any] = {}
        for _ in range(iterations):
            result = algo.train()
        weights = algo.learner_group.get_weights()
        return {
            "digest": state_digest(weights),
            "env_steps": int(result["env_runners"]["num_env_steps_sampled_lifetime"]),
            "num_gradient_updates": int(result.get(NUM_GRADIENT_UPDATES_LIFETIME, 0)),
        }
    finally:
        algo.stop()


def compare_digests(recorded: Mapping[str, Mapping[str, Any]], now: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """The keys (``<env>/<method>``) whose digest differs between two records, or that only one has."""
    keys: Sequence[str] = sorted(set(recorded) | set(now))
    return [k for k in keys if (recorded.get(k) or {}).get("digest") != (now.get(k) or {}).get("digest")]
