"""The six MPEv2 scenarios; ``SCENARIOS`` is the one registry of them (name -> class).

Modules are imported on first lookup, so ``python -m mpev2.scenarios.<env>`` runs a module
that the package has not imported yet.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator, Mapping

from mpev2.core import Scenario

#: env name -> scenario class name in ``mpev2.scenarios.<env>``.
_CLASSES = {
    "spread": "Spread",
    "tag": "Tag",
    "adversary": "Adversary",
    "guard": "Guard",
    "repel": "Repel",
    "hunt": "Hunt",
}


class _Registry(Mapping[str, type[Scenario]]):
    def __getitem__(self, name: str) -> type[Scenario]:
        if name not in _CLASSES:
            raise KeyError(name)
        return getattr(importlib.import_module(f"mpev2.scenarios.{name}"), _CLASSES[name])

    def __iter__(self) -> Iterator[str]:
        return iter(_CLASSES)

    def __len__(self) -> int:
        return len(_CLASSES)


SCENARIOS: Mapping[str, type[Scenario]] = _Registry()

__all__ = ["SCENARIOS"]
