"""Entity compositions per environment and domain (SPEC.md section 3, paper appendix A).

A :class:`Domain` says, for every entity type of an env, how many entities exist at reset
(``init``), how many are added during the episode (``intra``) and how many leave during the
episode (``leave``; zero in all of the paper's benchmarks). Each count is an inclusive integer
range ``(lo, hi)`` sampled uniformly once per episode.

Every added (or leaving) entity gets its own independent event step, uniform in
``[0, t_max)`` during training and in ``[10, t_max - 10)`` at evaluation. The entity takes
part from the step after its event: an added entity is first seen in the observation that the
event step returns; a leaving one is seen last there.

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
    """

    name: str
    init: Mapping[str, Range]
    intra: Mapping[str, Range] = field(default_factory=dict)
    leave: Mapping[str, Range] = field(default_factory=dict)

    def validated(self, types: tuple[str, ...]) -> Domain:
        """Return a copy with every type filled in and checked against ``types``."""
        for part in ("init", "intra", "leave"):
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
        return Domain(self.name, init, intra, leave)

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

#: ``DOMAIN_TABLE[env][domain]`` -> :class:`Domain`, exactly SPEC.md section 3.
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


def default_capacity(env: str) -> dict[str, int]:
    """Slot capacity per type: the maximum over the env's three domains."""
    doms = [get_domain(env, d) for d in DOMAINS]
    return {t: max(d.max_spawned(t) for d in doms) for t in ENTITY_TYPES[env]}
