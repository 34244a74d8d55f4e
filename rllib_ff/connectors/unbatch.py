"""Module-to-env piece: RLlib's ``UnBatchToIndividualItems`` in time linear in the batch.

RLlib's piece splits every column of the module's output batch (actions, the GRU state) back into
one item per (episode, agent), keyed ``(episode id, agent id, module id)`` as the env-to-module
pipeline memorised them. For a multi-agent batch it searches the runner's episode list for each
item of each column (to check that the agent is live), and splits every column with the generic
``space_utils.unbatch``, which flattens and rebuilds the column's structure once per item: on
Tag's 32 sub-envs (about 80 agents per env step) that was about a tenth of the env runner's time
under a profiler.

:class:`UnbatchToIndividualItems` gives the same batch and raises the same errors:

- episodes are found by id in a dict built once per call;
- the liveness check runs once per item, not once per item and column (its result cannot differ
  between columns);
- a column that is one array, or a flat dict of arrays (the state ``{"h": [B, H]}``), is split by
  indexing; any other structure goes through RLlib's ``unbatch`` as before.

Single-agent batches and batches without a memorised structure are left to RLlib's code.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from ray.rllib.connectors.module_to_env.unbatch_to_individual_items import UnBatchToIndividualItems
from ray.rllib.utils.annotations import override
from ray.rllib.utils.spaces.space_utils import unbatch

__all__ = ["UnbatchToIndividualItems", "split_items"]


def split_items(column: Any) -> list[Any]:
    """``space_utils.unbatch(column)``: the column's items, indexing arrays directly where possible."""
    if isinstance(column, np.ndarray):
        return list(column)
    if isinstance(column, dict) and column and all(isinstance(v, np.ndarray) for v in column.values()):
        keys, arrays = list(column), list(column.values())
        return [dict(zip(keys, row, strict=True)) for row in zip(*arrays, strict=True)]
    return unbatch(column)


class UnbatchToIndividualItems(UnBatchToIndividualItems):
    """RLlib's ``UnBatchToIndividualItems`` (same output and errors), linear in the batch (see the module
    docstring)."""

    @override(UnBatchToIndividualItems)
    def __call__(
        self,
        *,
        rl_module: Any,
        batch: dict[str, Any],
        episodes: list[Any],
        explore: bool | None = None,
        shared_data: dict | None = None,
        **kwargs: Any,
    ) -> Any:
        structure = (shared_data or {}).get("memorized_map_structure")
        if not isinstance(structure, dict):
            return super().__call__(
                rl_module=rl_module, batch=batch, episodes=episodes, explore=explore, shared_data=shared_data, **kwargs
            )
        vector_map = shared_data.get("vector_env_episodes_map", {})
        by_id = {eps.id_: eps for eps in episodes}
        for module_id, module_data in batch.copy().items():
            if module_id not in structure:
                raise KeyError(f"ModuleID={module_id} not found in `memorized_map_structure`!")
            items = structure[module_id]
            if module_data:
                for eps_id, agent_id in items:
                    _check_live(by_id, vector_map.get(eps_id, eps_id), agent_id)
            for column, column_data in module_data.items():
                values = split_items(column_data)
                if len(values) < len(items):
                    raise IndexError(
                        f"column {column!r} of module {module_id!r} has {len(values)} items, the "
                        f"memorised structure {len(items)}"
                    )
                split: dict[tuple, list] = {}
                for (eps_id, agent_id), item in zip(items, values, strict=False):  # RLlib ignores extra items
                    split.setdefault((eps_id, agent_id, module_id), []).append(item)
                module_data[column] = split
        return batch


def _check_live(by_id: dict[Any, Any], eps_id: Any, agent_id: Any) -> None:
    """RLlib's check: the item's episode exists, and unless it is done, so is the agent, live."""
    episode = by_id.get(eps_id)
    if episode is None:
        raise ValueError(
            f"No episode found that matches the ID={eps_id}. Check shared_data['vector_env_episodes_map'] for a "
            "missing mapping."
        )
    if episode.agent_episodes and not episode.is_done:
        sa_episode = episode.agent_episodes.get(agent_id)
        if sa_episode is None or sa_episode.is_done:
            raise ValueError(
                f"Agent {agent_id!r} in `memorized_map_structure` is missing or already done for episode "
                f"{episode.id_!r}, but only live agents should reach the module-to-env pipeline."
            )
