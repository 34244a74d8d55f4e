"""PPO baseline: one RLModule shared by all MPEv2 agents over a flat observation (no FlickerFusion).

The paper's "universal plug-in" path without FlickerFusion: RLlib's built-in PPO (new API
stack: RLModule / Learner / ConnectorV2), every agent id mapped to the single module
:data:`SHARED_MODULE_ID`, whatever agents enter (or leave) mid-episode.

Observation view (the agent network's input)
--------------------------------------------
:class:`FlattenEntityObs` is an env-to-module ConnectorV2 piece that replaces each stepping
agent's latest Dict observation in the episode by the float32 vector
``entities.ravel() ++ entity_mask ++ last_action`` (:data:`FLAT_KEYS`, :func:`flatten_agent_obs`).
``entity_type`` is dropped (constant per row), ``state`` / ``state_mask`` are dropped (global
state, never an agent-network input, see ``mpev2.core``). Slot capacities are fixed for the
whole run (``max_entities=None``: the maximum over the env's domains), so the in-domain-trained
module takes OOD observations unchanged. Agents that appear in a step's observations are
flattened in that step (they act from the next), agents that leave are flattened in their last
step (PPO bootstraps from it).

API
---
- :func:`build_ppo_config` -> a ready ``PPOConfig`` on ``"mpev2/<env>"`` (small batches: one
  iteration in well under 20 s on 2 CPUs); ``config.build_algo()`` builds it.
- :func:`train` runs iterations and returns the result dicts; :func:`env_steps_sampled` reads
  the env steps of a result.
- :func:`evaluate_team_returns` runs greedy episodes (``forward_inference`` + the deterministic
  action distribution, i.e. ``explore=False`` by construction) of ``MPEv2Env`` with its
  evaluation entry window through :func:`rllib_ff.rollout.run_episodes` (QMIX's loop and seeding:
  episode ``i`` is reset with ``seed + i``) and returns each episode's TEAM return: the
  ``"team_return"`` of the final step's info (the episode's team return), not a sum over agents.
- :func:`summarize` / :func:`format_table`: ``domain | mean +- std team return | episodes``.

Only building / training the algorithm needs ray; :func:`evaluate_team_returns` on a bare
RLModule does not. No RLlib evaluation env runner is involved, so RLlib's
``evaluation_config={"explore": False}`` pitfall (ignored without evaluation runners) cannot apply.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import mpev2
import numpy as np
import torch
from mpev2.domains import check_env
from mpev2.rllib_env import ENV_ID
from ray.rllib.algorithms.algorithm import Algorithm
from ray.rllib.algorithms.ppo import PPOConfig
from ray.rllib.connectors.connector_v2 import ConnectorV2
from ray.rllib.core.columns import Columns
from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
from ray.rllib.core.rl_module.multi_rl_module import MultiRLModule, MultiRLModuleSpec
from ray.rllib.core.rl_module.rl_module import RLModule, RLModuleSpec
from ray.rllib.utils.metrics import ENV_RUNNER_RESULTS, NUM_ENV_STEPS_SAMPLED, NUM_ENV_STEPS_SAMPLED_LIFETIME

from rllib_ff.contract import Keys, read_env_info
from rllib_ff.env_runner import FreshEpisodeEnvRunner, root_entropy
from rllib_ff.flicker_fusion import FlickerFusionSpec
from rllib_ff.rollout import run_episodes

#: The one module every agent id maps to.
SHARED_MODULE_ID = "shared"
#: Observation keys the agent network sees, in flattening order.
FLAT_KEYS: tuple[str, ...] = (Keys.ENTITIES, Keys.ENTITY_MASK, Keys.LAST_ACTION)

DEFAULT_ENV = "spread"
DEFAULT_TRAIN_DOMAIN = "in_domain"
DEFAULT_EVAL_DOMAINS: tuple[str, ...] = ("ood1", "ood2")
DEFAULT_ITERATIONS = 3
DEFAULT_EVAL_EPISODES = 5
DEFAULT_SEED = 0
DEFAULT_NUM_ENVS_PER_RUNNER = 4
#: 0 = sample in the driver process (on 2 CPUs faster than one remote runner).
DEFAULT_NUM_ENV_RUNNERS = 0
#: Env steps per training batch (agent steps are ~ that times the number of present agents).
#: 4000: an iteration of a few seconds on 2 CPUs (spread / tag, 4 envs, num_env_runners=0).
DEFAULT_TRAIN_BATCH_SIZE = 4000
DEFAULT_MINIBATCH_SIZE = 512
DEFAULT_NUM_EPOCHS = 4
DEFAULT_LR = 3e-4
DEFAULT_HIDDENS: tuple[int, ...] = (64, 64)

#: Env config keys set here (see ``mpev2.rllib_env``).
_CFG_DOMAIN = "domain"
_CFG_MAX_ENTITIES = "max_entities"
_CFG_ENV = "env"


# ---------------------------------------------------------------------------- observation view
def flat_obs_dim(space: gym.spaces.Dict) -> int:
    """Length of :func:`flatten_agent_obs`'s vector for one agent's Dict observation space."""
    return sum(math.prod(space[k].shape) for k in FLAT_KEYS)


def flatten_agent_obs(obs: Mapping[str, np.ndarray]) -> np.ndarray:
    """One agent's Dict observation -> float32 ``entities.ravel() ++ entity_mask ++ last_action``."""
    return np.concatenate([np.asarray(obs[k], dtype=np.float32).ravel() for k in FLAT_KEYS])


def _flat_box(space: gym.spaces.Dict) -> gym.spaces.Box:
    return gym.spaces.Box(-np.inf, np.inf, (flat_obs_dim(space),), np.float32)


def _is_agent_obs_space(space: gym.Space) -> bool:
    return isinstance(space, gym.spaces.Dict) and Keys.ENTITIES in space.spaces


class FlattenEntityObs(ConnectorV2):
    """Env-to-module piece: each stepping agent's latest obs -> :func:`flatten_agent_obs` vector.

    Works on multi-agent episodes (input space ``Dict{agent_id: Dict(entities, ...)}`` -> output
    ``Dict{agent_id: Box((D,))}``) and on single-agent ones (``Dict(entities, ...)`` -> ``Box``).
    It rewrites the observation inside the episode (so the learner sees the same vectors) and
    leaves the batch alone; RLlib's default pieces batch the rewritten observations.
    Idempotent: an observation that is already flat is left as is.
    """

    def recompute_output_observation_space(
        self, input_observation_space: gym.Space, input_action_space: gym.Space
    ) -> gym.Space:
        space = input_observation_space
        if _is_agent_obs_space(space):
            return _flat_box(space)
        if isinstance(space, gym.spaces.Dict) and all(_is_agent_obs_space(s) for s in space.spaces.values()):
            return gym.spaces.Dict({aid: _flat_box(s) for aid, s in space.spaces.items()})
        raise ValueError(f"FlattenEntityObs needs MPEv2 entity-observation spaces, got {space}")

    def __call__(
        self,
        *,
        rl_module: RLModule,
        batch: dict[str, Any],
        episodes: list[Any],
        explore: bool | None = None,
        shared_data: dict | None = None,
        **kwargs: Any,
    ) -> Any:
        out_space = self.observation_space
        for sa_episode in self.single_agent_episode_iterator(episodes, agents_that_stepped_only=True):
            obs = sa_episode.get_observations(-1)
            if isinstance(obs, Mapping):
                sa_episode.set_observations(at_indices=-1, new_data=flatten_agent_obs(obs))
            agent_id = sa_episode.agent_id
            if isinstance(out_space, gym.spaces.Dict) and agent_id is not None:
                sa_episode.observation_space = out_space[agent_id]
            else:
                sa_episode.observation_space = out_space
        return batch


def make_flatten_connector(env: Any = None, spaces: Any = None, device: Any = None) -> FlattenEntityObs:
    """``env_to_module_connector`` callable (RLlib's ``(env, spaces, device)`` signature)."""
    return FlattenEntityObs()


def flicker_fusion_spec(
    env_name: str, *, mode: str = "domain_aware", env_config: Mapping[str, Any] | None = None
) -> FlickerFusionSpec:
    """FlickerFusion's spec on MPEv2 ``env_name`` built with ``env_config`` (its slot layout, so
    ``max_entities`` counts; ``N_train`` and cap tables; ``mode``; the default per-episode training
    draw), as QMIX builds it."""
    info = read_env_info(mpev2.MPEv2Env, {**dict(env_config or {}), _CFG_ENV: env_name})
    spec = FlickerFusionSpec.build(info, {"enabled": True, "mode": mode})
    assert spec is not None
    return spec


def make_ff_flatten_connector(
    env: Any = None, spaces: Any = None, device: Any = None, *, spec: Mapping[str, Any], seed: int | None
) -> list[Any]:
    """EntityDropout of FlickerFusion's ``spec`` (:meth:`FlickerFusionSpec.to_dict`), then
    :class:`FlattenEntityObs`."""
    return [FlickerFusionSpec.from_dict(spec).connector(env, seed=seed), FlattenEntityObs()]


def map_to_shared(agent_id: Any, episode: Any = None, **kwargs: Any) -> str:
    """``policy_mapping_fn``: every agent, present at reset or entering later, -> the shared module."""
    return SHARED_MODULE_ID


# ---------------------------------------------------------------------------- config / training
def build_ppo_config(
    env: str = DEFAULT_ENV,
    domain: str | mpev2.Domain = DEFAULT_TRAIN_DOMAIN,
    seed: int | None = DEFAULT_SEED,
    num_envs_per_runner: int = DEFAULT_NUM_ENVS_PER_RUNNER,
    *,
    num_env_runners: int = DEFAULT_NUM_ENV_RUNNERS,
    train_batch_size: int = DEFAULT_TRAIN_BATCH_SIZE,
    minibatch_size: int = DEFAULT_MINIBATCH_SIZE,
    num_epochs: int = DEFAULT_NUM_EPOCHS,
    lr: float = DEFAULT_LR,
    hiddens: Sequence[int] = DEFAULT_HIDDENS,
    flicker_fusion: str | None = None,
) -> PPOConfig:
    """PPOConfig for ``"mpev2/<env>"`` in ``domain``: one shared module over :class:`FlattenEntityObs`.

    Registers the ``"mpev2/<env>"`` ids (explicitly: importing :mod:`rllib_ff` does too, but a
    stale editable install can import it as a namespace package, skipping that). ``seed`` seeds RLlib
    (torch) and every training episode: the runners are
    :class:`rllib_ff.env_runner.FreshEpisodeEnvRunner`, so every sub-env reset draws a new
    episode, the same sequence for the same ``seed`` (``None``: fresh OS entropy per runner).
    ``num_env_runners=0`` samples in the
    driver process. ``flicker_fusion`` (``"domain_aware"`` | ``"uniform"``) puts FlickerFusion's
    :class:`rllib_ff.connectors.EntityDropout` in front of the flattening piece (the paper's
    "universal plug-in", with no parameters added) and samples the training episodes' reset
    compositions with FlickerFusion's weights (env option ``composition_weights``).
    """
    check_env(env)
    root_entropy(seed)  # raises ValueError unless a non-negative int or None
    mpev2.register_rllib_envs()
    connector = make_flatten_connector
    env_config: dict[str, Any] = {_CFG_DOMAIN: domain}
    if flicker_fusion is not None:
        spec = flicker_fusion_spec(env, mode=flicker_fusion, env_config=env_config)
        connector = functools.partial(make_ff_flatten_connector, spec=spec.to_dict(), seed=seed)
        # FlickerFusion's training episodes: the env's entries for them (MPEv2: the reference's
        # reset-composition weights).
        env_config.update(mpev2.MPEv2Env.flicker_fusion_env_config)
    return (
        PPOConfig()
        .environment(ENV_ID.format(env), env_config=env_config)
        .env_runners(
            # Every sub-env reset of every runner starts a new episode, reproducible from the seed.
            env_runner_cls=FreshEpisodeEnvRunner,
            num_env_runners=num_env_runners,
            num_envs_per_env_runner=num_envs_per_runner,
            env_to_module_connector=connector,
        )
        .multi_agent(policies={SHARED_MODULE_ID}, policy_mapping_fn=map_to_shared)
        .rl_module(
            rl_module_spec=MultiRLModuleSpec(
                rl_module_specs={
                    SHARED_MODULE_ID: RLModuleSpec(model_config=DefaultModelConfig(fcnet_hiddens=list(hiddens)))
                }
            )
        )
        .training(
            train_batch_size_per_learner=train_batch_size,
            minibatch_size=minibatch_size,
            num_epochs=num_epochs,
            lr=lr,
        )
        .learners(num_learners=0)
        .debugging(seed=seed)
    )


def env_steps_sampled(result: Mapping[str, Any]) -> int:
    """Env steps sampled in the iteration of a training ``result`` (0 if absent)."""
    runner = result.get(ENV_RUNNER_RESULTS, {})
    return int(runner.get(NUM_ENV_STEPS_SAMPLED, 0) or 0)


def env_steps_sampled_lifetime(result: Mapping[str, Any]) -> int:
    """Env steps sampled since the algorithm was built, from a training ``result``."""
    return int(result.get(ENV_RUNNER_RESULTS, {}).get(NUM_ENV_STEPS_SAMPLED_LIFETIME, 0) or 0)


def train(algo: Algorithm, iterations: int) -> list[dict[str, Any]]:
    """Run ``iterations`` training iterations; returns their result dicts."""
    return [algo.train() for _ in range(iterations)]


# ---------------------------------------------------------------------------- evaluation
def shared_module(algo_or_module: Algorithm | RLModule) -> RLModule:
    """The shared single-agent RLModule of an Algorithm, a MultiRLModule or an RLModule."""
    if isinstance(algo_or_module, Algorithm):
        # The local env runner's module: RLlib syncs it from the learner after every update.
        module = algo_or_module.get_module(SHARED_MODULE_ID)
        if module is None:
            raise ValueError(
                f"The algorithm has no local module {SHARED_MODULE_ID!r} (built with create_local_env_runner=False?)"
            )
        return module
    if isinstance(algo_or_module, MultiRLModule):
        return algo_or_module[SHARED_MODULE_ID]
    if isinstance(algo_or_module, RLModule):
        return algo_or_module
    raise TypeError(f"Expected an Algorithm or RLModule, got {type(algo_or_module).__name__}")


class FlatModulePolicy:
    """The shared module as a :class:`rllib_ff.rollout.Policy`: the agents' observations flattened
    (:func:`flatten_agent_obs`), one ``forward_inference``, the deterministic action of the inference
    action distribution (``explore=False`` by construction)."""

    def __init__(self, module: RLModule) -> None:
        self.module = module
        self.device = next(module.parameters(), torch.empty(0)).device

    def start_episode(self) -> None:
        """Feed-forward: nothing to forget."""

    def act(self, agent_ids: Sequence[Any], obs: Mapping[str, np.ndarray]) -> list[int]:
        rows = [flatten_agent_obs({k: v[i] for k, v in obs.items()}) for i in range(len(agent_ids))]
        flat = torch.from_numpy(np.stack(rows)).to(self.device)
        with torch.no_grad():
            out = self.module.forward_inference({Columns.OBS: flat})
            dist = self.module.get_inference_action_dist_cls().from_logits(out[Columns.ACTION_DIST_INPUTS])
            return [int(a) for a in dist.to_deterministic().sample().cpu().numpy()]


def evaluate_team_returns(
    algo_or_module: Algorithm | RLModule,
    env: str,
    domain: str | mpev2.Domain,
    episodes: int,
    seed: int,
    *,
    max_entities: Any = None,
    flicker_fusion: str | None = None,
) -> list[float]:
    """Greedy team return of ``episodes`` episodes of ``MPEv2Env`` with its evaluation entry window,
    played by :func:`rllib_ff.rollout.run_episodes` (the loop and seeding of QMIX's evaluation:
    episode ``i`` is reset with ``seed + i``).

    ``flicker_fusion`` (``"domain_aware"`` | ``"uniform"``, as given to :func:`build_ppo_config`)
    applies FlickerFusion's evaluation-time (``explore=False``) entity dropout to every agent's
    observation at every step.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    policy = FlatModulePolicy(shared_module(algo_or_module))
    env_config = {
        _CFG_ENV: env,
        _CFG_DOMAIN: domain,
        _CFG_MAX_ENTITIES: max_entities,
        **mpev2.MPEv2Env.evaluation_env_config,
    }
    rl_env = mpev2.MPEv2Env(env_config)
    try:
        transform = None
        if flicker_fusion is not None:
            spec = flicker_fusion_spec(env, mode=flicker_fusion, env_config=env_config)
            transform = spec.obs_transform(rl_env)
        return run_episodes(policy, rl_env, episodes=episodes, seed=seed, obs_transform=transform)
    finally:
        rl_env.close()


@dataclass(frozen=True)
class EvalRow:
    """One line of the results table."""

    domain: str
    mean: float
    std: float
    episodes: int


def summarize(domain: str, returns: Sequence[float]) -> EvalRow:
    """Mean and (population) std of team returns."""
    arr = np.asarray(returns, dtype=np.float64)
    return EvalRow(domain, float(arr.mean()), float(arr.std()), len(arr))


_HEADER = ("domain", "team return (mean +- std)", "episodes")


def format_table(rows: Iterable[EvalRow]) -> str:
    """``domain | mean +- std team return | episodes`` as an aligned text table."""
    body = [(r.domain, f"{r.mean:.2f} +- {r.std:.2f}", str(r.episodes)) for r in rows]
    widths = [max(len(c) for c in col) for col in zip(_HEADER, *body)]
    lines = [" | ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in (_HEADER, *body)]
    lines.insert(1, "-+-".join("-" * w for w in widths))
    return "\n".join(lines)
