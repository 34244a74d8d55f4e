"""Env-to-module connector pieces (FlickerFusion's entity dropout)."""

from rllib_ff.connectors.entity_dropout import MODES, EntityDropout, drop_entities, entity_dropout_obs_transform

__all__ = ["MODES", "EntityDropout", "drop_entities", "entity_dropout_obs_transform"]
