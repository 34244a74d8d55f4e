"""Per-env QMIX defaults, per-(env, method) sweep configs and the method registry.

Defaults, ``tune_configs/defaults/<env>.yaml``: ``budget`` (``total_env_steps``,
``test_interval``, ``test_episodes``), ``common`` (QMIXConfig attributes for both backbones),
``mlp`` / ``attention`` (per-backbone values) and one section per method of
:data:`METHOD_SECTIONS` (``qmix_mlp``, ``ff_mlp``, ``qmix_attention``, ``ff_attention``, ``refil``,
``ff_refil``) with the
per-(env, method) values of the reference configs (``epsilon``, ``lr``, ``rnn_input_dim``,
``rnn_hidden_dim``; ``refil`` / ``ff_refil``: those of ``qmix_attention`` / ``ff_attention``, whose
network they train); a ``*_noda`` method uses its FlickerFusion method's section
(:func:`defaults_section`). A method's values are ``{**common, **<backbone>, **<method section>}``.
``METHODS`` is the one registry of method names: method -> QMIXConfig overrides.

Sweeps, ``tune_configs/<env>/<method>.yaml`` (:func:`load_sweep_config`), exactly the keys
:data:`SWEEP_KEYS`:

- ``env`` (one of ``mpev2.ENVS``) and ``method`` (one of ``METHODS``): must match the file's
  location when it lies under ``tune_configs/``;
- ``num_samples``: a positive int (Tune's ``num_samples``: trials drawn, or repeats of a grid);
- ``metric`` (one of :data:`METRICS`, the first is the default) and ``mode`` (:data:`METRIC_MODES`);
- ``budget``: exactly :data:`BUDGET_KEYS`, positive ints;
- ``search_space``: QMIXConfig ``training()`` / env-runner key -> exactly one sampler
  ``{name: args}`` with ``name`` in :data:`SAMPLERS`: ``choice`` / ``grid`` ``[v, ...]``,
  ``uniform`` ``[lo, hi]``, ``loguniform`` ``[lo, hi]`` (0 < lo), ``randint`` ``[lo, hi]`` (ints,
  ``hi`` exclusive as in ``tune.randint``); lo < hi;
- ``fixed``: values held fixed on top of the defaults (same keys as ``search_space``, never both;
  ``flicker_fusion``: a mapping of ``QMIXConfig.flicker_fusion()`` arguments, FlickerFusion
  methods only, without the ``enabled`` / ``mode`` the method sets).

A trial's ``build_config(env, method, overrides=...)`` overrides are
:func:`sweep_trial_overrides` = ``{**fixed, **sampled}``.
"""

from __future__ import annotations

import difflib
import inspect
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

import mpev2
import yaml

from rllib_ff.metrics import EVAL_RETURN, TRAIN_RETURN, eval_return

CONFIG_DIR = Path(__file__).resolve().parents[1] / "tune_configs"
DEFAULTS_DIR = CONFIG_DIR / "defaults"
#: The per-method sections of a defaults file (the ``*_noda`` methods use their FF method's).
METHOD_SECTIONS = ("qmix_mlp", "ff_mlp", "qmix_attention", "ff_attention", "refil", "ff_refil")
SECTIONS = ("budget", "common", "mlp", "attention", *METHOD_SECTIONS)
BUDGET_KEYS = ("total_env_steps", "test_interval", "test_episodes")
#: Keys that go to ``.env_runners()`` rather than ``.training()``.
RUNNER_KEYS = ("num_envs_per_env_runner",)

#: Key of a method's ``QMIXConfig.flicker_fusion()`` arguments.
FLICKER_FUSION = "flicker_fusion"

#: Key of REFIL's weight of the imagined loss (``QMIXConfig.refil_lambda``; None: REFIL off).
REFIL_KEY = "refil_lambda"
#: Its value for the ``refil`` methods.
REFIL_LAMBDA = 0.5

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
        # REFIL (Iqbal et al. 2021): QMIX-Attention plus the imagined objective, lambda 0.5 (the paper's
        # and the reference configs' value); ff_refil puts FlickerFusion on top (it is a plug-in).
        "refil": MappingProxyType({"backbone": "attention", REFIL_KEY: REFIL_LAMBDA}),
        "ff_refil": MappingProxyType(
            {
                "backbone": "attention",
                REFIL_KEY: REFIL_LAMBDA,
                FLICKER_FUSION: {"enabled": True, "mode": "domain_aware"},
            }
        ),
    }
)

#: How each method is named in figures and legends (the one table of display names).
DISPLAY_NAMES: Mapping[str, str] = MappingProxyType(
    {
        "qmix_mlp": "QMIX-MLP",
        "qmix_attention": "QMIX-Attention",
        "ff_mlp": "FF-MLP",
        "ff_attention": "FF-Attention",
        "ff_mlp_noda": "FF-MLP (no DA)",
        "ff_attention_noda": "FF-Attention (no DA)",
        "refil": "REFIL",
        "ff_refil": "FF-REFIL",
    }
)


#: A report's name for a method without FlickerFusion evaluated through FlickerFusion's
#: domain-aware view (the evaluation-time-dropout-only row): the method's name + this.
FF_EVAL_SUFFIX = "+ff_eval"


def display_name(method: str) -> str:
    """``method``'s name in figures (:data:`DISPLAY_NAMES`, ``"QMIX-MLP + FF eval"`` for
    ``"qmix_mlp+ff_eval"``; a name not in it is shown as it is)."""
    if method.endswith(FF_EVAL_SUFFIX):
        return display_name(method[: -len(FF_EVAL_SUFFIX)]) + " + FF eval"
    return DISPLAY_NAMES.get(method, method)


def has_flicker_fusion(method: str) -> bool:
    """Whether ``method`` (:data:`METHODS`) trains with FlickerFusion."""
    return bool((check_method(method).get(FLICKER_FUSION) or {}).get("enabled"))


def check_method(method: str) -> Mapping[str, Any]:
    if method not in METHODS:
        raise ValueError(f"Unknown method {method!r}; allowed: {list(METHODS)}")
    return METHODS[method]


def defaults_section(method: str) -> str:
    """The defaults-file section holding ``method``'s per-method values (``*_noda``: its FF method's)."""
    check_method(method)
    return method.removesuffix("_noda")


class YAMLLoader(yaml.SafeLoader):
    """PyYAML's safe loader with YAML 1.2 numbers and booleans: ``1e-3`` and ``5E4`` are floats
    (PyYAML alone reads them as strings), and only ``true`` / ``false`` are booleans (``no``,
    ``yes``, ``on``, ``off`` stay strings, so ``double_q=no`` is refused rather than read as False)."""

    yaml_implicit_resolvers = {
        first: [(tag, regexp) for tag, regexp in resolvers if tag != "tag:yaml.org,2002:bool"]
        for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
    }


YAMLLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:\d+\.?\d*|\.\d+)[eE][-+]?\d+$"),
    list("-+0123456789."),
)
YAMLLoader.add_implicit_resolver(
    "tag:yaml.org,2002:bool", re.compile(r"^(?:true|True|TRUE|false|False|FALSE)$"), list("tTfF")
)


def parse_set_items(items: Sequence[str]) -> dict[str, Any]:
    """``["lr=1e-3", "epsilon=[[0, 1.0], [1000, 0.05]]"]`` -> ``{"lr": 0.001, "epsilon": [...]}``.

    Each value is YAML (with :class:`YAMLLoader`'s numbers); ``ValueError`` naming the item when
    it is not ``key=value`` or its value is not YAML.
    """
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"--set expects key=value, got {item!r}")
        try:
            out[key] = yaml.load(value, Loader=YAMLLoader)
        except yaml.YAMLError as e:
            raise ValueError(f"--set {key}: the value {value!r} is not valid YAML ({e})") from e
    return out


def load_yaml(path: Path) -> dict[str, Any]:
    with open(path) as f:
        data = yaml.load(f, Loader=YAMLLoader)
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
    budget = check_budget(str(path), data.get("budget"))
    allowed = settable_keys()
    for section in SECTIONS[1:]:
        for key in data.get(section) or {}:
            if key not in allowed:
                raise ValueError(f"{path}: {section}.{key} is not a QMIXConfig training/env-runner field")
    return {"budget": budget, **{s: dict(data.get(s) or {}) for s in SECTIONS[1:]}}


def training_overrides(env: str, method: str) -> dict[str, Any]:
    """QMIXConfig ``training()`` / env-runner values for ``env`` and ``method``."""
    method_cfg = dict(check_method(method))
    d = load_defaults(env)
    return {**d["common"], **d[method_cfg["backbone"]], **d[defaults_section(method)], **method_cfg}


#: Keys a run takes elsewhere than from its overrides, and where (named when one is given as an override).
SET_ELSEWHERE: Mapping[str, str] = MappingProxyType(
    {
        "seed": "the run's seed (scripts: --seed)",
        "num_env_runners": "the run's num_env_runners (scripts: --num-env-runners)",
        "evaluation_duration": "the env's budget.test_episodes (tune_configs/defaults/<env>.yaml)",
    }
)


def check_overrides(method: str, overrides: Mapping[str, Any] | None) -> dict[str, Any]:
    """``overrides`` of ``build_config(env, method, overrides=...)`` (``--set``, sweep and plan
    values) as a dict, checked before any of them is applied: ``ValueError`` naming the key and the
    allowed keys for a key that is neither a :func:`settable_keys` field nor ``flicker_fusion``;
    for a ``flicker_fusion`` that is not a mapping of ``QMIXConfig.flicker_fusion()`` arguments; and
    for one on a method without FlickerFusion that sets anything but ``enabled`` (it would be
    ignored; ``enabled`` itself is checked against the method by ``build_config``)."""
    check_method(method)
    overrides = dict(overrides or {})
    allowed = sorted(settable_keys() | {FLICKER_FUSION})
    for key in overrides:
        if key not in allowed:
            where = f"; {key} is set by {SET_ELSEWHERE[key]}" if key in SET_ELSEWHERE else ""
            close = difflib.get_close_matches(str(key), allowed, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close and not where else ""
            raise ValueError(
                f"override {key!r} is not a QMIXConfig training()/env-runner field{hint}{where}; allowed: {allowed}"
            )
    ff = overrides.get(FLICKER_FUSION)
    if ff is None:
        return overrides
    ff_keys = list(_ff_keys())
    if not isinstance(ff, Mapping):
        raise ValueError(
            f"override {FLICKER_FUSION} must be a mapping of flicker_fusion() arguments, got {ff!r}; "
            f"allowed keys: {ff_keys}"
        )
    unknown = sorted(set(ff) - set(ff_keys), key=str)
    if unknown:
        raise ValueError(f"override {FLICKER_FUSION}: unknown key(s) {unknown}; allowed: {ff_keys}")
    ignored = sorted(set(ff) - {"enabled"})
    if FLICKER_FUSION not in METHODS[method] and ignored:
        ff_methods = [m for m, v in METHODS.items() if FLICKER_FUSION in v]
        raise ValueError(
            f"override {FLICKER_FUSION} sets {ignored}, but method {method!r} has no FlickerFusion, which would "
            f"ignore them; a {FLICKER_FUSION} override is allowed only for {ff_methods}"
        )
    return overrides


# ---------------------------------------------------------------------------- sweep configs
#: Top-level keys of a sweep config (all required).
SWEEP_KEYS = ("env", "method", "num_samples", "metric", "mode", "budget", "search_space", "fixed")
#: Sampler names of ``search_space`` values (``grid``: ``tune.grid_search``).
SAMPLERS = ("choice", "grid", "uniform", "loguniform", "randint")
#: Tuning metrics a trial reports; the first (greedy in-domain team return) is the default.
METRICS = (EVAL_RETURN, TRAIN_RETURN, eval_return("ood1"), eval_return("ood2"))
#: Directions a sweep can optimise its metric in (its ``mode``).
METRIC_MODES = ("max", "min")
#: Domains each metric needs evaluated (in-domain always: it is the default metric's).
METRIC_DOMAINS: Mapping[str, tuple[str, ...]] = MappingProxyType(
    {
        EVAL_RETURN: ("in_domain",),
        TRAIN_RETURN: ("in_domain",),
        eval_return("ood1"): ("in_domain", "ood1"),
        eval_return("ood2"): ("in_domain", "ood2"),
    }
)


@dataclass(frozen=True)
class SweepConfig:
    """A validated ``tune_configs/<env>/<method>.yaml`` (see the module docstring)."""

    path: Path
    env: str
    method: str
    num_samples: int
    metric: str
    mode: str
    budget: dict[str, int]
    search_space: dict[str, dict[str, list]]
    fixed: dict[str, Any]

    def param_space(self) -> dict[str, Any]:
        """Tune ``param_space``: search key -> ``tune.choice`` / ``grid_search`` / ... domain."""
        from ray import tune

        make = {
            "choice": lambda a: tune.choice(list(a)),
            "grid": lambda a: tune.grid_search(list(a)),
            "uniform": lambda a: tune.uniform(*a),
            "loguniform": lambda a: tune.loguniform(*a),
            "randint": lambda a: tune.randint(*a),
        }
        return {key: make[name](args) for key, spec in self.search_space.items() for name, args in spec.items()}

    def eval_domains(self) -> tuple[str, ...]:
        """Domains a trial evaluates on to report ``metric`` (``"in_domain"`` first)."""
        return METRIC_DOMAINS[self.metric]


def sweep_config_path(env: str, method: str) -> Path:
    """``tune_configs/<env>/<method>.yaml`` (checks ``env`` and ``method``)."""
    mpev2.domains.check_env(env)
    check_method(method)
    return CONFIG_DIR / env / f"{method}.yaml"


def _is_real(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def is_int(x: Any) -> bool:
    """A real ``int`` (YAML's ``true`` is a bool, not a count)."""
    return isinstance(x, int) and not isinstance(x, bool)


def check_budget(source: str, budget: Any) -> dict[str, int]:
    """A ``budget`` section (defaults, sweep configs, benchmark plans): exactly :data:`BUDGET_KEYS`,
    positive ints; ``ValueError`` naming ``source``, the field and the allowed keys otherwise."""
    if not isinstance(budget, Mapping):
        raise ValueError(f"{source}: budget: must be a mapping, got {budget!r}; allowed keys: {list(BUDGET_KEYS)}")
    unknown = sorted(set(budget) - set(BUDGET_KEYS))
    if unknown:
        raise ValueError(f"{source}: budget: unknown key(s) {unknown}; allowed: {list(BUDGET_KEYS)}")
    for key in BUDGET_KEYS:
        if key not in budget:
            raise ValueError(f"{source}: budget.{key}: is missing (a positive int); allowed: {list(BUDGET_KEYS)}")
        if not is_int(budget[key]) or budget[key] <= 0:
            raise ValueError(f"{source}: budget.{key}: must be a positive int, got {budget[key]!r}")
    return {k: budget[k] for k in BUDGET_KEYS}


def _check_sampler(where: str, spec: Any) -> None:
    """Raise a ValueError (``where`` first) unless ``spec`` is ``{sampler: valid args}``."""
    if not isinstance(spec, Mapping) or len(spec) != 1 or next(iter(spec)) not in SAMPLERS:
        raise ValueError(
            f"{where} must be exactly one sampler {{name: args}} with name in {list(SAMPLERS)}, got {spec!r}"
        )
    ((name, args),) = spec.items()
    if name in ("choice", "grid"):
        if not isinstance(args, list) or not args:
            raise ValueError(f"{where}.{name} needs a non-empty list of values, got {args!r}")
        if any(a == b for i, a in enumerate(args) for b in args[i + 1 :]):
            raise ValueError(f"{where}.{name} has repeated values: {args!r}")
        return
    ok_type = is_int if name == "randint" else _is_real
    kind = "ints" if name == "randint" else "numbers (write 1.0e-4: YAML reads 1e-4 as a string)"
    if not isinstance(args, list) or len(args) != 2 or not all(map(ok_type, args)):
        raise ValueError(f"{where}.{name} needs [lo, hi] with lo, hi {kind}, got {args!r}")
    lo, hi = args
    if name == "loguniform" and lo <= 0:
        raise ValueError(f"{where}.loguniform needs 0 < lo < hi, got {args!r}")
    if not lo < hi:
        raise ValueError(f"{where}.{name} needs lo < hi, got {args!r}")


def _ff_keys() -> tuple[str, ...]:
    from rllib_ff.qmix.qmix import QMIXConfig

    return tuple(k for k in inspect.signature(QMIXConfig.flicker_fusion).parameters if k != "self")


def _check_fixed_ff(path: Path, method: str, value: Any) -> dict[str, Any]:
    """``fixed.flicker_fusion`` completed with the method's own ``flicker_fusion`` values."""
    method_ff = METHODS[method].get(FLICKER_FUSION)
    where = f"{path}: fixed.{FLICKER_FUSION}"
    if method_ff is None:
        ff_methods = [m for m, v in METHODS.items() if FLICKER_FUSION in v]
        raise ValueError(f"{where}: method {method!r} has no FlickerFusion; allowed only for {ff_methods}")
    if not isinstance(value, Mapping):
        raise ValueError(f"{where} must be a mapping of QMIXConfig.flicker_fusion() arguments, got {value!r}")
    allowed = [k for k in _ff_keys() if k not in method_ff]
    bad = sorted(set(value) - set(allowed))
    if bad:
        raise ValueError(f"{where}: key(s) {bad} not allowed (the method sets {sorted(method_ff)}); allowed: {allowed}")
    # build_config replaces the method's flicker_fusion mapping with an override: keep its values.
    return {**method_ff, **value}


def load_sweep_config(path: str | Path) -> SweepConfig:
    """The validated sweep config at ``path`` (schema: the module docstring).

    Every problem is a ValueError whose message starts with ``path`` and names the field.
    """
    path = Path(path)
    data = load_yaml(path)
    unknown = [k for k in data if k not in SWEEP_KEYS]
    if unknown:
        raise ValueError(f"{path}: unknown key(s) {unknown}; allowed: {list(SWEEP_KEYS)}")
    missing = [k for k in SWEEP_KEYS if k not in data]
    if missing:
        raise ValueError(f"{path}: missing key(s) {missing}; required: {list(SWEEP_KEYS)}")

    def one_of(field: str, allowed: tuple[str, ...] | Mapping[str, Any]) -> str:
        value = data[field]
        if not isinstance(value, str) or value not in allowed:
            raise ValueError(f"{path}: {field}={value!r} is not allowed; allowed: {list(allowed)}")
        return value

    env = one_of("env", mpev2.ENVS)
    method = one_of("method", METHODS)
    try:
        rel = path.resolve().relative_to(CONFIG_DIR.resolve())
    except ValueError:
        rel = None  # outside tune_configs/: the location says nothing
    if rel is not None and rel.parts != (env, f"{method}.yaml"):
        raise ValueError(
            f"{path}: env={env!r} / method={method!r} disagree with the file's location "
            f"tune_configs/{rel.as_posix()}; expected tune_configs/{env}/{method}.yaml"
        )
    num_samples = data["num_samples"]
    if not is_int(num_samples) or num_samples <= 0:
        raise ValueError(f"{path}: num_samples must be a positive int, got {num_samples!r}")
    metric = one_of("metric", METRICS)
    mode = one_of("mode", METRIC_MODES)

    budget = check_budget(str(path), data["budget"])

    search_space, fixed = data["search_space"], data["fixed"]
    for field, value in (("search_space", search_space), ("fixed", fixed)):
        if not isinstance(value, Mapping):
            raise ValueError(f"{path}: {field} must be a mapping, got {value!r}")
    if not search_space:
        raise ValueError(f"{path}: search_space is empty; give at least one key -> sampler")
    allowed = settable_keys()
    method_keys = set(METHODS[method])
    for field, keys in (("search_space", list(search_space)), ("fixed", [k for k in fixed if k != FLICKER_FUSION])):
        for key in keys:
            if key not in allowed:
                raise ValueError(
                    f"{path}: {field}.{key} is not a QMIXConfig training/env-runner field; "
                    f"allowed: {sorted(allowed - method_keys)}"
                )
            if key in method_keys:
                raise ValueError(f"{path}: {field}.{key} is set by method {method!r} ({dict(METHODS[method])})")
    if FLICKER_FUSION in search_space:
        raise ValueError(f"{path}: search_space.{FLICKER_FUSION} cannot be sampled; put it in fixed")
    both = sorted(set(search_space) & set(fixed))
    if both:
        raise ValueError(f"{path}: search_space and fixed both set {both}; a key is either sampled or fixed")
    for key, spec in search_space.items():
        _check_sampler(f"{path}: search_space.{key}", spec)
    fixed = dict(fixed)
    if FLICKER_FUSION in fixed:
        fixed[FLICKER_FUSION] = _check_fixed_ff(path, method, fixed[FLICKER_FUSION])

    return SweepConfig(
        path=path,
        env=env,
        method=method,
        num_samples=num_samples,
        metric=metric,
        mode=mode,
        budget=budget,
        search_space={k: {n: list(a) for n, a in spec.items()} for k, spec in search_space.items()},
        fixed=fixed,
    )


def sweep_trial_overrides(cfg: SweepConfig, sampled: Mapping[str, Any]) -> dict[str, Any]:
    """``build_config(cfg.env, cfg.method, overrides=...)`` of one trial: ``{**cfg.fixed, **sampled}``.

    ``sampled`` has exactly the search keys (pick them out of Tune's trial config), so a typo or a
    missing key never falls back to the defaults silently.
    """
    if set(sampled) != set(cfg.search_space):
        raise ValueError(
            f"{cfg.path}: sampled keys {sorted(sampled)} must equal the search_space keys {sorted(cfg.search_space)}"
        )
    return {**cfg.fixed, **sampled}
