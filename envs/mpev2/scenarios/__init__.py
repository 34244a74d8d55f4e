"""The six MPEv2 scenarios; ``SCENARIOS`` is the one registry of them (name -> class)."""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

from mpev2.core import Scenario
from mpev2.scenarios.adversary import Adversary
from mpev2.scenarios.guard import Guard
from mpev2.scenarios.hunt import Hunt
from mpev2.scenarios.repel import Repel
from mpev2.scenarios.spread import Spread
from mpev2.scenarios.tag import Tag

SCENARIOS: Mapping[str, type[Scenario]] = MappingProxyType(
    {cls.name: cls for cls in (Spread, Tag, Adversary, Guard, Repel, Hunt)}
)

__all__ = ["SCENARIOS", "Adversary", "Guard", "Hunt", "Repel", "Spread", "Tag"]
