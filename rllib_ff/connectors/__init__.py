"""Env-to-module connector pieces (FlickerFusion's entity dropout)."""

from rllib_ff.connectors.entity_dropout import (
    MODES,
    TRAIN_DRAWS,
    DropoutLayout,
    EntityDropout,
    EntityDropoutTransform,
    drop_entities,
    entity_dropout_obs_transform,
    mpev2_count_caps,
    mpev2_intra_max,
)

__all__ = [
    "MODES",
    "TRAIN_DRAWS",
    "DropoutLayout",
    "EntityDropout",
    "EntityDropoutTransform",
    "drop_entities",
    "entity_dropout_obs_transform",
    "mpev2_count_caps",
    "mpev2_intra_max",
]
