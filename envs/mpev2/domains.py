"""Entity compositions per environment and domain (the paper's appendix A tables).

A :class:`Domain` says, for every entity type of an env, how many entities exist at reset
(``init``), how many are added during the episode (``intra``) and how many leave during the
episode (``leave``; zero in all of the paper's benchmarks). Each count is an inclusive integer
range ``(lo, hi)`` sampled once per episode: uniformly, except that ``init_weights`` (optional,
per type: one weight per value of the ``init`` range) weights the reset count.

Composition weights (:data:`COMPOSITION_WEIGHTS`, the env option ``composition_weights``):
``"uniform"`` (default) samples every count uniformly; ``"flicker_fusion"`` weights the reset
count ``n`` of every type by ``(c_init + 1) * (c_intra + 1)`` from FlickerFusion's per-episode
dropout cap table (:func:`ff_count_caps`), as the reference code trains FlickerFusion (agents
1:2:4 for ``n = 1, 2, 3``; the other dropped type 1:4:6; Guard's targets 1:4; a type that is never
dropped, or a count outside the table, weighs 1).

Every added (or leaving) entity gets its own independent event step ``s``, uniform in
``[0, t_max)`` during training and in ``[10, t_max - 10)`` at evaluation. The event happens
after ``s`` steps: an added entity is first seen in the observation that the ``s``-th step
returns (and takes part from the next step on), a leaving one is seen last there; an event
drawn at ``s = 0`` never happens (as in the reference implementation; ``mpev2.core``).

``N_train`` (:func:`n_train`) is the in-domain maximum per type, ``init.hi + intra.hi``
(e.g. Spread: 4 agents, 4 targets). Training always happens in-domain; ``ood1`` adds agents,
``ood2`` adds non-agent entities (paper section 4).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

Range = tuple[int, int]

#: The three domains of every env, in the order the paper reports them.
DOMAINS: tuple[str, ...] = ("in_domain", "ood1", "ood2")

#: Entity type names per env; type 0 is always the learning agents.
ENTITY_TYPES: Mapping[str, tuple[str, ...]] = MappingProxyType(
    {
        "spread": ("agent", "target"),
        "tag": ("agent", "adversary"),
        "adversary": ("agent", "adversary", "target", "decoy"),
        "guard": ("agent", "target"),
        "repel": ("agent", "adversary"),
        "hunt": ("agent", "adversary"),
    }
)


#: FlickerFusion's per-episode dropout cap table of the reference code, by role:
#: ``n_reset -> (c_init, c_intra)`` (``n_reset``: entities of the type at the episode's reset,
#: agents including the observing agent).
FF_CAPS_AGENT: Mapping[int, tuple[int, int]] = MappingProxyType({1: (0, 0), 2: (0, 1), 3: (1, 1)})
FF_CAPS_OTHER: Mapping[int, tuple[int, int]] = MappingProxyType({1: (0, 0), 2: (1, 1), 3: (2, 1)})
#: The types FlickerFusion drops per env besides the agents (Adversary's targets and decoys never).
FF_DROPPED_OTHER: Mapping[str, str] = MappingProxyType(
    {
        "spread": "target",
        "tag": "adversary",
        "adversary": "adversary",
        "guard": "target",
        "repel": "adversary",
        "hunt": "adversary",
    }
)
#: Allowed values of the env option ``composition_weights``.
COMPOSITION_WEIGHTS: tuple[str, ...] = ("uniform", "flicker_fusion")


def _range(value: int | Range, *, what: str) -> Range:
    def is_count(x: object) -> bool:
        return isinstance(x, (int, np.integer)) and not isinstance(x, bool)

    pair = tuple(value) if isinstance(value, (tuple, list)) else (value, value)
    if len(pair) != 2 or not all(map(is_count, pair)) or pair[0] < 0 or pair[1] < pair[0]:
        raise ValueError(f"{what} must be an int >= 0 or a range (lo, hi) of ints with 0 <= lo <= hi, got {value!r}")
    return (int(pair[0]), int(pair[1]))


@dataclass(frozen=True)
class Domain:
    """An entity composition: per type, inclusive ranges for init / intra / leave counts.

    Args:
        name: label used in logs and results.
        init: entities present at reset, per type name.
        intra: entities added during the episode, per type name (missing types: 0).
        leave: entities removed during the episode, per type name (missing types: 0). At least
            one entity of every type always stays, so ``leave.hi < init.lo`` is required.
        init_weights: per type name, one weight > 0 per value ``lo..hi`` of its ``init`` range: the
            reset count is drawn with these relative weights (missing types: uniformly).
    """

    name: str
    init: Mapping[str, Range]
    intra: Mapping[str, Range] = field(default_factory=dict)
    leave: Mapping[str, Range] = field(default_factory=dict)
    init_weights: Mapping[str, tuple[float, ...]] = field(default_factory=dict)

    def validated(self, types: tuple[str, ...]) -> Domain:
        """Return a copy with every type filled in and checked against ``types``."""
        for part in ("init", "intra", "leave", "init_weights"):
            unknown = set(getattr(self, part)) - set(types)
            if unknown:
                raise ValueError(
                    f"Domain {self.name!r}: unknown entity type(s) {sorted(unknown)} in {part!r}; "
                    f"allowed: {list(types)}"
                )
        missing = [t for t in types if t not in self.init]
        if missing:
            raise ValueError(f"Domain {self.name!r}: 'init' has no count for type(s) {missing}")
        init = {t: _range(self.init[t], what=f"{self.name}.init[{t!r}]") for t in types}
        intra = {t: _range(self.intra.get(t, 0), what=f"{self.name}.intra[{t!r}]") for t in types}
        leave = {t: _range(self.leave.get(t, 0), what=f"{self.name}.leave[{t!r}]") for t in types}
        for t in types:
            if init[t][0] < 1:
                raise ValueError(f"Domain {self.name!r}: init[{t!r}] must start at >= 1, got {init[t]}")
            if leave[t][1] >= init[t][0]:
                raise ValueError(
                    f"Domain {self.name!r}: leave[{t!r}]={leave[t]} must stay below init[{t!r}] lo="
                    f"{init[t][0]} so that at least one {t} is always present"
                )
        weights = {}
        for t, w in self.init_weights.items():
            lo, hi = init[t]
            try:
                w = tuple(float(x) for x in w)
            except (TypeError, ValueError) as err:
                raise ValueError(f"Domain {self.name!r}: init_weights[{t!r}] must be a sequence of numbers") from err
            if len(w) != hi - lo + 1 or any(not x > 0 for x in w):
                raise ValueError(
                    f"Domain {self.name!r}: init_weights[{t!r}]={w} must be {hi - lo + 1} weights > 0, one per "
                    f"init count {lo}..{hi}"
                )
            weights[t] = w
        return Domain(self.name, init, intra, leave, weights)

    def sample_init(self, entity_type: str, rng: np.random.Generator) -> int:
        """The reset count of ``entity_type``: uniform on ``init``, or weighted by ``init_weights``."""
        lo, hi = self.init[entity_type]
        w = self.init_weights.get(entity_type)
        if w is None:
            return int(rng.integers(lo, hi + 1))
        p = np.asarray(w) / sum(w)
        return lo + int(rng.choice(len(p), p=p))

    def with_composition_weights(self, env: str, scheme: str) -> Domain:
        """This domain with the reset-count weights of ``scheme`` (:data:`COMPOSITION_WEIGHTS`)."""
        if scheme not in COMPOSITION_WEIGHTS:
            raise ValueError(f"composition_weights={scheme!r} is not allowed; allowed: {list(COMPOSITION_WEIGHTS)}")
        if scheme == "uniform":
            return Domain(self.name, self.init, self.intra, self.leave)
        caps = ff_count_caps(env)
        weights = {
            t: tuple(float((c[0] + 1) * (c[1] + 1)) for c in (table.get(n, (0, 0)) for n in range(lo, hi + 1)))
            for t, (lo, hi) in self.init.items()
            if (table := caps.get(t)) is not None
        }
        return Domain(self.name, self.init, self.intra, self.leave, weights).validated(ENTITY_TYPES[env])

    def max_spawned(self, entity_type: str) -> int:
        """Most entities of a type that can ever exist in one episode (slot capacity)."""
        return self.init[entity_type][1] + self.intra.get(entity_type, (0, 0))[1]


def _two_type(other: str, *, other_in: Range, other_ood: int, agents_ood1: Range) -> dict[str, Domain]:
    return {
        "in_domain": Domain("in_domain", {"agent": (1, 3), other: other_in}, {"agent": 1, other: 1}),
        "ood1": Domain("ood1", {"agent": 5, other: other_ood}, {"agent": agents_ood1, other: 0}),
        "ood2": Domain("ood2", {"agent": 5, other: other_ood}, {"agent": 0, other: (1, 2)}),
    }


_ADVERSARY_INIT_OOD = {"agent": 5, "adversary": 5, "target": (1, 2), "decoy": (1, 2)}

#: ``DOMAIN_TABLE[env][domain]`` -> :class:`Domain`, exactly the paper's appendix A tables.
DOMAIN_TABLE: Mapping[str, Mapping[str, Domain]] = MappingProxyType(
    {
        "spread": _two_type("target", other_in=(1, 3), other_ood=5, agents_ood1=(1, 2)),
        "tag": _two_type("adversary", other_in=(1, 3), other_ood=5, agents_ood1=(1, 2)),
        "adversary": {
            "in_domain": Domain(
                "in_domain",
                {"agent": (1, 3), "adversary": (1, 3), "target": (1, 2), "decoy": (1, 2)},
                {"agent": 1, "adversary": 1, "target": 1, "decoy": 1},
            ),
            "ood1": Domain("ood1", _ADVERSARY_INIT_OOD, {"agent": (1, 2), "adversary": 0, "target": 1, "decoy": 1}),
            "ood2": Domain("ood2", _ADVERSARY_INIT_OOD, {"agent": 0, "adversary": (1, 2), "target": 1, "decoy": 1}),
        },
        "guard": _two_type("target", other_in=(1, 2), other_ood=4, agents_ood1=(1, 3)),
        "repel": _two_type("adversary", other_in=(1, 3), other_ood=5, agents_ood1=(1, 2)),
        "hunt": _two_type("adversary", other_in=(1, 3), other_ood=5, agents_ood1=(1, 2)),
    }
)

ENVS: tuple[str, ...] = tuple(DOMAIN_TABLE)


def check_env(env: str) -> str:
    """Return ``env`` or raise a ``ValueError`` that lists the allowed names."""
    if env not in DOMAIN_TABLE:
        raise ValueError(f"Unknown env {env!r}; allowed: {list(ENVS)}")
    return env


def get_domain(env: str, domain: str | Domain) -> Domain:
    """The validated :class:`Domain` for ``env``; ``domain`` is a name or a custom Domain."""
    types = ENTITY_TYPES[check_env(env)]
    if isinstance(domain, Domain):
        return domain.validated(types)
    if domain not in DOMAINS:
        raise ValueError(f"Unknown domain {domain!r}; allowed: {list(DOMAINS)} or a mpev2.Domain")
    return DOMAIN_TABLE[env][domain].validated(types)


def n_train(env: str) -> dict[str, int]:
    """In-domain maximum number of entities per type (``N_train`` of FlickerFusion)."""
    dom = get_domain(env, "in_domain")
    return {t: dom.max_spawned(t) for t in ENTITY_TYPES[env]}


def ff_count_caps(env: str) -> dict[str, Mapping[int, tuple[int, int]] | None]:
    """FlickerFusion's cap table per type of ``env``: ``n_reset -> (c_init, c_intra)``, or None for a
    type that is never dropped (Adversary's targets and decoys)."""
    other = FF_DROPPED_OTHER[check_env(env)]
    return {t: FF_CAPS_AGENT if t == "agent" else FF_CAPS_OTHER if t == other else None for t in ENTITY_TYPES[env]}


def intra_max(env: str, domain: str | Domain) -> dict[str, int]:
    """Most entities of every type that ``domain`` adds during an episode (``intra.hi``)."""
    dom = get_domain(env, domain)
    return {t: dom.intra[t][1] for t in ENTITY_TYPES[env]}


def default_capacity(env: str) -> dict[str, int]:
    """Slot capacity per type: the maximum over the env's three domains."""
    doms = [get_domain(env, d) for d in DOMAINS]
    return {t: max(d.max_spawned(t) for d in doms) for t in ENTITY_TYPES[env]}
