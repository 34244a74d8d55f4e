"""Greedy evaluation of a trained agent module in any domain, with fixed seeds.

``rllib_ff.evaluate(checkpoint, env, domain, episodes=15, seed=0)`` restores the agent RLModule
alone from an algorithm checkpoint (no env runners, no learner) and runs ``episodes`` episodes
of the env in ``domain`` with the evaluation entry window. Episode ``i`` is reset with seed
``seed + i``, actions are greedy (``forward_inference``), every agent's GRU state starts fresh
when it appears, and all present agents are batched into one forward pass per step. Returns
are *team* returns (the env's ``team_return`` info, one shared reward per step; the paper's
metric), not sums over agents. The checkpoint's own config is read to refuse another MPEv2 env
than the one it was trained on, and to carry over its shape-fixing env settings
(``SHAPE_ENV_CONFIG_KEYS``: ``max_entities``), see :func:`evaluation_env_config`.

The same loop backs ``QMIX.evaluate()``. An optional ``obs_transform(obs_batch, rng)`` runs on
the stacked observations before the module (FlickerFusion's entity dropout plugs in here); if it
has a ``start_episode()`` method, that is called after every reset (per-episode state, e.g. the
"without DA" rule's one count per episode).
"""

from __future__ import annotations

import os
import pickle
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from mpev2.pettingzoo_env import TEAM_RETURN
from mpev2.rllib_env import ENV_ID
from ray.rllib.core import COMPONENT_LEARNER, COMPONENT_LEARNER_GROUP, COMPONENT_RL_MODULE
from ray.rllib.core.columns import Columns
from ray.rllib.core.rl_module.rl_module import RLModule
from ray.rllib.utils.checkpoints import Checkpointable

from rllib_ff.qmix.constants import AGENT_MODULE

#: Env-config keys of a training run that fix the observation shapes, so evaluation keeps them.
SHAPE_ENV_CONFIG_KEYS = ("max_entities",)
MPEV2_PREFIX = ENV_ID.format("")

ObsTransform = Callable[[dict[str, np.ndarray], np.random.Generator], dict[str, np.ndarray]]


@dataclass
class EvalResult:
    """Per-episode team returns of one evaluation and their summary."""

    env: str
    domain: str
    seed: int
    returns: list[float] = field(default_factory=list)
    n_params: int | None = None

    @property
    def mean(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std(self) -> float:
        return float(np.std(self.returns))

    def summary(self) -> dict[str, Any]:
        return {
            "env": self.env,
            "domain": self.domain,
            "seed": self.seed,
            "episodes": len(self.returns),
            "team_return_mean": self.mean,
            "team_return_std": self.std,
            "team_return_min": float(np.min(self.returns)),
            "team_return_max": float(np.max(self.returns)),
            "team_returns": list(self.returns),
            "n_params": self.n_params,
        }


def agent_module_path(checkpoint: str | os.PathLike) -> Path:
    """Where an algorithm checkpoint keeps the agent RLModule."""
    path = Path(checkpoint).resolve() / COMPONENT_LEARNER_GROUP / COMPONENT_LEARNER / COMPONENT_RL_MODULE / AGENT_MODULE
    if not path.is_dir():
        raise FileNotFoundError(f"No agent module under {str(path)!r}: is {str(checkpoint)!r} an rllib_ff checkpoint?")
    return path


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


def load_agent_module(checkpoint: str | os.PathLike) -> RLModule:
    """Restore only the agent RLModule of a checkpoint (for evaluation).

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


def checkpoint_config(checkpoint: str | os.PathLike) -> Mapping[str, Any]:
    """The config (as a dict) an algorithm checkpoint was built with.

    ``ValueError`` naming the file when it is missing or unreadable: evaluation never guesses
    (without the config, FlickerFusion's dropout and the trained env are unknown).
    """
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


def checkpoint_env(checkpoint: str | os.PathLike) -> tuple[Any, dict[str, Any]]:
    """``(env, env_config)`` of the config an algorithm checkpoint was built with."""
    config = checkpoint_config(checkpoint)
    return config.get("env"), dict(config.get("env_config") or {})


def dropout_layout(checkpoint: str | os.PathLike, module: RLModule, env: str) -> tuple[list[int], list[int]]:
    """``(type_caps, n_train)`` EntityDropout uses for ``module``: the checkpoint's FlickerFusion
    ``n_train`` if it set one, else the module's, else MPEv2 ``env``'s in-domain maximum."""
    import mpev2

    from rllib_ff.contract import resolve_n_train

    ff = checkpoint_config(checkpoint).get("flicker_fusion_config") or {}
    caps = list(module.model_config["type_caps"])
    if ff.get("n_train") is None:
        n_train = module.model_config.get("n_train") or resolve_n_train(
            mpev2.n_train(env), caps, mpev2.ENTITY_TYPES[env]
        )
    else:
        n_train = resolve_n_train(ff["n_train"], caps, mpev2.ENTITY_TYPES[env])
    return caps, list(n_train)


def mpev2_dropout_transform(
    caps: list[int],
    n_train: list[int],
    env: str,
    domain: Any,
    mode: str = "domain_aware",
    *,
    explore: bool = False,
    train_draw: str = "episode",
) -> ObsTransform:
    """EntityDropout's ``obs_transform`` for MPEv2 ``env`` in ``domain``: its cap table (targets and
    decoys never dropped) and the domain's intra maximum (the "without DA" rule's ``n_max``)."""
    from rllib_ff.connectors import entity_dropout_obs_transform, mpev2_count_caps, mpev2_intra_max

    return entity_dropout_obs_transform(
        caps,
        n_train,
        mode,
        explore=explore,
        train_draw=train_draw,
        count_caps=mpev2_count_caps(env),
        intra_max=mpev2_intra_max(env, domain),
    )


def flicker_fusion_transform(
    checkpoint: str | os.PathLike, module: RLModule, env: str, domain: Any = "in_domain"
) -> ObsTransform | None:
    """FlickerFusion's evaluation dropout in ``domain`` if the checkpoint was trained with it, else None."""
    ff = checkpoint_config(checkpoint).get("flicker_fusion_config") or {}
    if not ff.get("enabled"):
        return None
    caps, n_train = dropout_layout(checkpoint, module, env)
    return mpev2_dropout_transform(caps, n_train, env, domain, ff.get("mode", "domain_aware"), explore=False)


def count_parameters(module: RLModule) -> int:
    """Parameters of the agent network (target copies excluded)."""
    return sum(p.numel() for name, p in module.named_parameters() if not name.startswith("_target"))


def evaluation_env_config(checkpoint: str | os.PathLike, env: str, domain: str) -> dict[str, Any]:
    """The ``MPEv2Env`` config :func:`evaluate` uses: ``env``, ``domain``, the evaluation window and the
    checkpoint's ``SHAPE_ENV_CONFIG_KEYS``; ``ValueError`` if it was trained on another MPEv2 env."""
    import mpev2

    mpev2.domains.check_env(env)
    config: dict[str, Any] = {"env": env, "domain": domain, "evaluation": True}
    trained_env, trained_config = checkpoint_env(checkpoint)
    if isinstance(trained_env, str) and trained_env.startswith(MPEV2_PREFIX):
        trained_name = trained_env[len(MPEV2_PREFIX) :]
    elif trained_env is mpev2.MPEv2Env:
        trained_name = trained_config.get("env")
    else:
        return config  # not recognisably MPEv2 (e.g. a custom id): nothing to check against
    if trained_name != env:
        raise ValueError(
            f"checkpoint {str(checkpoint)!r} was trained on MPEv2 env {trained_name!r}, not {env!r}; "
            "evaluate it on the env it was trained on"
        )
    config.update({k: trained_config[k] for k in SHAPE_ENV_CONFIG_KEYS if k in trained_config})
    return config


def run_episodes(
    module: RLModule,
    env_factory: Callable[[], Any],
    *,
    episodes: int,
    seed: int,
    obs_transform: ObsTransform | None = None,
    frames: list[np.ndarray] | None = None,
) -> list[float]:
    """Team returns of ``episodes`` greedy episodes; episode ``i`` is reset with ``seed + i``.

    With ``frames`` (a list), ``env.render()`` is appended after the reset and after every step.
    """
    if not isinstance(episodes, int) or episodes <= 0:
        raise ValueError(f"episodes must be a positive int, got {episodes!r}")
    env = env_factory()
    rng = np.random.default_rng(seed)
    init = {k: torch.as_tensor(v) for k, v in module.get_initial_state().items()}
    returns = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        start_episode = getattr(obs_transform, "start_episode", None)
        if start_episode is not None:
            start_episode()
        if frames is not None:
            frames.append(env.render())
        hidden: dict[str, dict[str, torch.Tensor]] = {}
        info: Mapping = {}
        done = False
        while not done:
            ids = list(obs)
            keys = obs[ids[0]].keys()
            stacked = {k: np.stack([obs[a][k] for a in ids]) for k in keys}
            if obs_transform is not None:
                stacked = obs_transform(stacked, rng)
            batch = {
                Columns.OBS: {k: torch.from_numpy(v).unsqueeze(1) for k, v in stacked.items()},
                Columns.STATE_IN: {k: torch.stack([hidden.get(a, {}).get(k, init[k]) for a in ids]) for k in init},
            }
            with torch.no_grad():
                out = module.forward_inference(batch)
            actions = out[Columns.ACTIONS].reshape(len(ids)).tolist()
            state_out = out[Columns.STATE_OUT]
            hidden = {a: {k: state_out[k][j] for k in state_out} for j, a in enumerate(ids)}
            obs, _, terms, truncs, infos = env.step(dict(zip(ids, actions)))
            if frames is not None:
                frames.append(env.render())
            if infos:
                info = next(iter(infos.values()))
            done = bool(terms.get("__all__") or truncs.get("__all__"))
        if TEAM_RETURN not in info:
            raise ValueError(
                f"the env's step infos carry no {TEAM_RETURN!r} (the episode's team return so far), which "
                f"evaluation reports; got info keys {sorted(info)}"
            )
        returns.append(float(info[TEAM_RETURN]))
    if hasattr(env, "close"):
        env.close()
    return returns


def evaluate(
    checkpoint: str | os.PathLike,
    env: str,
    domain: str,
    episodes: int = 15,
    seed: int = 0,
    *,
    obs_transform: ObsTransform | None = None,
) -> EvalResult:
    """Evaluate a checkpoint's agent module on MPEv2 ``env`` in ``domain`` (see module docstring).

    A checkpoint trained with FlickerFusion is evaluated with its domain-aware (or uniform)
    dropout unless ``obs_transform`` is given; no parameters are added in any domain.
    """
    import mpev2

    module = load_agent_module(checkpoint)
    env_config = evaluation_env_config(checkpoint, env, domain)
    if obs_transform is None:
        obs_transform = flicker_fusion_transform(checkpoint, module, env, domain)

    def factory() -> Any:
        return mpev2.MPEv2Env(env_config)

    returns = run_episodes(module, factory, episodes=episodes, seed=seed, obs_transform=obs_transform)
    return EvalResult(env, domain, seed, returns, n_params=count_parameters(module))


def render_episode(
    checkpoint: str | os.PathLike,
    env: str,
    domain: str,
    path: str | os.PathLike,
    *,
    seed: int = 0,
    fps: int = 10,
    obs_transform: ObsTransform | None = None,
) -> Path:
    """Write a GIF/MP4 of one greedy episode of the checkpoint's team in ``domain``."""
    import mpev2
    from mpev2.render import write_animation

    module = load_agent_module(checkpoint)
    env_config = {**evaluation_env_config(checkpoint, env, domain), "render_mode": "rgb_array"}
    if obs_transform is None:
        obs_transform = flicker_fusion_transform(checkpoint, module, env, domain)
    frames: list[np.ndarray] = []
    run_episodes(
        module, lambda: mpev2.MPEv2Env(env_config), episodes=1, seed=seed, obs_transform=obs_transform, frames=frames
    )
    return write_animation(frames, path, fps=fps)
