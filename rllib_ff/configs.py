"""Per-env QMIX defaults from ``tune_configs/defaults/<env>.yaml`` and the method registry.

Each YAML has ``budget`` (``total_env_steps``, ``test_interval``, ``test_episodes``), ``common``
(QMIXConfig attributes for both backbones) and ``mlp`` / ``attention`` (per-backbone values).
``METHODS`` is the one registry of method names: method -> QMIXConfig overrides.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType
from typing import Any

import mpev2
import yaml

CONFIG_DIR = Path(__file__).resolve().parents[1] / "tune_configs"
DEFAULTS_DIR = CONFIG_DIR / "defaults"
SECTIONS = ("budget", "common", "mlp", "attention")
BUDGET_KEYS = ("total_env_steps", "test_interval", "test_episodes")
#: Keys that go to ``.env_runners()`` rather than ``.training()``.
RUNNER_KEYS = ("num_envs_per_env_runner",)

#: Key of a method's ``QMIXConfig.flicker_fusion()`` arguments.
FLICKER_FUSION = "flicker_fusion"

#: Method name -> QMIXConfig ``training()`` overrides (``flicker_fusion``: ``.flicker_fusion()``).
METHODS: Mapping[str, Mapping[str, Any]] = MappingProxyType(
    {
        "qmix_mlp": MappingProxyType({"backbone": "mlp"}),
        "qmix_attention": MappingProxyType({"backbone": "attention"}),
        "ff_mlp": MappingProxyType({"backbone": "mlp", FLICKER_FUSION: {"enabled": True, "mode": "domain_aware"}}),
        "ff_attention": MappingProxyType(
            {"backbone": "attention", FLICKER_FUSION: {"enabled": True, "mode": "domain_aware"}}
        ),
        "ff_mlp_noda": MappingProxyType({"backbone": "mlp", FLICKER_FUSION: {"enabled": True, "mode": "uniform"}}),
        "ff_attention_noda": MappingProxyType(
            {"backbone": "attention", FLICKER_FUSION: {"enabled": True, "mode": "uniform"}}
        ),
    }
)


def check_method(method: str) -> Mapping[str, Any]:
    if method not in METHODS:
        raise ValueError(f"Unknown method {method!r}; allowed: {list(METHODS)}")
    return METHODS[method]


def load_yaml(path: Path) -> dict[str, Any]:
    with open(path) as f:
        data = yaml.safe_load(f)
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping at the top level")
    return data


def settable_keys() -> frozenset[str]:
    """Keys a defaults file may set: ``QMIXConfig.training()`` parameters and runner keys."""
    from ray.rllib.algorithms.algorithm_config import AlgorithmConfig

    from rllib_ff.qmix.qmix import QMIXConfig

    names = set(inspect.signature(QMIXConfig.training).parameters) | set(
        inspect.signature(AlgorithmConfig.training).parameters
    )
    return frozenset((names - {"self", "kwargs"}) | set(RUNNER_KEYS))


def load_defaults(env: str) -> dict[str, dict[str, Any]]:
    """The validated defaults file of ``env`` (sections as in the module docstring)."""
    mpev2.domains.check_env(env)
    path = DEFAULTS_DIR / f"{env}.yaml"
    data = load_yaml(path)
    unknown = set(data) - set(SECTIONS)
    if unknown:
        raise ValueError(f"{path}: unknown section(s) {sorted(unknown)}; allowed: {list(SECTIONS)}")
    budget = data.get("budget", {})
    bad = set(budget) - set(BUDGET_KEYS)
    if bad:
        raise ValueError(f"{path}: budget has unknown key(s) {sorted(bad)}; allowed: {list(BUDGET_KEYS)}")
    allowed = settable_keys()
    for section in ("common", "mlp", "attention"):
        for key in data.get(section) or {}:
            if key not in allowed:
                raise ValueError(f"{path}: {section}.{key} is not a QMIXConfig training/env-runner field")
    return {s: dict(data.get(s) or {}) for s in SECTIONS}


def training_overrides(env: str, method: str) -> dict[str, Any]:
    """QMIXConfig ``training()`` / env-runner values for ``env`` and ``method``."""
    method_cfg = dict(check_method(method))
    d = load_defaults(env)
    return {**d["common"], **d[method_cfg["backbone"]], **method_cfg}
