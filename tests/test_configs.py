"""The per-env defaults (``tune_configs/defaults/<env>.yaml``) and ``rllib_ff.configs``.

Every file loads, covers exactly ``mpev2.ENVS``, uses only QMIXConfig fields, keeps ``common``
at QMIXConfig's code defaults (except the per-env ``num_envs_per_env_runner``), holds the reference
configs' per-(env, method) values (:data:`REFERENCE`), documents every key with a comment, and
builds a config that validates for every method. Bad input (unknown method, unknown key) is a
ValueError that names the file and the field.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import itertools
from pathlib import Path

import mpev2
import pytest
import yaml
from conftest import uncommented_keys

import rllib_ff.configs as configs
from rllib_ff.configs import (
    BUDGET_KEYS,
    DEFAULTS_DIR,
    FLICKER_FUSION,
    METHOD_SECTIONS,
    METHODS,
    SECTIONS,
    defaults_section,
    load_defaults,
)
from rllib_ff.experiment import RUNNER_KEYS, build_config
from rllib_ff.qmix.qmix import QMIXConfig

#: Keys of `common` that may differ per env from QMIXConfig's code defaults.
PER_ENV_KEYS = {"num_envs_per_env_runner"}
MODEL_SECTIONS = ("common", "mlp", "attention", *METHOD_SECTIONS)
#: The keys every method section sets.
METHOD_KEYS = {"epsilon", "lr", "rnn_input_dim", "rnn_hidden_dim"}
#: The reference configs' table: env -> (parallel envs, method -> (eps finish, anneal steps, lr,
#: rnn_input_dim, rnn_hidden_dim)). refil: the reference's <env>/refil.yaml (its default.yaml where
#: unset: lr 3e-4, rnn_input_dim 64); ff_refil (no reference config): refil's row with ff_attention's
#: exploration.
REFERENCE = {
    "spread": (
        8,
        {
            "qmix_mlp": (0.05, 500_000, 0.0003, 32, 64),
            "ff_mlp": (0.05, 500_000, 0.0003, 32, 64),
            "qmix_attention": (0.05, 500_000, 0.0003, 64, 64),
            "ff_attention": (0.05, 5_000_000, 0.0003, 64, 64),
            "refil": (0.05, 500_000, 0.0003, 64, 64),
            "ff_refil": (0.05, 5_000_000, 0.0003, 64, 64),
        },
    ),
    "tag": (
        32,
        {
            "qmix_mlp": (0.3, 4_000_000, 0.0005, 128, 128),
            "ff_mlp": (0.3, 4_000_000, 0.0005, 128, 128),
            "qmix_attention": (0.3, 4_000_000, 0.0005, 128, 128),
            "ff_attention": (0.3, 4_000_000, 0.0005, 128, 128),
            "refil": (0.3, 4_000_000, 0.0005, 64, 128),
            "ff_refil": (0.3, 4_000_000, 0.0005, 64, 128),
        },
    ),
    "adversary": (
        8,
        {
            "qmix_mlp": (0.05, 1_000_000, 0.0005, 128, 128),
            "ff_mlp": (0.05, 1_000_000, 0.0005, 128, 128),
            "qmix_attention": (0.05, 1_000_000, 0.0005, 128, 128),
            "ff_attention": (0.05, 1_000_000, 0.0005, 128, 128),
            "refil": (0.05, 1_000_000, 0.0003, 64, 128),
            "ff_refil": (0.05, 1_000_000, 0.0003, 64, 128),
        },
    ),
    "guard": (
        8,
        {
            "qmix_mlp": (0.05, 500_000, 0.0003, 64, 256),
            "ff_mlp": (0.05, 500_000, 0.0003, 64, 256),
            "qmix_attention": (0.05, 500_000, 0.0003, 32, 64),
            "ff_attention": (0.05, 5_000_000, 0.0003, 32, 64),
            "refil": (0.05, 500_000, 0.0003, 64, 64),
            "ff_refil": (0.05, 5_000_000, 0.0003, 64, 64),
        },
    ),
    "repel": (
        8,
        {
            "qmix_mlp": (0.05, 500_000, 0.0003, 128, 128),
            "ff_mlp": (0.05, 500_000, 0.0003, 128, 128),
            "qmix_attention": (0.05, 500_000, 0.0003, 128, 512),
            "ff_attention": (0.05, 5_000_000, 0.0003, 128, 512),
            "refil": (0.05, 500_000, 0.0003, 64, 64),
            "ff_refil": (0.05, 5_000_000, 0.0003, 64, 64),
        },
    ),
    "hunt": (
        8,
        {
            "qmix_mlp": (0.05, 1_000_000, 0.0005, 128, 128),
            "ff_mlp": (0.05, 500_000, 0.0003, 256, 256),
            "qmix_attention": (0.05, 1_000_000, 0.0005, 128, 128),
            "ff_attention": (0.05, 5_000_000, 0.0003, 64, 256),
            "refil": (0.05, 500_000, 0.0003, 64, 128),
            "ff_refil": (0.05, 5_000_000, 0.0003, 64, 128),
        },
    ),
}


# The mpev2 env ids, registered again after an earlier ray.shutdown() (see conftest.py).
pytestmark = pytest.mark.usefixtures("mpev2_env_ids")


def yaml_files() -> dict[str, Path]:
    return {p.stem: p for p in sorted(DEFAULTS_DIR.glob("*.yaml"))}


def config_fields() -> set[str]:
    """QMIXConfig's data fields: instance attributes (not methods or properties)."""
    return {k for k in vars(QMIXConfig()) if not k.startswith("_")}


def test_files_equal_envs() -> None:
    assert set(yaml_files()) == set(mpev2.ENVS)
    assert not list(DEFAULTS_DIR.glob("*.yml")), "use the .yaml suffix"


@pytest.mark.parametrize("env", mpev2.ENVS)
def test_defaults_load_and_use_config_fields(env: str) -> None:
    d = load_defaults(env)
    assert tuple(d) == SECTIONS
    assert set(d["budget"]) == set(BUDGET_KEYS)
    assert all(isinstance(v, int) and v > 0 for v in d["budget"].values()), d["budget"]
    fields = config_fields()
    for section in MODEL_SECTIONS:
        unknown = set(d[section]) - fields
        assert not unknown, f"{env}.yaml {section}: {sorted(unknown)} are not QMIXConfig fields"
    # Both backbones set the same keys, every method section the same ones (so switching method
    # never keeps a stale value); a key is set at one level only.
    assert set(d["mlp"]) == set(d["attention"])
    assert all(set(d[m]) == METHOD_KEYS for m in METHOD_SECTIONS), {m: sorted(d[m]) for m in METHOD_SECTIONS}
    levels = [set(d["common"]), set(d["mlp"]), METHOD_KEYS]
    assert all(not a & b for i, a in enumerate(levels) for b in levels[i + 1 :]), "a key is set at one level"


@pytest.mark.parametrize("env", mpev2.ENVS)
def test_method_sections_hold_the_reference_table(env: str) -> None:
    d = load_defaults(env)
    n_envs, rows = REFERENCE[env]
    assert d["common"]["num_envs_per_env_runner"] == n_envs
    assert set(rows) == set(METHOD_SECTIONS)
    for method, (eps_finish, anneal, lr, rnn_input_dim, rnn_hidden_dim) in rows.items():
        row = d[method]
        assert row["epsilon"] == [[0, 1.0], [anneal, eps_finish]], (env, method)
        assert (row["lr"], row["rnn_input_dim"], row["rnn_hidden_dim"]) == (lr, rnn_input_dim, rnn_hidden_dim)
    # The *_noda methods use their FlickerFusion method's row.
    for method in METHODS:
        cfg = configs.training_overrides(env, method)
        assert {k: cfg[k] for k in METHOD_KEYS} == d[defaults_section(method)], method
    assert defaults_section("ff_mlp_noda") == "ff_mlp" and defaults_section("qmix_mlp") == "qmix_mlp"


#: The reference configs' attention widths, the same for every env (``<env>/qmix_atten.yaml``,
#: ``refil.yaml``, ``qmix_atten_dropout.yaml``: attn_embed_dim 128, attn_n_heads 4, mixer flex_qmix with
#: mixing_embed_dim 32, hypernet_embed 128, softmax_mixing_weights True); and its QMIX-MLP mixer
#: (``qmix.yaml``: qmix, abs weights).
REFERENCE_ATTENTION = {"attn_embed_dim": 128, "n_heads": 4, "mixing_embed_dim": 32, "hypernet_embed_dim": 128}
REFERENCE_MIXERS = {"mlp": ("qmix", "abs"), "attention": ("flex_qmix", "softmax")}


@pytest.mark.parametrize("env", mpev2.ENVS)
def test_attention_widths_and_mixers_are_the_reference(env: str) -> None:
    d = load_defaults(env)
    assert {k: d["common"][k] for k in REFERENCE_ATTENTION} == REFERENCE_ATTENTION
    for backbone, (mixer, activation) in REFERENCE_MIXERS.items():
        assert (d[backbone]["mixer"], d[backbone]["hypernet_activation"]) == (mixer, activation), backbone
    for method in METHODS:
        cfg = build_config(env, method)
        want = REFERENCE_MIXERS[METHODS[method]["backbone"]]
        assert (cfg.resolved_mixer, cfg.resolved_hypernet_activation) == want, method


@pytest.mark.parametrize("env", mpev2.ENVS)
def test_common_equals_code_defaults(env: str) -> None:
    reference = QMIXConfig()
    common = load_defaults(env)["common"]
    assert PER_ENV_KEYS <= set(common), "the per-env keys are set explicitly"
    for key, value in common.items():
        if key in PER_ENV_KEYS:
            continue
        default = getattr(reference, key)
        if key == "replay_buffer_config":
            assert dict(value) == dict(default), key
        else:
            assert value == default and type(value) is type(default), (
                f"{env}.yaml common.{key}={value!r} != {default!r}"
            )


@pytest.mark.parametrize("env, method", list(itertools.product(mpev2.ENVS, METHODS)))
def test_build_config_validates(env: str, method: str) -> None:
    cfg = build_config(env, method)
    cfg.validate()
    d = load_defaults(env)
    expected = {**d["common"], **d[METHODS[method]["backbone"]], **d[defaults_section(method)], **METHODS[method]}
    ff = expected.pop(FLICKER_FUSION, None)
    for key, value in expected.items():
        assert getattr(cfg, key) == value, key
    assert cfg.flicker_fusion_config["enabled"] is bool(ff)
    if ff:
        assert {k: cfg.flicker_fusion_config[k] for k in ff} == ff
    assert cfg.env == f"mpev2/{env}"
    assert cfg.evaluation_duration == d["budget"]["test_episodes"]
    assert set(RUNNER_KEYS) <= set(d["common"])


# ---------------------------------------------------------------------------- comments
@pytest.mark.parametrize("env", mpev2.ENVS)
def test_every_key_line_has_a_comment(env: str) -> None:
    """Every key with a value carries a non-empty ``# comment`` (section headers excepted)."""
    text = yaml_files()[env].read_text()
    problems, n_lines = uncommented_keys(text, f"{env}.yaml", headers=SECTIONS, header_comments=False)
    assert not problems, "\n".join(problems)
    data = yaml.safe_load(text)
    n_keys = len(data) + sum(len(v) for v in data.values())
    assert n_lines == n_keys, "every key is on its own line"


# ---------------------------------------------------------------------------- bad input
def test_unknown_method() -> None:
    for call in (lambda: configs.training_overrides("spread", "qmix_rnn"), lambda: build_config("spread", "qmix_rnn")):
        with pytest.raises(ValueError, match=r"Unknown method 'qmix_rnn'") as info:
            call()
        assert all(m in str(info.value) for m in METHODS)


def test_unknown_env() -> None:
    with pytest.raises(ValueError, match=r"Unknown env 'nope'"):
        load_defaults("nope")


def write_defaults(tmp_path: Path, monkeypatch, env: str = "spread", **edits: dict) -> Path:
    """A copy of ``<env>.yaml`` in ``tmp_path`` with ``edits[section]`` merged in; DEFAULTS_DIR -> it."""
    data = yaml.safe_load(yaml_files()[env].read_text())
    for section, values in edits.items():
        data.setdefault(section, {}).update(values)
    path = tmp_path / f"{env}.yaml"
    path.write_text(yaml.safe_dump(data))
    monkeypatch.setattr(configs, "DEFAULTS_DIR", tmp_path)
    return path


@pytest.mark.parametrize(
    "edits, field",
    [
        ({"common": {"hiden_dim": 8}}, "common.hiden_dim"),
        ({"ff_mlp": {"hidden_dim": 8}}, "ff_mlp.hidden_dim"),
        ({"mlp": {"learning_rate": 0.1}}, "mlp.learning_rate"),
        ({"attention": {"n_head": 2}}, "attention.n_head"),
        ({"budget": {"total_steps": 10}}, "total_steps"),
        ({"extra": {"lr": 0.1}}, "extra"),
    ],
)
def test_unknown_key_names_file_and_field(tmp_path: Path, monkeypatch, edits: dict, field: str) -> None:
    path = write_defaults(tmp_path, monkeypatch, **edits)
    for call in (lambda: load_defaults("spread"), lambda: build_config("spread", "qmix_mlp")):
        with pytest.raises(ValueError) as info:
            call()
        assert str(path) in str(info.value) and field in str(info.value), str(info.value)


def test_patched_defaults_dir_is_used(tmp_path: Path, monkeypatch) -> None:
    write_defaults(tmp_path, monkeypatch, qmix_mlp={"rnn_hidden_dim": 24})
    assert build_config("spread", "qmix_mlp").rnn_hidden_dim == 24
    assert build_config("spread", "ff_mlp").rnn_hidden_dim == 64


@pytest.mark.parametrize("key", ["episodes_per_sample", "validate", "evaluation_duration"])
def test_key_build_config_cannot_apply_names_file_and_field(tmp_path: Path, monkeypatch, key: str) -> None:
    path = write_defaults(tmp_path, monkeypatch, common={key: 3})
    with pytest.raises(ValueError) as info:
        build_config("spread", "qmix_mlp")
    assert str(path) in str(info.value) and f"common.{key}" in str(info.value), str(info.value)
