"""QMIXConfig.validate(): every error names the field and what is allowed; target-update interval.

The validation tests build no algorithm (``validate()`` only instantiates the env once). The last
test builds a real QMIX algorithm with tiny settings (one local env runner, one env) on
``mpev2/spread`` and follows its target networks iteration by iteration.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import re
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import ray
from mpev2 import Keys, register_rllib_envs
from mpev2.spaces import entity_observation_space
from ray.rllib.env.multi_agent_env import MultiAgentEnv
from ray.tune.registry import ENV_CREATOR, _global_registry

import rllib_ff  # noqa: F401 - registers the mpev2/<env> ids
from rllib_ff.qmix.constants import AGENT_MODULE, MIXER_MODULE, NUM_TARGET_UPDATES
from rllib_ff.qmix.qmix import QMIXConfig

ENV = "mpev2/spread"


@pytest.fixture(autouse=True, scope="module")
def _env_ids_registered() -> None:
    # An earlier ray.shutdown() in this process (another test module) drops the ids that
    # `import rllib_ff` registered (see test_env_ids_survive_ray_shutdown): register them again.
    if not _global_registry.contains(ENV_CREATOR, ENV):
        register_rllib_envs()


def base() -> QMIXConfig:
    return QMIXConfig().environment(ENV).training(hidden_dim=8, mixing_embed_dim=4, hypernet_embed_dim=8)


def check_raises(cfg: QMIXConfig, *words: str) -> str:
    """``cfg.validate()`` raises a ValueError whose message contains every one of ``words``."""
    with pytest.raises(ValueError) as info:
        cfg.validate()
    msg = str(info.value)
    for w in words:
        assert w in msg, f"{w!r} not in error message {msg!r}"
    return msg


def test_base_config_validates() -> None:
    base().validate()


# ---------------------------------------------------------------------------- choices
@pytest.mark.parametrize(
    "field, allowed",
    [
        ("backbone", ["mlp", "attention"]),
        ("mixer", ["qmix", "vdn"]),
        ("hypernet_activation", ["abs", "softmax"]),
    ],
)
def test_unknown_choice_names_field_and_allowed(field: str, allowed: list[str]) -> None:
    check_raises(base().training(**{field: "bogus"}), f"QMIXConfig.{field}", "'bogus'", *allowed)


# ---------------------------------------------------------------------------- positive ints
@pytest.mark.parametrize(
    "field",
    ["hidden_dim", "mixing_embed_dim", "hypernet_embed_dim", "train_batch_size", "target_network_update_freq"],
)
@pytest.mark.parametrize("value", [0, -3, 2.5, True])
def test_non_positive_int_names_field(field: str, value: Any) -> None:
    check_raises(base().training(**{field: value}), f"QMIXConfig.{field}", "positive int", repr(value))


@pytest.mark.parametrize("capacity", [0, -1, 1.5])
def test_bad_replay_capacity(capacity: Any) -> None:
    check_raises(base().training(replay_buffer_config={"capacity": capacity}), "capacity", "positive int")


def test_missing_replay_capacity_names_field() -> None:
    check_raises(base().training(replay_buffer_config={}), "capacity", "positive int")


def test_unknown_replay_key_names_key_and_allowed() -> None:
    cfg = base().training(replay_buffer_config={"capacity": 10, "type": "PrioritizedReplay"})
    check_raises(cfg, "replay_buffer_config", "'type'", "'capacity'")


# ---------------------------------------------------------------------------- epsilon schedule
@pytest.mark.parametrize(
    "schedule",
    [
        [],  # empty
        [[0, 1.0, 5]],  # not pairs
        [[0]],
        [[100, 1.0], [0, 0.05]],  # decreasing steps
        [[0, 1.5]],  # value > 1
        [[0, 1.0], [10, -0.1]],  # value < 0
    ],
)
def test_bad_epsilon_schedule(schedule: list) -> None:
    msg = check_raises(base().training(epsilon=schedule), "QMIXConfig.epsilon")
    assert "[env_step, value]" in msg or "increasing steps and values in [0, 1]" in msg


def test_scalar_epsilon_names_field() -> None:
    check_raises(base().training(epsilon=0.05), "QMIXConfig.epsilon", "[env_step, value]")


def test_good_epsilon_schedule_validates() -> None:
    base().training(epsilon=[[0, 1.0], [10, 0.5], [10, 0.2], [1000, 0.05]]).validate()


# ---------------------------------------------------------------------------- attention heads
def test_attention_hidden_dim_divisible_by_heads() -> None:
    check_raises(base().training(backbone="attention", hidden_dim=10, n_heads=4), "hidden_dim=10", "n_heads=4")
    base().training(backbone="attention", hidden_dim=8, n_heads=4).validate()
    # The MLP backbone has no heads: no constraint.
    base().training(backbone="mlp", hidden_dim=10, n_heads=4).validate()


# ---------------------------------------------------------------------------- env
def test_env_not_set() -> None:
    check_raises(QMIXConfig(), "QMIXConfig.env", "not set", ".environment(")


def test_unregistered_env_id() -> None:
    check_raises(base().environment("mpev2/nope"), "QMIXConfig.env='mpev2/nope'", "not a registered env id")


def contract_space(n_entities: int = 3, n_features: int = 2, n_actions: int = 5) -> dict[str, gym.Space]:
    return dict(entity_observation_space(n_entities, n_features, n_types=2, n_actions=n_actions).spaces)


class TinyEnv(MultiAgentEnv):
    """Two agents, one step; the observation space comes from :meth:`make_obs_space`."""

    def __init__(self, config: Any = None) -> None:
        super().__init__()
        self.possible_agents = ["a0", "a1"]
        self.agents = []
        space = self.make_obs_space()
        self.observation_spaces = {a: space for a in self.possible_agents}
        self.action_spaces = {a: gym.spaces.Discrete(5) for a in self.possible_agents}

    def make_obs_space(self) -> gym.Space:
        return gym.spaces.Dict(contract_space())

    def _obs(self) -> dict[str, Any]:
        out = {}
        for a in self.possible_agents:
            o = self.observation_spaces[a].sample()
            if isinstance(o, dict):
                o[Keys.ENTITY_TYPE] = np.array([0, 0, 1], np.int8)[: len(o[Keys.ENTITY_TYPE])]
            out[a] = o
        return out

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self.agents = list(self.possible_agents)
        return self._obs(), {}

    def step(self, actions: dict):
        done = dict.fromkeys(self.agents, True)
        return self._obs(), dict.fromkeys(self.agents, 0.0), {**done, "__all__": True}, {"__all__": False}, {}


class BoxObsEnv(TinyEnv):
    def make_obs_space(self) -> gym.Space:
        return gym.spaces.Box(-1.0, 1.0, (4,), np.float32)


class NoStateEnv(TinyEnv):
    def make_obs_space(self) -> gym.Space:
        spaces = contract_space()
        del spaces[Keys.STATE]
        return gym.spaces.Dict(spaces)


def test_contract_env_class_validates() -> None:
    cfg = base().environment(TinyEnv)
    cfg.validate()
    info = cfg.env_info()
    assert info.agent_ids == ("a0", "a1") and info.type_caps == (2, 1)


def test_box_observation_breaks_contract() -> None:
    msg = check_raises(base().environment(BoxObsEnv), "observation", "Dict")
    assert all(k in msg for k in Keys.ALL), msg


def test_dict_without_state_breaks_contract() -> None:
    msg = check_raises(base().environment(NoStateEnv), "'state'")
    assert re.search(r"lacks key\(s\) \['state'\]", msg), msg


# ---------------------------------------------------------------------------- target update interval


def _snapshot(learner) -> dict[str, dict[str, np.ndarray]]:
    agent, mixer = learner.module[AGENT_MODULE], learner.module[MIXER_MODULE]
    nets = {"agent": agent.nets, "agent_target": agent._target_nets, "mixer": mixer.mixer}
    nets["mixer_target"] = mixer._target_mixer
    return {k: {p: t.detach().cpu().numpy().copy() for p, t in v.state_dict().items()} for k, v in nets.items()}


def _equal(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def test_target_network_updates_only_at_interval(ray_session) -> None:
    freq, iterations = 3, 7
    cfg = (
        QMIXConfig()
        .environment(ENV)
        .env_runners(num_env_runners=0, num_envs_per_env_runner=1)
        .training(
            num_episodes_per_sample=1,
            train_batch_size=1,
            target_network_update_freq=freq,
            hidden_dim=8,
            mixing_embed_dim=4,
            hypernet_embed_dim=8,
        )
        .debugging(seed=0)
    )
    algo = cfg.build_algo()
    try:

        def snapshot() -> dict[str, dict[str, np.ndarray]]:
            (snap,) = [r.get() for r in algo.learner_group.foreach_learner(_snapshot)]
            return snap

        prev = snapshot()
        for key in ("agent", "mixer"):
            assert _equal(prev[key], prev[f"{key}_target"]), key
        last_copy, copies = 0, 0
        for it in range(1, iterations + 1):
            result = algo.train()
            episodes = algo.replay.num_episodes_added
            assert episodes == it, "one episode per iteration"
            now = snapshot()
            expect_copy = episodes - last_copy >= freq
            for key in ("agent", "mixer"):
                assert not _equal(now[key], prev[key]), f"iteration {it}: {key} main params did not change"
                target = now[f"{key}_target"]
                if expect_copy:
                    assert not _equal(target, prev[f"{key}_target"]), f"iteration {it}: {key} target not copied"
                    assert _equal(target, now[key]), f"iteration {it}: {key} target != main after the copy"
                else:
                    assert _equal(target, prev[f"{key}_target"]), f"iteration {it}: {key} target changed early"
            if expect_copy:
                last_copy, copies = episodes, copies + 1
            assert result[NUM_TARGET_UPDATES] == copies
            prev = now
        assert copies == iterations // freq
    finally:
        algo.stop()


def test_env_ids_survive_ray_shutdown(ray_session) -> None:
    """After ray.shutdown() the mpev2 ids are registered again on use. Must stay last: it ends the ray session."""
    assert ray.is_initialized()
    ray.shutdown()
    base().validate()


@pytest.mark.parametrize("ff", [False, True])
def test_runner_pipeline_has_no_time_rank_piece_and_samples(ff: bool) -> None:
    """The env runner acts on obs without a time axis (no AddTimeDimToBatchAndZeroPad) and its
    actions reach the env as scalars."""
    from ray.rllib.env.multi_agent_env_runner import MultiAgentEnvRunner

    cfg = QMIXConfig().environment(ENV).env_runners(num_env_runners=0, num_envs_per_env_runner=2)
    cfg = cfg.training(hidden_dim=8).flicker_fusion(enabled=ff)
    cfg.validate()
    runner = MultiAgentEnvRunner(config=cfg)
    try:
        names = [type(c).__name__ for c in runner._env_to_module.connectors]
        assert "AddTimeDimToBatchAndZeroPad" not in names and "AddStatesFromEpisodesToBatch" in names
        assert ("EntityDropout" in names) == ff
        runner.module[AGENT_MODULE].epsilon = 0.5
        (ep, *_) = runner.sample(num_episodes=2)
        acts = np.asarray(next(iter(ep.agent_episodes.values())).get_actions())
        assert acts.ndim == 1 and len(acts) > 0
    finally:
        runner.stop()
