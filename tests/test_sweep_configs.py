"""The per-(env, method) sweep configs (``tune_configs/<env>/<method>.yaml``) and their loader.

The files on disk are exactly ``mpev2.ENVS`` x ``METHODS``; every file loads, documents every key
with a comment and keeps its env's defaults budget; all methods of an env share the search space's
keys, sampler kinds and sizes, ``num_samples``, budget and metric (paper section 5: the same degree
of freedom and sample size for every method); ``param_space()`` gives ray.tune samplers and a
sampled point builds a QMIXConfig that validates. Broken files are a ValueError that names the file
and the field.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import itertools
import re
from pathlib import Path
from typing import Any

import mpev2
import pytest
import yaml
from conftest import uncommented_keys
from ray import tune
from ray.tune.search.sample import Domain

import rllib_ff.configs as configs
from rllib_ff.configs import (
    BUDGET_KEYS,
    CONFIG_DIR,
    FLICKER_FUSION,
    METHODS,
    METRICS,
    SAMPLERS,
    SWEEP_KEYS,
    SweepConfig,
    load_defaults,
    load_sweep_config,
    sweep_config_path,
    sweep_trial_overrides,
)
from rllib_ff.experiment import build_config

PAIRS = list(itertools.product(mpev2.ENVS, METHODS))
#: Top-level keys that open a block (``budget:`` / ``search_space:`` on a line of their own).
BLOCK_KEYS = ("budget", "search_space", "fixed")


# The mpev2 env ids, registered again after an earlier ray.shutdown() (see conftest.py).
pytestmark = pytest.mark.usefixtures("mpev2_env_ids")


def pair_id(pair: tuple[str, str]) -> str:
    return f"{pair[0]}-{pair[1]}"


def load(env: str, method: str) -> SweepConfig:
    return load_sweep_config(sweep_config_path(env, method))


# ---------------------------------------------------------------------------- the files
def test_files_equal_envs_x_methods() -> None:
    found = {p.relative_to(CONFIG_DIR).as_posix() for p in CONFIG_DIR.rglob("*") if p.is_file()}
    found = {f for f in found if not f.startswith("defaults/")}
    assert found == {f"{env}/{method}.yaml" for env, method in PAIRS}
    dirs = {p.name for p in CONFIG_DIR.iterdir() if p.is_dir()}
    assert dirs == {*mpev2.ENVS, "defaults"}
    assert sweep_config_path("spread", "ff_mlp") == CONFIG_DIR / "spread" / "ff_mlp.yaml"


@pytest.mark.parametrize("pair", PAIRS, ids=pair_id)
def test_file_loads_and_matches_its_location(pair: tuple[str, str]) -> None:
    env, method = pair
    cfg = load(env, method)
    assert (cfg.env, cfg.method) == pair
    assert list(yaml.safe_load(cfg.path.read_text())) == list(SWEEP_KEYS), "keys in the schema's order"
    assert cfg.metric == METRICS[0] and cfg.mode == "max"
    assert cfg.eval_domains() == ("in_domain",), "tuning never looks at OOD"


@pytest.mark.parametrize("pair", PAIRS, ids=pair_id)
def test_every_key_has_a_comment(pair: tuple[str, str]) -> None:
    path = sweep_config_path(*pair)
    text = path.read_text()
    problems, n_lines = uncommented_keys(text, path.name, headers=BLOCK_KEYS, header_comments=True)
    assert not problems, "\n".join(problems)
    data = yaml.safe_load(text)
    # Top-level keys plus the entries of budget / search_space / fixed (a sampler is one flow-style line).
    n_keys = len(data) + sum(len(data[k]) for k in BLOCK_KEYS)
    assert n_lines == n_keys, "every key is on its own line (samplers in flow style)"


@pytest.mark.parametrize("pair", PAIRS, ids=pair_id)
def test_budget_equals_defaults(pair: tuple[str, str]) -> None:
    env, method = pair
    assert load(env, method).budget == load_defaults(env)["budget"]


@pytest.mark.parametrize("env", mpev2.ENVS)
def test_methods_of_an_env_get_the_same_tuning(env: str) -> None:
    """Same keys, sampler kinds, number of values, num_samples, budget, metric, mode, fixed keys."""

    def shape(cfg: SweepConfig) -> Any:
        space = {k: {name: len(args) for name, args in spec.items()} for k, spec in cfg.search_space.items()}
        return space, cfg.num_samples, cfg.budget, cfg.metric, cfg.mode, sorted(cfg.fixed)

    shapes = {method: shape(load(env, method)) for method in METHODS}
    reference = shapes["qmix_mlp"]
    assert all(s == reference for s in shapes.values()), shapes


@pytest.mark.parametrize("pair", PAIRS, ids=pair_id)
def test_grid_lies_around_the_method_defaults(pair: tuple[str, str]) -> None:
    """The paper's lr x width search: both learning rates, and the method's own default GRU width
    among the searched ones (its defaults-file value is one grid point)."""
    env, method = pair
    cfg = load(env, method)
    assert set(cfg.search_space) == {"lr", "rnn_hidden_dim"}
    assert cfg.search_space["lr"] == {"grid": [0.0003, 0.0005]}
    defaults = configs.training_overrides(env, method)
    assert defaults["lr"] in cfg.search_space["lr"]["grid"]
    assert defaults["rnn_hidden_dim"] in cfg.search_space["rnn_hidden_dim"]["grid"], defaults["rnn_hidden_dim"]


# ---------------------------------------------------------------------------- param_space / trial config
@pytest.mark.parametrize("pair", PAIRS, ids=pair_id)
def test_param_space_builds_a_valid_config(pair: tuple[str, str]) -> None:
    env, method = pair
    cfg = load(env, method)
    space = cfg.param_space()
    assert set(space) == set(cfg.search_space)
    for key, spec in cfg.search_space.items():
        ((name, args),) = spec.items()
        if name == "grid":
            assert space[key] == {"grid_search": args}
        else:
            assert isinstance(space[key], Domain), key
    # The first and the last value of every key (discrete samplers; bounds of the continuous ones).
    for pick in (0, -1):
        sampled = {
            k: args[pick] if name in ("choice", "grid") else args[0]
            for k, spec in cfg.search_space.items()
            for name, args in spec.items()
        }
        overrides = sweep_trial_overrides(cfg, sampled)
        config = build_config(env, method, overrides=overrides)
        config.validate()
        for key, value in sampled.items():
            assert getattr(config, key) == value, key
        assert config.backbone == METHODS[method]["backbone"]
        assert config.flicker_fusion_config["enabled"] is (FLICKER_FUSION in METHODS[method])


def test_param_space_samplers() -> None:
    cfg = load("spread", "qmix_mlp")
    space = {
        "lr": {"loguniform": [1.0e-4, 1.0e-3]},
        "gamma": {"uniform": [0.9, 0.99]},
        "rnn_hidden_dim": {"choice": [32, 64]},
        "target_network_update_freq": {"randint": [100, 300]},
        "train_batch_size": {"grid": [16, 32]},
    }
    ps = SweepConfig(**{**vars(cfg), "search_space": space}).param_space()
    assert type(ps["lr"]) is type(tune.loguniform(1e-4, 1e-3))
    assert (ps["lr"].lower, ps["lr"].upper) == (1e-4, 1e-3)
    assert type(ps["gamma"]) is type(tune.uniform(0, 1)) and ps["gamma"].upper == 0.99
    assert ps["rnn_hidden_dim"].categories == [32, 64]
    assert type(ps["target_network_update_freq"]) is type(tune.randint(0, 1))
    assert ps["train_batch_size"] == {"grid_search": [16, 32]}
    assert {name for spec in space.values() for name in spec} == set(SAMPLERS)


def test_eval_domains_follow_the_metric() -> None:
    cfg = load("spread", "qmix_mlp")
    domains = {m: SweepConfig(**{**vars(cfg), "metric": m}).eval_domains() for m in METRICS}
    assert domains == {
        "eval_team_return_mean": ("in_domain",),
        "train_team_return_mean": ("in_domain",),
        "eval_ood1_team_return_mean": ("in_domain", "ood1"),
        "eval_ood2_team_return_mean": ("in_domain", "ood2"),
    }


def test_trial_overrides_need_exactly_the_search_keys() -> None:
    cfg = load("spread", "qmix_mlp")
    with pytest.raises(ValueError, match=r"spread/qmix_mlp\.yaml.*search_space keys"):
        sweep_trial_overrides(cfg, {"lr": 3e-4})
    with pytest.raises(ValueError, match="search_space keys"):
        sweep_trial_overrides(cfg, {"lr": 3e-4, "rnn_hidden_dim": 64, "hiden_dim": 8})


# ---------------------------------------------------------------------------- edited copies
def write_sweep(tmp_path: Path, edit: Any = None, *, env: str = "spread", method: str = "ff_mlp") -> Path:
    """A copy of ``<env>/<method>.yaml`` in ``tmp_path`` with ``edit(data)`` applied."""
    data = yaml.safe_load(sweep_config_path(env, method).read_text())
    if edit is not None:
        edit(data)
    path = tmp_path / f"{method}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def test_fixed_values_reach_the_trial(tmp_path: Path) -> None:
    def edit(d: dict) -> None:
        d["fixed"] = {"gamma": 0.95, "num_envs_per_env_runner": 4, FLICKER_FUSION: {"n_train": None}}

    cfg = load_sweep_config(write_sweep(tmp_path, edit))
    # The method's own flicker_fusion values are kept (build_config replaces the whole mapping).
    assert cfg.fixed[FLICKER_FUSION] == {**METHODS["ff_mlp"][FLICKER_FUSION], "n_train": None}
    sampled = {"lr": 5e-4, "rnn_hidden_dim": 128}
    config = build_config("spread", "ff_mlp", overrides=sweep_trial_overrides(cfg, sampled))
    config.validate()
    assert (config.gamma, config.num_envs_per_env_runner, config.lr, config.rnn_hidden_dim) == (0.95, 4, 5e-4, 128)
    assert config.rnn_input_dim == 32  # not searched: the method's default
    assert config.flicker_fusion_config["enabled"] is True
    assert config.flicker_fusion_config["mode"] == "domain_aware"


def test_location_outside_tune_configs_is_not_checked(tmp_path: Path) -> None:
    cfg = load_sweep_config(write_sweep(tmp_path, lambda d: d.update(method="qmix_mlp")))
    assert cfg.method == "qmix_mlp"  # tmp_path/ff_mlp.yaml: the file name means nothing there


def test_location_under_tune_configs_must_match(tmp_path: Path, monkeypatch) -> None:
    (tmp_path / "spread").mkdir()
    path = write_sweep(tmp_path / "spread", lambda d: d.update(method="qmix_mlp"))
    monkeypatch.setattr(configs, "CONFIG_DIR", tmp_path)
    with pytest.raises(ValueError, match=r"method='qmix_mlp'.*spread/ff_mlp\.yaml") as info:
        load_sweep_config(path)
    assert str(info.value).startswith(str(path))
    monkeypatch.setattr(configs, "CONFIG_DIR", tmp_path / "spread")  # spread/ff_mlp.yaml -> ff_mlp.yaml
    with pytest.raises(ValueError, match="location"):
        load_sweep_config(path)


def _set(*keys: str, value: Any) -> Any:
    def edit(d: dict) -> None:
        for k in keys[:-1]:
            d = d[k]
        d[keys[-1]] = value

    return edit


def _drop(*keys: str) -> Any:
    def edit(d: dict) -> None:
        for k in keys[:-1]:
            d = d[k]
        del d[keys[-1]]

    return edit


BAD = {
    "unknown top-level key": (_set("seed", value=1), "seed"),
    "missing top-level key": (_drop("mode"), "mode"),
    "bad env": (_set("env", value="spreadd"), "env"),
    "bad method": (_set("method", value="qmix_rnn"), "method"),
    "num_samples 0": (_set("num_samples", value=0), "num_samples"),
    "num_samples bool": (_set("num_samples", value=True), "num_samples"),
    "bad metric": (_set("metric", value="eval_return"), "metric"),
    "bad mode": (_set("mode", value="maximize"), "mode"),
    "missing budget key": (_drop("budget", "test_episodes"), "budget"),
    "budget not positive": (_set("budget", "test_interval", value=-5), "budget.test_interval"),
    "bad sampler name": (_set("search_space", "lr", value={"normal": [0.0, 1.0]}), "search_space.lr"),
    "two samplers": (_set("search_space", "lr", value={"choice": [1e-4], "grid": [1e-4]}), "search_space.lr"),
    "empty choice": (_set("search_space", "lr", value={"choice": []}), "search_space.lr"),
    "loguniform lo <= 0": (_set("search_space", "lr", value={"loguniform": [0.0, 1e-3]}), "search_space.lr"),
    "uniform lo >= hi": (_set("search_space", "lr", value={"uniform": [1e-3, 1e-4]}), "search_space.lr"),
    # (1e-4 itself is a number in these files: YAML 1.2 floats, rllib_ff.configs.YAMLLoader)
    "uniform string bound": (_set("search_space", "lr", value={"uniform": ["tiny", 1e-3]}), "search_space.lr"),
    "randint float": (
        _set("search_space", "rnn_hidden_dim", value={"randint": [32, 64.5]}),
        "search_space.rnn_hidden_dim",
    ),
    "search key not a field": (_set("search_space", "hiden_dim", value={"choice": [64]}), "search_space.hiden_dim"),
    "search key set by the method": (_set("search_space", "backbone", value={"choice": ["mlp"]}), "backbone"),
    "search key also fixed": (_set("fixed", "lr", value=1e-4), "lr"),
    "fixed key not a field": (_set("fixed", "learning_rate", value=1e-4), "fixed.learning_rate"),
    "fixed flicker_fusion not a mapping": (_set("fixed", FLICKER_FUSION, value=True), "fixed.flicker_fusion"),
    "fixed flicker_fusion sets mode": (
        _set("fixed", FLICKER_FUSION, value={"mode": "uniform"}),
        "fixed.flicker_fusion",
    ),
}


@pytest.mark.parametrize("edit, field", list(BAD.values()), ids=list(BAD))
def test_bad_file_names_file_and_field(tmp_path: Path, edit: Any, field: str) -> None:
    path = write_sweep(tmp_path, edit)
    with pytest.raises(ValueError, match="^" + re.escape(str(path))) as info:
        load_sweep_config(path)
    assert field in str(info.value), str(info.value)


@pytest.mark.parametrize(
    "field, value, allowed",
    [("env", "spreadd", mpev2.ENVS), ("method", "qmix_rnn", METHODS), ("metric", "eval", METRICS)],
)
def test_bad_name_lists_the_allowed(tmp_path: Path, field: str, value: str, allowed: Any) -> None:
    path = write_sweep(tmp_path, _set(field, value=value))
    with pytest.raises(ValueError, match=f"{field}='{value}'") as info:
        load_sweep_config(path)
    assert all(a in str(info.value) for a in allowed)


def test_fixed_flicker_fusion_only_for_ff_methods(tmp_path: Path) -> None:
    path = write_sweep(tmp_path, _set("fixed", FLICKER_FUSION, value={"n_train": None}), method="qmix_mlp")
    with pytest.raises(ValueError, match=r"fixed\.flicker_fusion.*no FlickerFusion"):
        load_sweep_config(path)


def test_budget_keys_are_the_defaults_keys() -> None:
    assert set(load("spread", "qmix_mlp").budget) == set(BUDGET_KEYS)


def test_exponent_floats_in_a_file_are_numbers(tmp_path: Path) -> None:
    """``lr: {uniform: [1e-4, 1e-3]}``: PyYAML alone reads ``1e-4`` as a string; our loader as a float."""
    path = write_sweep(tmp_path, _set("search_space", "lr", value={"uniform": [1e-4, 1e-3]}))
    assert "1.0e-04" in path.read_text() or "0.0001" in path.read_text()
    path.write_text(path.read_text().replace("0.0001", "1e-4").replace("1.0e-04", "1e-4"))
    assert "1e-4" in path.read_text()
    cfg = load_sweep_config(path)
    assert cfg.search_space["lr"] == {"uniform": [1e-4, 1e-3]}


# ---------------------------------------------------------------------------- --smoke


def test_smoke_trials_update_before_their_first_report() -> None:
    """Every shipped config's ``--smoke`` trials report only after a gradient update (computed from
    the config: t_max, batch, parallel envs), and a batch the tiny budget cannot fill raises it."""
    from dataclasses import replace

    from rllib_ff.sweep import SMOKE_BUDGET, first_update_env_steps, smoke_config

    for env, method in PAIRS:
        smoke = smoke_config(load(env, method))
        first = first_update_env_steps(smoke)
        assert first <= smoke.budget["test_interval"] < smoke.budget["total_env_steps"], (env, method, first)
    big_batch = replace(load("spread", "qmix_mlp"), search_space={"train_batch_size": {"grid": [2, 16]}})
    smoke = smoke_config(big_batch)  # 16 episodes of 100 steps (8 iterations of 2 parallel envs)
    assert first_update_env_steps(smoke) == 1600 > SMOKE_BUDGET["test_interval"]
    assert smoke.budget == {**SMOKE_BUDGET, "test_interval": 1600, "total_env_steps": 3200}
