"""Shared fixtures: the 18 (env, domain) pairs, small rollout helpers, the scripts loader, the tiny
QMIX configs, the ray session and env-id fixtures and a YAML comment check.

Markers (``pyproject.toml``): ``slow`` (end-to-end runs, seconds to a minute each) and ``long``
(minutes each: subprocess sweeps with kill/resume, a two-node cluster, multi-run trainings);
``bash scripts/test.sh --fast`` runs the suite without the ``long`` ones.
"""

from __future__ import annotations

import importlib.util
import itertools
import os
import re
import sys
from collections.abc import Collection, Iterator
from contextlib import contextmanager
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("OMP_NUM_THREADS", "1")

import mpev2

PAIRS = list(itertools.product(mpev2.ENVS, mpev2.DOMAINS))
SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
#: The RLlib env id the QMIX unit tests train and validate on.
SPREAD_ID = "mpev2/spread"

#: The smallest model widths (every backbone, the mixer, the hypernet): config and learner unit tests.
MINI_WIDTHS: dict[str, Any] = {
    "rnn_input_dim": 8,
    "rnn_hidden_dim": 8,
    "attn_embed_dim": 8,
    "mixing_embed_dim": 4,
    "hypernet_embed_dim": 8,
}
#: Model widths of the end-to-end trainings: fast, yet big enough to move the returns a little.
TINY_WIDTHS: dict[str, Any] = {
    "rnn_input_dim": 16,
    "rnn_hidden_dim": 16,
    "mixing_embed_dim": 8,
    "hypernet_embed_dim": 16,
}
#: A tiny training run (``build_config`` overrides): TINY_WIDTHS, 2 envs per runner, batches of 2 episodes.
TINY_OVERRIDES: dict[str, Any] = {**TINY_WIDTHS, "num_envs_per_env_runner": 2, "train_batch_size": 2}


def load_script(name: str, *, register: bool = False) -> ModuleType:
    """``scripts/<name>.py`` as a module named ``_script_<name>``.

    ``register`` puts it in ``sys.modules`` (dataclasses look their module up there while the class
    is built); leave it off for scripts that ship their functions to Ray workers by reference.
    """
    spec = importlib.util.spec_from_file_location(f"_script_{name}", SCRIPTS / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    if register:
        sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def tiny_qmix_config(env: str = SPREAD_ID, **training: Any) -> Any:
    """A ``QMIXConfig`` on ``env`` with MINI_WIDTHS, then ``training`` on top."""
    from rllib_ff.qmix.qmix import QMIXConfig

    return QMIXConfig().environment(env).training(**{**MINI_WIDTHS, **training})


@pytest.fixture(scope="module")
def mpev2_env_ids() -> None:
    """The ``mpev2/*`` RLlib env ids, registered again if missing: a ``ray.shutdown()`` earlier in this
    process (another module, e.g. ``test_qmix_config.py::test_env_ids_survive_ray_shutdown``) drops
    the ids that ``import rllib_ff`` registered. Use with ``pytestmark = pytest.mark.usefixtures(...)``."""
    from ray.tune.registry import ENV_CREATOR, _global_registry

    if not _global_registry.contains(ENV_CREATOR, SPREAD_ID):
        mpev2.register_rllib_envs()


def mpev2_count_caps(env: str) -> list[Any]:
    """FlickerFusion's cap tables of MPEv2 ``env`` in type order, as the algorithm receives them
    through the contract (``rllib_ff.contract.inspect_env``: the env's ``ff_count_caps``)."""
    from rllib_ff.contract import inspect_env

    return list(inspect_env(mpev2.MPEv2Env({"env": env})).count_caps)


def mpev2_intra_max(env: str, domain: Any = "in_domain") -> list[int]:
    """``intra_max`` of MPEv2 ``env`` in ``domain`` in type order, through the contract."""
    from rllib_ff.contract import env_intra_max

    instance = mpev2.MPEv2Env({"env": env, "domain": domain})
    return list(env_intra_max(instance, instance.entity_type_names))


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
        # address="local": a new instance even if another process left a cluster's address behind
        # (/tmp/ray/ray_current_cluster, e.g. a two-node test elsewhere on the machine).
        ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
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


def batch_dims(info: Any) -> dict[str, Any]:
    """Sizes of a learner batch for an env's ``EnvInfo``: agents ``N``, entity rows ``E``, features ``F``,
    actions ``A`` and the rows' ``entity_type``."""
    entity_type = np.repeat(np.arange(len(info.type_caps)), info.type_caps).astype(np.int8)
    return {
        "N": info.n_agents,
        "E": info.n_entities,
        "F": info.n_features,
        "A": info.n_actions,
        "entity_type": entity_type,
    }


@contextmanager
def two_node_cluster(num_cpus: int = 2) -> Iterator[tuple[Any, set[str]]]:
    """A local two-node Ray cluster (head + one added node, ``num_cpus`` logical CPUs each; not
    connected in this process): yields it and its two node ids, shuts it down after."""
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, connect=False, head_node_args={"num_cpus": num_cpus})
    try:
        cluster.add_node(num_cpus=num_cpus)
        cluster.wait_for_nodes()
        node_ids = {n.node_id for n in cluster.list_all_nodes()}
        assert len(node_ids) == 2
        yield cluster, node_ids
    finally:
        cluster.shutdown()
