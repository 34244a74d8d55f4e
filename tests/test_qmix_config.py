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
from conftest import tiny_qmix_config
from mpev2 import Keys
from mpev2.spaces import entity_observation_space
from ray.rllib.env.multi_agent_env import MultiAgentEnv
from ray.rllib.utils.metrics import ALL_MODULES, LEARNER_RESULTS

import rllib_ff  # noqa: F401 - registers the mpev2/<env> ids
from rllib_ff.contract import make_env
from rllib_ff.qmix.constants import AGENT_MODULE, MIXER_MODULE, NUM_TARGET_UPDATES, NUM_UPDATES
from rllib_ff.qmix.qmix import QMIXConfig

ENV = "mpev2/spread"


# The mpev2 env ids, registered again after an earlier ray.shutdown() (see conftest.py).
pytestmark = pytest.mark.usefixtures("mpev2_env_ids")


def base() -> QMIXConfig:
    return tiny_qmix_config(ENV)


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
    [
        "rnn_input_dim",
        "rnn_hidden_dim",
        "attn_embed_dim",
        "mixing_embed_dim",
        "hypernet_embed_dim",
        "train_batch_size",
        "target_network_update_freq",
        "num_updates_per_iteration",
    ],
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
        [[-100, 1.0], [1000, 0.05]],  # a negative env step
        [[0, 1.0], [float("nan"), 0.05]],  # not a number
        [[0, True]],  # a bool is no value
    ],
)
def test_bad_epsilon_schedule(schedule: list) -> None:
    msg = check_raises(base().training(epsilon=schedule), "QMIXConfig.epsilon")
    assert "[env_step, value]" in msg or ("env steps >= 0 in increasing order" in msg and "values in [0, 1]" in msg)


def test_scalar_epsilon_names_field() -> None:
    check_raises(base().training(epsilon=0.05), "QMIXConfig.epsilon", "[env_step, value]")


def test_good_epsilon_schedule_validates() -> None:
    base().training(epsilon=[[0, 1.0], [10, 0.5], [10, 0.2], [1000, 0.05]]).validate()


# ---------------------------------------------------------------------------- units and widths (issue 30)
def test_episode_counted_knobs_say_episodes() -> None:
    # RLlib counts these in timesteps: every message about them says they count episodes.
    msg = check_raises(base().training(train_batch_size=6000), "train_batch_size=6000", "episodes", "not timesteps")
    assert "replay_buffer_config['capacity']=5000 episodes" in msg
    check_raises(base().training(target_network_update_freq=0), "target_network_update_freq", "whole episodes")
    check_raises(base().training(replay_buffer_config={"capacity": 0}), "capacity", "whole episodes")
    # RLlib's per-learner batch (timesteps) is never read by QMIX: refused, pointing at train_batch_size.
    check_raises(
        base().training(train_batch_size_per_learner=512),
        "QMIXConfig.train_batch_size_per_learner=512",
        "timesteps",
        "allowed: None",
        "train_batch_size, QMIX's batch in whole episodes",
    )


def test_evaluation_knobs_qmix_cannot_honour_are_refused() -> None:
    cfg = base().evaluation(evaluation_duration=1000, evaluation_duration_unit="timesteps")
    check_raises(cfg, "QMIXConfig.evaluation_duration_unit='timesteps'", "allowed: ['episodes']")
    cfg = base().evaluation(evaluation_num_env_runners=2)
    check_raises(cfg, "QMIXConfig.evaluation_num_env_runners=2", "allowed: 0", "on the learner")
    check_raises(base().evaluation(evaluation_duration="auto"), "QMIXConfig.evaluation_duration", "episodes")
    base().evaluation(evaluation_duration=3, evaluation_duration_unit="episodes").validate()


@pytest.mark.parametrize("field", ["rnn_input_dim", "rnn_hidden_dim", "attn_embed_dim", "hypernet_embed_dim"])
def test_too_wide_layers_are_refused_with_the_range(field: str) -> None:
    # rnn_hidden_dim=100000 used to pass validation and fail ~50 s later on the env runner (a 120 GB GRU).
    check_raises(base().training(**{field: 100_000}), f"QMIXConfig.{field}=100000", "[1, 4096]")
    base().training(**{field: 4096}).validate()  # the widest allowed validates (no module is built here)


# ---------------------------------------------------------------------------- attention heads
def test_attention_embed_dim_divisible_by_heads() -> None:
    cfg = base().training(backbone="attention", attn_embed_dim=10, n_heads=4)
    check_raises(cfg, "attn_embed_dim=10", "n_heads=4")
    base().training(backbone="attention", attn_embed_dim=8, n_heads=4, rnn_input_dim=10).validate()
    # The MLP backbone has no heads: no constraint.
    base().training(backbone="mlp", attn_embed_dim=10, n_heads=4).validate()


def test_reference_defaults() -> None:
    cfg = QMIXConfig()
    assert (cfg.num_updates_per_iteration, cfg.reward_standardization) == (8, True)
    assert (cfg.rnn_input_dim, cfg.rnn_hidden_dim, cfg.attn_embed_dim, cfg.n_heads) == (64, 64, 128, 4)
    assert cfg.flicker_fusion_config == {
        "enabled": False,
        "mode": "domain_aware",
        "train_draw": "episode",
        "n_train": None,
    }
    assert not hasattr(cfg, "hidden_dim")


def test_widths_reach_the_agent_module() -> None:
    mc = base().training(rnn_input_dim=12, rnn_hidden_dim=20, attn_embed_dim=16).agent_model_config()
    assert (mc["rnn_input_dim"], mc["rnn_hidden_dim"], mc["attn_embed_dim"]) == (12, 20, 16)
    # Plain QMIX-MLP reads every capacity slot; FlickerFusion's MLP n_train packed rows per type.
    assert mc["mlp_rows"] == [7, 7] and mc["n_train"] == [4, 4]
    assert base().flicker_fusion(enabled=True).agent_model_config()["mlp_rows"] == [4, 4]
    # The "without DA" ablation keeps up to every present row out of domain: its MLP reads them all.
    noda = base().flicker_fusion(enabled=True, mode="uniform").agent_model_config()
    assert noda["mlp_rows"] == [7, 7] and noda["flicker_fusion"]["mode"] == "uniform"


def test_plain_and_ff_mlp_parameter_counts() -> None:
    """One module per method for every domain: plain QMIX-MLP's first layer reads 14 rows, FF's 8,
    FF without DA (uniform evaluation counts) 14 like plain QMIX-MLP."""
    from rllib_ff.evaluation import count_parameters

    def n_params(cfg: QMIXConfig) -> int:
        return count_parameters(cfg.get_multi_rl_module_spec(inference_only=True).build()[AGENT_MODULE])

    plain, ff = n_params(base()), n_params(base().flicker_fusion(enabled=True))
    info = base().env_info()
    assert plain - ff == (14 - 8) * info.n_features * 8  # rnn_input_dim = 8
    assert n_params(base().flicker_fusion(enabled=True, mode="uniform")) == plain


@pytest.mark.parametrize("value", [None, 1, "yes"])
def test_bad_reward_standardization(value: Any) -> None:
    check_raises(base().training(reward_standardization=value), "reward_standardization", repr(value), "True")


@pytest.mark.parametrize("value", ["per_episode", None, 1])
def test_bad_train_draw(value: Any) -> None:
    cfg = base().flicker_fusion(enabled=True, train_draw=value)
    check_raises(cfg, "train_draw", repr(value), "'episode'", "'step'")


def test_flicker_fusion_turns_on_composition_weights_for_training_only() -> None:
    ff = base().flicker_fusion(enabled=True)
    ff.validate()
    assert ff.env_config["composition_weights"] == "flicker_fusion"
    # Evaluation envs draw compositions uniformly (the env's default: FF's training entry is not passed on).
    eval_config = ff.get_evaluation_config_object().env_config
    assert eval_config.get("composition_weights", "uniform") == "uniform"
    eval_env = make_env(ff.env, eval_config)
    assert eval_env.par_env.domain == make_env(ff.env, {"composition_weights": "uniform"}).par_env.domain
    plain = base()
    plain.validate()
    assert "composition_weights" not in plain.env_config
    assert "composition_weights" not in (plain.get_evaluation_config_object().env_config or {})
    # An explicit value is kept for training.
    own = base().environment(ENV, env_config={"composition_weights": "uniform"}).flicker_fusion(enabled=True)
    own.validate()
    assert own.env_config["composition_weights"] == "uniform"


def test_bad_composition_weights_names_option_and_allowed() -> None:
    cfg = base().environment(ENV, env_config={"composition_weights": "ff"})
    check_raises(cfg, "composition_weights='ff'", "'uniform'", "'flicker_fusion'")


def test_ff_spec_and_evaluation_dropout_follow_env_and_domain() -> None:
    cfg = base().flicker_fusion(enabled=True, mode="uniform", train_draw="step")
    spec = cfg.flicker_fusion_spec()
    assert (spec.type_caps, spec.n_train, spec.mode, spec.train_draw) == ((7, 7), (4, 4), "uniform", "step")

    def intra_max(domain: str) -> list[int]:
        env = make_env(cfg.env, {**cfg.env_config, "domain": domain})
        return cfg.evaluation_obs_transform(env).layout.intra_max.tolist()

    assert intra_max("in_domain") == [1, 1] and spec.count_caps[0] == {1: (0, 0), 2: (0, 1), 3: (1, 1)}
    assert intra_max("ood1") == [2, 0]
    assert intra_max("ood2") == [0, 2]
    assert base().flicker_fusion_spec() is None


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
            rnn_input_dim=8,
            rnn_hidden_dim=8,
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
            # The learner counts its gradient updates: 8 (the default) per sampled batch.
            assert result[LEARNER_RESULTS][ALL_MODULES][NUM_UPDATES] == 8, it
            prev = now
        assert copies == iterations // freq
    finally:
        algo.stop()


def test_env_ids_survive_ray_shutdown(ray_session) -> None:
    """After ray.shutdown() the mpev2 ids are registered again on use. Must stay last: it ends the ray session."""
    assert ray.is_initialized()
    ray.shutdown()
    base().validate()


# ---------------------------------------------------------------------------- values RLlib would drop or accept
@pytest.mark.parametrize(
    ("setter", "field"),
    [
        (lambda c: c.training(lr=-1), "lr"),
        (lambda c: c.training(rnn_hidden_dim=-1), "rnn_hidden_dim"),
        (lambda c: c.training(train_batch_size=-1), "train_batch_size"),
        (lambda c: c.debugging(seed=-1), "seed"),
    ],
)
def test_minus_one_is_refused_not_replaced_by_the_default(setter: Any, field: str) -> None:
    """RLlib's config copy drops values equal to its DEPRECATED_VALUE (-1): building must refuse them."""
    cfg = setter(base())
    assert cfg.get_state()[field] == -1, "the copy keeps the user's -1"
    with pytest.raises(ValueError, match=rf"QMIXConfig\.{field}.*-1"):
        cfg.build_algo()


@pytest.mark.parametrize(
    ("kwargs", "field", "words"),
    [
        ({"lr": float("nan")}, "lr", "positive number"),
        ({"lr": float("inf")}, "lr", "positive number"),
        ({"grad_clip": float("nan")}, "grad_clip", "positive number"),
        ({"rmsprop_eps": -1e-5}, "rmsprop_eps", "positive number"),
        ({"rmsprop_alpha": 1.5}, "rmsprop_alpha", "(0, 1]"),
        ({"gamma": float("nan")}, "gamma", "[0, 1]"),
        ({"double_q": "no"}, "double_q", "bool"),
        ({"bootstrap_truncation": "false"}, "bootstrap_truncation", "bool"),
        ({"bootstrap_truncation": 0}, "bootstrap_truncation", "bool"),
        ({"overlap_sampling": 1}, "overlap_sampling", "bool"),
        ({"store_buffer_in_checkpoints": "yes"}, "store_buffer_in_checkpoints", "bool"),
    ],
)
def test_nan_negative_and_wrong_types_name_the_field(kwargs: dict, field: str, words: str) -> None:
    check_raises(base().training(**kwargs), f"QMIXConfig.{field}", words)


def test_replay_smaller_than_a_batch_is_refused() -> None:
    cfg = base().training(replay_buffer_config={"capacity": 4}, train_batch_size=8)
    check_raises(cfg, "capacity']=4", "train_batch_size=8", "no update")


@pytest.mark.parametrize("ff", [False, True])
def test_runner_pipeline_has_no_time_rank_piece_and_samples(ff: bool) -> None:
    """The env runner acts on obs without a time axis (no AddTimeDimToBatchAndZeroPad) and its
    actions reach the env as scalars."""
    from ray.rllib.env.multi_agent_env_runner import MultiAgentEnvRunner

    cfg = QMIXConfig().environment(ENV).env_runners(num_env_runners=0, num_envs_per_env_runner=2)
    cfg = cfg.training(rnn_input_dim=8, rnn_hidden_dim=8).flicker_fusion(enabled=ff)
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
