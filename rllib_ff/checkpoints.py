"""What an rllib_ff algorithm checkpoint holds, read in one place.

An algorithm checkpoint (``Algorithm.save_to_path``; ``rllib_ff.experiment`` writes them as
``<run>/checkpoint``) holds RLlib's copy of the algorithm config (``class_and_ctor_args.pkl``) and,
under ``learner_group/learner/rl_module/<AGENT_MODULE>``, the agent RLModule. :func:`load_trained_agent`
reads each once and returns a :class:`TrainedAgent`:

- ``module``: the agent RLModule alone (no env runners, no learner), in eval mode;
- ``env`` / ``env_config`` / ``seed``: what the team was trained on and its ``config.seed``
  (from the config);
- ``flicker_fusion``: the :class:`rllib_ff.flicker_fusion.FlickerFusionSpec` the module's
  ``model_config`` carries (None: trained without FlickerFusion). Checkpoints written before the
  spec was stored there carry FlickerFusion's settings only in the config; for those the spec is
  built from those settings and the training env, exactly as training built it.

A missing or unreadable piece gives ``ValueError`` naming the checkpoint and the file: without the
config a checkpoint's env is unknown, and evaluation never guesses. :func:`restore_algorithm`
(``algo.restore_from_path``, used to resume a run) names the unreadable file too when RLlib's
restore fails on one (RLlib's own error names none).
"""

from __future__ import annotations

import json
import os
import pickle
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ray.rllib.core import COMPONENT_LEARNER, COMPONENT_LEARNER_GROUP, COMPONENT_RL_MODULE
from ray.rllib.core.rl_module.rl_module import RLModule
from ray.rllib.utils.checkpoints import Checkpointable

from rllib_ff.contract import read_env_info
from rllib_ff.flicker_fusion import MODEL_CONFIG_KEY, FlickerFusionSpec
from rllib_ff.qmix.constants import AGENT_MODULE

#: What a checkpoint file that cannot be unpickled raises (truncated, random bytes, foreign classes).
_UNREADABLE = (
    OSError,
    pickle.UnpicklingError,
    EOFError,
    ValueError,
    KeyError,
    IndexError,
    TypeError,
    AttributeError,
    ImportError,
)


@dataclass(frozen=True)
class TrainedAgent:
    """The parts of a checkpoint a greedy rollout needs (see the module docstring)."""

    #: The checkpoint folder; None for a live algorithm (``rllib_ff.evaluation.trained_agent``).
    path: Path | None
    module: RLModule
    env: Any
    env_config: dict[str, Any] = field(default_factory=dict)
    flicker_fusion: FlickerFusionSpec | None = None
    #: The training run's ``config.seed`` (the default evaluation seed derives from it).
    seed: int | None = None


def agent_module_path(checkpoint: str | os.PathLike) -> Path:
    """Where an algorithm checkpoint keeps the agent RLModule."""
    path = Path(checkpoint).resolve() / COMPONENT_LEARNER_GROUP / COMPONENT_LEARNER / COMPONENT_RL_MODULE / AGENT_MODULE
    if not path.is_dir():
        raise FileNotFoundError(f"No agent module under {str(path)!r}: is {str(checkpoint)!r} an rllib_ff checkpoint?")
    return path


def load_agent_module(checkpoint: str | os.PathLike) -> RLModule:
    """Restore only the agent RLModule of a checkpoint, in eval mode.

    ``ValueError`` naming the checkpoint folder and the file when a piece is missing or unreadable.
    """
    path = agent_module_path(checkpoint)
    for name in (Checkpointable.CLASS_AND_CTOR_ARGS_FILE_NAME, Checkpointable.METADATA_FILE_NAME):
        if not (path / name).is_file():
            raise ValueError(f"checkpoint {str(checkpoint)!r} is incomplete: {path / name} is missing")
    try:
        module = RLModule.from_checkpoint(path)
    except (*_UNREADABLE, RuntimeError) as e:
        files = ", ".join(sorted(p.name for p in path.iterdir() if p.is_file()))
        raise ValueError(
            f"checkpoint {str(checkpoint)!r}: the agent module in {path} cannot be read ({type(e).__name__}: {e}); "
            f"its files: {files}"
        ) from e
    module.eval()
    return module


def algorithm_config(checkpoint: str | os.PathLike) -> Mapping[str, Any]:
    """The config (as a dict) an algorithm checkpoint was built with; ``ValueError`` naming the file
    when it is missing or unreadable."""
    path = Path(checkpoint) / Checkpointable.CLASS_AND_CTOR_ARGS_FILE_NAME
    try:
        with open(path, "rb") as f:
            config = pickle.load(f)["ctor_args_and_kwargs"][0][0]
    except FileNotFoundError as e:
        raise ValueError(f"checkpoint {str(checkpoint)!r} is incomplete: {path} is missing") from e
    except _UNREADABLE as e:
        raise ValueError(f"checkpoint {str(checkpoint)!r}: {path} cannot be read ({type(e).__name__}: {e})") from e
    if not isinstance(config, Mapping):
        raise ValueError(f"checkpoint {str(checkpoint)!r}: {path} holds no algorithm config")
    return config


def _legacy_spec(config: Mapping[str, Any]) -> FlickerFusionSpec | None:
    """The spec of a checkpoint written before the module stored it: from the config's settings."""
    settings = config.get("flicker_fusion_config") or {}
    if not settings.get("enabled"):
        return None
    info = read_env_info(config.get("env"), config.get("env_config"), n_train=config.get("n_train"))
    return FlickerFusionSpec.build(info, settings)


def load_trained_agent(checkpoint: str | os.PathLike) -> TrainedAgent:
    """The agent module, training env and FlickerFusion spec of an algorithm checkpoint."""
    agent_module_path(checkpoint)  # FileNotFoundError first when this is no rllib_ff checkpoint at all
    config = algorithm_config(checkpoint)
    module = load_agent_module(checkpoint)
    if MODEL_CONFIG_KEY in (module.model_config or {}):
        spec = FlickerFusionSpec.from_model_config(module.model_config)
    else:
        spec = _legacy_spec(config)
    return TrainedAgent(
        path=Path(checkpoint),
        module=module,
        env=config.get("env"),
        env_config=dict(config.get("env_config") or {}),
        flicker_fusion=spec,
        seed=config.get("seed"),
    )


def unreadable_files(checkpoint: str | os.PathLike) -> list[tuple[Path, str]]:
    """``(file, reason)`` for every ``*.pkl`` (pickle) and ``*.json`` file under ``checkpoint`` that
    cannot be read back (truncated, random bytes), in path order."""
    bad = []
    for path in sorted(Path(checkpoint).rglob("*")):
        if path.suffix not in (".pkl", ".json") or not path.is_file():
            continue
        try:
            if path.suffix == ".pkl":
                with open(path, "rb") as f:
                    pickle.load(f)
            else:
                json.loads(path.read_text())
        except (*_UNREADABLE, RuntimeError) as e:
            bad.append((path, f"{type(e).__name__}: {e}"))
    return bad


def restore_algorithm(algo: Any, checkpoint: str | os.PathLike) -> None:
    """``algo.restore_from_path(checkpoint)``; when that fails, ``ValueError`` naming the checkpoint
    and the file(s) in it that cannot be read (RLlib's own error names none); re-raised unchanged
    when every file reads (the failure is elsewhere)."""
    try:
        algo.restore_from_path(str(Path(checkpoint).resolve()))
    except (*_UNREADABLE, RuntimeError) as e:
        bad = unreadable_files(checkpoint)
        if not bad:
            raise
        files = "; ".join(f"{p} ({why})" for p, why in bad)
        raise ValueError(
            f"cannot restore checkpoint {str(checkpoint)!r}: {len(bad)} file(s) cannot be read: {files}. "
            f"RLlib's error: {type(e).__name__}: {e}"
        ) from e


__all__ = [
    "TrainedAgent",
    "agent_module_path",
    "algorithm_config",
    "load_agent_module",
    "load_trained_agent",
    "restore_algorithm",
    "unreadable_files",
]
