"""Env-to-module piece: the recurrent state an agent entering mid-episode starts from.

RLlib's ``AddStatesFromEpisodesToBatch`` gives every agent at its first step the module's
``get_initial_state()``. :class:`EntryState`, placed right after it, replaces that state for an
agent that first appears at env step ``t > 0`` by :func:`rllib_ff.modules.absent_agents.entry_state`
``(module, t)``: the initial state under the ``"masked"`` rule (nothing changes), the GRU state
after ``t`` steps on the zero observation under ``"reference"`` (the reference code runs every
agent slot from the episode's start; see :mod:`rllib_ff.modules.absent_agents`). QMIX puts it in
its env runners' pipeline when ``absent_agents="reference"``.
"""

from __future__ import annotations

from typing import Any

from ray.rllib.connectors.connector_v2 import ConnectorV2
from ray.rllib.core.columns import Columns
from ray.rllib.utils.annotations import override
from ray.rllib.utils.numpy import convert_to_numpy

from rllib_ff.modules.absent_agents import entry_state


class EntryState(ConnectorV2):
    """Replaces the initial ``STATE_IN`` of agents that enter at env step ``t > 0`` (module docstring)."""

    @override(ConnectorV2)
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
        states = batch.get(Columns.STATE_IN)
        if not isinstance(states, dict):
            return batch
        by_id = {ep.id_: ep for ep in episodes}
        for key, items in states.items():
            if not (isinstance(key, tuple) and len(key) == 3):
                continue
            episode_id, agent_id, module_id = key
            episode = by_id.get(episode_id)
            sa = None if episode is None else episode.agent_episodes.get(agent_id)
            if sa is None or len(sa) > 0 or episode.env_t == 0:
                continue  # acting already (its state is its last STATE_OUT), or present from reset
            items[-1] = convert_to_numpy(entry_state(rl_module[module_id], episode.env_t))
        return batch


__all__ = ["EntryState"]
