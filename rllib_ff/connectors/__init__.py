"""Connector pieces: FlickerFusion's entity dropout and the entering agents' start state (env to module),
a linear-time unbatching (module to env)."""

from rllib_ff.connectors.entity_dropout import (
    MODES,
    TRAIN_DRAWS,
    DropoutLayout,
    EntityDropout,
    EntityDropoutTransform,
    drop_entities,
    entity_dropout_obs_transform,
)
from rllib_ff.connectors.entry_state import EntryState
from rllib_ff.connectors.unbatch import UnbatchToIndividualItems

__all__ = [
    "MODES",
    "TRAIN_DRAWS",
    "DropoutLayout",
    "EntityDropout",
    "EntityDropoutTransform",
    "EntryState",
    "UnbatchToIndividualItems",
    "drop_entities",
    "entity_dropout_obs_transform",
]
