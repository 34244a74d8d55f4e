"""FlickerFusion's specification: one object for what entity dropout depends on.

A :class:`FlickerFusionSpec` holds every fact FlickerFusion's dropout of one trained team needs,
except the one that belongs to the env being run (``intra_max``, read from it):

- ``type_caps``: rows per entity-type block of the observation (the env's slot capacity);
- ``n_train``: the in-domain maximum per type (what the network was trained on: domain-aware
  evaluation drops the excess; :func:`rllib_ff.contract.check_n_train` is its rule);
- ``mode``: the evaluation rule, ``"domain_aware"`` (the paper's method) or ``"uniform"`` (the
  reference's "without DA" ablation);
- ``train_draw``: the training draw, ``"episode"`` (the reference code) or ``"step"`` (the paper's
  Algorithm 1 text, an ablation);
- ``count_caps``: per type the cap table ``{n_reset: (c_init, c_intra)}`` or None (a type that is
  never dropped); None as a whole: the reference's default tables.

What the MLP backbone reads follows from ``mode`` (:attr:`FlickerFusionSpec.mlp_rows`): with
domain-aware evaluation the kept rows never exceed ``n_train`` per type, so the MLP reads the
first ``n_train[l]`` rows of every block (the in-domain input width); the "without DA" ablation
keeps up to all present rows, so its MLP reads every capacity row (``type_caps``), as the
reference's no-DA MLP does: out of domain the extra entities it keeps land on input rows that
were zero throughout training (which is what the ablation measures).

The rules themselves are :mod:`rllib_ff.connectors.entity_dropout`'s. The spec is built once, from
the env (:class:`rllib_ff.contract.EnvInfo`) and the algorithm's FlickerFusion settings
(:meth:`FlickerFusionSpec.build`); it travels with every checkpoint inside the agent module's
``model_config`` under :data:`MODEL_CONFIG_KEY` (:meth:`to_dict` / :meth:`from_dict`, plain JSON-able
values), and it gives the training connector (:meth:`connector`) and the one evaluation
transform (:meth:`obs_transform`) used by QMIX's evaluation, ``rllib_ff.evaluate``,
``scripts/evaluate.py`` and the PPO baseline.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from rllib_ff.connectors.entity_dropout import (
    MODES,
    TRAIN_DRAWS,
    DropoutLayout,
    EntityDropout,
    EntityDropoutTransform,
)
from rllib_ff.contract import EnvInfo, check_n_train, env_intra_max, resolve_n_train, unwrap_env

#: Where the spec is stored in the agent module's ``model_config`` (None: no FlickerFusion).
MODEL_CONFIG_KEY = "flicker_fusion"
#: The FlickerFusion settings of an algorithm config (``QMIXConfig.flicker_fusion(...)``).
SETTINGS = ("enabled", "mode", "train_draw", "n_train")

CountCaps = tuple[dict[int, tuple[int, int]] | None, ...]


def _count_caps(value: Sequence[Mapping[Any, Sequence[int]] | None] | None) -> CountCaps | None:
    if value is None:
        return None
    return tuple(None if t is None else {int(n): (int(c[0]), int(c[1])) for n, c in t.items()} for t in value)


@dataclass(frozen=True)
class FlickerFusionSpec:
    """FlickerFusion's dropout facts (see the module docstring); validated when made."""

    type_caps: tuple[int, ...]
    n_train: tuple[int, ...]
    mode: str = MODES[0]
    train_draw: str = TRAIN_DRAWS[0]
    count_caps: CountCaps | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "type_caps", tuple(int(c) for c in self.type_caps))
        object.__setattr__(self, "n_train", check_n_train(self.n_train, self.type_caps))
        object.__setattr__(self, "count_caps", _count_caps(self.count_caps))
        self.layout()  # checks mode, train_draw and the cap tables

    @classmethod
    def build(cls, info: EnvInfo, settings: Mapping[str, Any]) -> FlickerFusionSpec | None:
        """The spec of a run on the env described by ``info`` with FlickerFusion ``settings``
        (:data:`SETTINGS`; ``n_train`` None: the env's); None when ``settings["enabled"]`` is false."""
        if not settings.get("enabled"):
            return None
        n_train = settings.get("n_train")
        n_train = info.n_train if n_train is None else resolve_n_train(n_train, info.type_caps, info.type_names)
        return cls(
            type_caps=info.type_caps,
            n_train=n_train,
            mode=settings.get("mode", MODES[0]),
            train_draw=settings.get("train_draw", TRAIN_DRAWS[0]),
            count_caps=info.count_caps,
        )

    @property
    def mlp_rows(self) -> tuple[int, ...]:
        """Rows per type block the MLP backbone reads: ``n_train`` (domain-aware), ``type_caps``
        (``mode="uniform"``, the "without DA" ablation; see the module docstring)."""
        return self.type_caps if self.mode == "uniform" else self.n_train

    # ------------------------------------------------------------------ storage
    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able values (cap tables as ``[[n_reset, c_init, c_intra], ...]``)."""
        caps = None
        if self.count_caps is not None:
            caps = [None if t is None else [[n, *c] for n, c in sorted(t.items())] for t in self.count_caps]
        return {
            "type_caps": list(self.type_caps),
            "n_train": list(self.n_train),
            "mode": self.mode,
            "train_draw": self.train_draw,
            "count_caps": caps,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> FlickerFusionSpec:
        """The inverse of :meth:`to_dict`."""
        caps = data.get("count_caps")
        if caps is not None:
            caps = [None if t is None else {n: (a, b) for n, a, b in t} for t in caps]
        return cls(
            type_caps=tuple(data["type_caps"]),
            n_train=tuple(data["n_train"]),
            mode=data.get("mode", MODES[0]),
            train_draw=data.get("train_draw", TRAIN_DRAWS[0]),
            count_caps=caps,
        )

    @classmethod
    def from_model_config(cls, model_config: Mapping[str, Any]) -> FlickerFusionSpec | None:
        """The spec an agent module's ``model_config`` carries (None: trained without FlickerFusion)."""
        data = model_config.get(MODEL_CONFIG_KEY)
        return None if data is None else cls.from_dict(data)

    # ------------------------------------------------------------------ use
    def layout(self, *, intra_max: Sequence[int] | None = None, **changes: Any) -> DropoutLayout:
        """The dropout rule as lookup tables; ``changes`` override ``mode`` / ``train_draw``."""
        rule = {"mode": self.mode, "train_draw": self.train_draw, **changes}
        return DropoutLayout(
            self.type_caps,
            self.n_train,
            rule["mode"],
            train_draw=rule["train_draw"],
            count_caps=self.count_caps,
            intra_max=intra_max,
        )

    def connector(self, env: Any = None, *, seed: int | None, type_names: Sequence[str] | None = None) -> EntityDropout:
        """The env-to-module piece of training (and evaluation) env runners, for the runner's
        ``env`` (its domain's ``intra_max``, by ``type_names``, which the "without DA" evaluation
        rule needs; no env: 0)."""
        return EntityDropout(
            type_caps=self.type_caps,
            n_train=self.n_train,
            mode=self.mode,
            train_draw=self.train_draw,
            count_caps=self.count_caps,
            intra_max=self._intra_max(env, type_names),
            seed=seed,
        )

    def _intra_max(self, env: Any, type_names: Sequence[str] | None) -> tuple[int, ...] | None:
        if env is None:
            return None
        names = type_names or getattr(unwrap_env(env), "entity_type_names", None)
        names = names or tuple(f"type_{l}" for l in range(len(self.type_caps)))
        return env_intra_max(env, names)

    def obs_transform(
        self,
        env: Any = None,
        *,
        type_names: Sequence[str] | None = None,
        explore: bool = False,
        mode: str | None = None,
        train_draw: str | None = None,
    ) -> EntityDropoutTransform:
        """The dropout of greedy rollouts in ``env`` (its ``intra_max``, by ``type_names``; no env: 0).

        ``explore=False``: the evaluation rule of ``mode`` (default the spec's); True: the training
        draw ``train_draw`` (default the spec's), e.g. to look at a team under training conditions.
        """
        intra = self._intra_max(env, type_names)
        layout = self.layout(intra_max=intra, mode=mode or self.mode, train_draw=train_draw or self.train_draw)
        return EntityDropoutTransform(layout, explore=explore)


__all__ = ["MODEL_CONFIG_KEY", "SETTINGS", "FlickerFusionSpec"]
