"""Greedy evaluation of a trained team in any domain of its env (MPEv2's or one that follows the
env contract), with fixed seeds.

``rllib_ff.evaluate(team, env, domain, episodes=15, seed=None)`` takes the team as a checkpoint
path (its agent RLModule is loaded alone, :func:`rllib_ff.checkpoints.load_trained_agent`: no env
runners, no learner), a live :class:`rllib_ff.QMIX` algorithm (its learner's agent module, the
latest weights: :func:`trained_agent`) or a :class:`TrainedAgent`, and plays ``episodes`` greedy
episodes of ``env`` in ``domain`` (:func:`evaluation_env`: an MPEv2 name and domain name, e.g.
``("spread", "ood1")``; or any env that follows the contract of :mod:`rllib_ff.contract`, as a
registered id, a class or ``None`` for the team's training env, with a domain that is the
``"domain"`` env-config value, a mapping of env-config entries, or ``None`` for the training
config), with the env's evaluation entries (MPEv2: the evaluation entry window)
(:func:`rllib_ff.rollout.run_episodes`: episode ``i`` reset with ``seed + i``, every agent's GRU
state fresh when it appears, all present agents in one forward pass per step). ``seed=None`` is
:func:`rllib_ff.rollout.evaluation_seed` of the team's training seed, the default of QMIX's
``algo.evaluate()`` too: in-domain, both give the same returns for the same weights. Returns are
*team* returns (the env's ``team_return`` info, one shared reward per step; the paper's metric),
not sums over agents.

``evaluate_random`` plays the uniform-random team on exactly those episodes and
``paired_difference`` compares two evaluations episode by episode (mean, standard error, wins):
the check that a trained team beats random.

A team trained with FlickerFusion is evaluated through the dropout of the spec its checkpoint
carries (its ``mode``: domain-aware by default), in the evaluated domain; no parameters are added
in any domain. The checkpoint's training env is checked (another MPEv2 env is refused) and its
shape-fixing env settings (:data:`SHAPE_ENV_CONFIG_KEYS`: ``max_entities``) are carried over, see
:func:`mpev2_eval_env_config`.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mpev2
import numpy as np
from mpev2.rllib_env import ENV_ID, EVALUATION_ENV_CONFIG
from ray.rllib.algorithms.algorithm import Algorithm
from ray.rllib.core.rl_module.rl_module import RLModule

from rllib_ff.checkpoints import TrainedAgent, agent_module_path, load_agent_module, load_trained_agent
from rllib_ff.contract import DOMAIN_KEY, evaluation_env_config, inspect_env, make_env, read_env_info
from rllib_ff.flicker_fusion import FlickerFusionSpec
from rllib_ff.qmix.constants import AGENT_MODULE
from rllib_ff.rollout import ObsTransform, RecurrentModulePolicy, UniformRandomPolicy, evaluation_seed, run_episodes

#: Env-config keys of a training run that fix the observation shapes, so evaluation keeps them.
SHAPE_ENV_CONFIG_KEYS = ("max_entities",)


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


def count_parameters(module: RLModule) -> int:
    """Parameters of the agent network (target copies excluded)."""
    return sum(p.numel() for name, p in module.named_parameters() if not name.startswith("_target"))


#: What names a team: a checkpoint folder, a live QMIX algorithm, or one already loaded.
Team = str | os.PathLike | Algorithm | TrainedAgent


def trained_agent(algo: Algorithm) -> TrainedAgent:
    """A live QMIX algorithm as a :class:`TrainedAgent`: its learner's agent module (the weights
    ``algo.evaluate()`` plays), its config's env, env config, FlickerFusion spec and seed.
    ``ValueError`` for another algorithm (the PPO baseline: ``rllib_ff.baselines.ppo.evaluate_team_returns``)."""
    from rllib_ff.qmix.qmix import QMIX

    if not isinstance(algo, QMIX):
        raise ValueError(
            f"rllib_ff.evaluate takes a QMIX algorithm, a checkpoint path or a TrainedAgent, got a "
            f"{type(algo).__name__} algorithm (the PPO baseline: rllib_ff.baselines.ppo.evaluate_team_returns)"
        )
    (module,) = algo._on_learners(lambda learner: learner.module[AGENT_MODULE])
    cfg = algo.config
    return TrainedAgent(
        path=None,
        module=module,
        env=cfg.env,
        env_config=dict(cfg.env_config or {}),
        flicker_fusion=cfg.flicker_fusion_spec(),
        seed=cfg.seed,
    )


def _agent(team: Team) -> TrainedAgent:
    if isinstance(team, TrainedAgent):
        return team
    if isinstance(team, Algorithm):
        return trained_agent(team)
    return load_trained_agent(team)


def _seed(agent: TrainedAgent, seed: int | None) -> int:
    return evaluation_seed(agent.seed) if seed is None else int(seed)


#: An env to evaluate in: an MPEv2 name (``mpev2.ENVS``), a registered env id, an env class or
#: creator, or None (the team's training env).
EnvArg = str | Callable[..., Any] | None
#: A domain: a name (MPEv2: ``mpev2.DOMAINS``; another env: its ``"domain"`` env-config value), a
#: mapping of env-config entries, or None (the team's training env config: in-domain).
DomainArg = str | Mapping[str, Any] | None


def evaluation_env(team: Team, env: EnvArg, domain: DomainArg) -> tuple[Callable[[], Any], str, str]:
    """``(make, env label, domain label)``: a factory of the env :func:`evaluate` plays ``domain`` of
    ``env`` in, for ``team``, and the names its result carries.

    MPEv2 names: :func:`mpev2_eval_env_config` (the training env is checked). Any other env (a
    registered id, a class, or None: the team's own): the team's training env config less
    FlickerFusion's training entries plus the env's ``evaluation_env_config`` entries
    (:func:`rllib_ff.contract.evaluation_env_config`, as ``QMIX.evaluate()`` builds its envs), then
    the domain: a name sets :data:`rllib_ff.contract.DOMAIN_KEY`, a mapping's entries win.
    ``ValueError`` naming the argument for a domain of the wrong kind.
    """
    agent = _agent(team)
    if isinstance(env, str) and env in mpev2.ENVS:
        if not isinstance(domain, str):
            raise ValueError(f"domain={domain!r} is not allowed for MPEv2 {env!r}; allowed: {list(mpev2.DOMAINS)}")
        config = mpev2_eval_env_config(agent, env, domain)
        return (lambda: mpev2.MPEv2Env(config)), env, domain
    target = agent.env if env is None else env
    info = read_env_info(target, agent.env_config)
    config = evaluation_env_config(agent.env_config, info, flicker_fusion=agent.flicker_fusion is not None)
    if domain is None:
        domain_label = "training"
    elif isinstance(domain, str):
        config[DOMAIN_KEY] = domain_label = domain
    elif isinstance(domain, Mapping):
        config.update(domain)
        domain_label = ",".join(f"{k}={v}" for k, v in sorted(domain.items()))
    else:
        raise ValueError(
            f"domain={domain!r} is not allowed; allowed: a domain name (str), a mapping of env-config entries, "
            "or None (the training env config)"
        )
    env_label = target if isinstance(target, str) else getattr(target, "__name__", repr(target))
    return (lambda: make_env(target, config, where="env")), env_label, domain_label


def mpev2_eval_env_config(checkpoint: Team, env: str, domain: str) -> dict[str, Any]:
    """The ``MPEv2Env`` config :func:`evaluate` uses: ``env``, ``domain``, the evaluation window and the
    checkpoint's ``SHAPE_ENV_CONFIG_KEYS``; ``ValueError`` if it was trained on another MPEv2 env."""
    mpev2.domains.check_env(env)
    agent = _agent(checkpoint)
    config: dict[str, Any] = {"env": env, "domain": domain, **EVALUATION_ENV_CONFIG}
    prefix = ENV_ID.format("")  # MPEv2's registered ids: "mpev2/<env>"
    if isinstance(agent.env, str) and agent.env.startswith(prefix):
        trained_name = agent.env[len(prefix) :]
    elif agent.env is mpev2.MPEv2Env:
        trained_name = agent.env_config.get("env")
    else:
        return config  # not recognisably MPEv2 (e.g. a custom id): nothing to check against
    if trained_name != env:
        what = "the algorithm" if agent.path is None else f"checkpoint {str(agent.path)!r}"
        raise ValueError(
            f"{what} was trained on MPEv2 env {trained_name!r}, not {env!r}; evaluate it on the env it was trained on"
        )
    config.update({k: agent.env_config[k] for k in SHAPE_ENV_CONFIG_KEYS if k in agent.env_config})
    return config


def dropout_spec(agent: TrainedAgent, env: Any) -> FlickerFusionSpec:
    """``agent``'s FlickerFusion spec; for a team trained without it, the spec FlickerFusion would
    have had (the module's slot layout and ``n_train``, ``env``'s cap tables), to look at any team
    through any dropout (``scripts/evaluate.py --dropout``)."""
    if agent.flicker_fusion is not None:
        return agent.flicker_fusion
    cfg = agent.module.model_config
    info = inspect_env(env)
    return FlickerFusionSpec(type_caps=cfg["type_caps"], n_train=cfg["n_train"], count_caps=info.count_caps)


def _play(
    agent: TrainedAgent,
    make: Callable[[], Any],
    *,
    episodes: int,
    seed: int,
    obs_transform: ObsTransform | None,
    dropout: Mapping[str, Any] | None = None,
    frames: list[np.ndarray] | None = None,
) -> list[float]:
    env = make()
    try:
        if obs_transform is None and dropout is not None:
            obs_transform = dropout_spec(agent, env).obs_transform(env, **dropout)
        elif obs_transform is None and agent.flicker_fusion is not None:
            obs_transform = agent.flicker_fusion.obs_transform(env)
        policy = RecurrentModulePolicy(agent.module)
        return run_episodes(policy, env, episodes=episodes, seed=seed, obs_transform=obs_transform, frames=frames)
    finally:
        env.close()


def evaluate(
    checkpoint: Team,
    env: EnvArg,
    domain: DomainArg,
    episodes: int = 15,
    seed: int | None = None,
    *,
    obs_transform: ObsTransform | None = None,
    dropout: Mapping[str, Any] | None = None,
) -> EvalResult:
    """Evaluate a team (a checkpoint path, a live QMIX algorithm or a :class:`TrainedAgent`) on
    ``env`` in ``domain`` (:func:`evaluation_env`; see the module docstring; ``seed=None``: the
    team's default, :func:`rllib_ff.rollout.evaluation_seed` of its training seed).

    ``obs_transform`` replaces FlickerFusion's own evaluation dropout (e.g. ``lambda obs, rng: obs``:
    none at all). ``dropout`` instead picks another rule of the team's spec (:func:`dropout_spec`):
    :meth:`FlickerFusionSpec.obs_transform`'s ``explore`` / ``mode`` / ``train_draw``, e.g.
    ``{"explore": True}`` for the training draw (``scripts/evaluate.py --dropout``).
    """
    agent = _agent(checkpoint)
    make, env_label, domain_label = evaluation_env(agent, env, domain)
    seed = _seed(agent, seed)
    returns = _play(agent, make, episodes=episodes, seed=seed, obs_transform=obs_transform, dropout=dropout)
    return EvalResult(env_label, domain_label, seed, returns, n_params=count_parameters(agent.module))


def evaluate_random(
    checkpoint: Team, env: EnvArg, domain: DomainArg, episodes: int = 15, seed: int | None = None
) -> EvalResult:
    """The uniform-random team (:class:`~rllib_ff.rollout.UniformRandomPolicy`, actions seeded with
    ``seed``) on exactly the episodes :func:`evaluate` plays for this team (same default ``seed``):
    the same env settings and reset seeds ``seed + i``, so the two results pair episode by episode
    (:func:`paired_difference`). ``n_params`` is 0."""
    agent = _agent(checkpoint)
    make, env_label, domain_label = evaluation_env(agent, env, domain)
    seed = _seed(agent, seed)
    e = make()
    try:
        returns = run_episodes(UniformRandomPolicy(e.get_action_space, seed=seed), e, episodes=episodes, seed=seed)
    finally:
        if hasattr(e, "close"):
            e.close()
    return EvalResult(env_label, domain_label, seed, returns, n_params=0)


@dataclass(frozen=True)
class PairedDifference:
    """Episode-by-episode ``a - b`` of two evaluations on the same episodes: the mean difference, its
    standard error (sample std of the differences / sqrt(n)) and in how many episodes ``a`` did better."""

    mean: float
    se: float
    wins: int
    episodes: int

    def summary(self) -> dict[str, Any]:
        return {"mean": self.mean, "se": self.se, "wins": self.wins, "episodes": self.episodes}


def paired_difference(a: EvalResult, b: EvalResult) -> PairedDifference:
    """``a - b`` per episode; ``ValueError`` unless both ran the same env, domain, seed and episodes."""
    same = (a.env, a.domain, a.seed, len(a.returns)) == (b.env, b.domain, b.seed, len(b.returns))
    if not same:
        raise ValueError(
            "paired_difference needs two evaluations of the same episodes (env, domain, seed, episodes); got "
            f"{(a.env, a.domain, a.seed, len(a.returns))} and {(b.env, b.domain, b.seed, len(b.returns))}"
        )
    d = np.asarray(a.returns, dtype=float) - np.asarray(b.returns, dtype=float)
    se = float(np.std(d, ddof=1) / np.sqrt(len(d))) if len(d) > 1 else float("nan")
    return PairedDifference(float(d.mean()), se, int((d > 0).sum()), len(d))


def render_episode(
    checkpoint: Team,
    env: str,
    domain: str,
    path: str | os.PathLike,
    *,
    seed: int | None = None,
    fps: int = 10,
    obs_transform: ObsTransform | None = None,
) -> Path:
    """Write a GIF/MP4 of one greedy episode of the checkpoint's team in ``domain``, reset with
    ``seed`` (None: the first of :func:`evaluate`'s default seeds, the team's evaluation seed)."""
    from mpev2.render import write_animation

    agent = _agent(checkpoint)
    env_config = {**mpev2_eval_env_config(agent, env, domain), "render_mode": "rgb_array"}
    frames: list[np.ndarray] = []
    _play(
        agent,
        lambda: mpev2.MPEv2Env(env_config),
        episodes=1,
        seed=_seed(agent, seed),
        obs_transform=obs_transform,
        frames=frames,
    )
    return write_animation(frames, path, fps=fps)


__all__ = [
    "SHAPE_ENV_CONFIG_KEYS",
    "DomainArg",
    "EnvArg",
    "EvalResult",
    "PairedDifference",
    "Team",
    "TrainedAgent",
    "agent_module_path",
    "count_parameters",
    "dropout_spec",
    "evaluate",
    "evaluate_random",
    "evaluation_env",
    "load_agent_module",
    "load_trained_agent",
    "mpev2_eval_env_config",
    "paired_difference",
    "render_episode",
    "trained_agent",
]
