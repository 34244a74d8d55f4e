"""The ``absent_agents`` rules: "masked" (absent agents contribute nothing) and "reference" (every
agent slot runs from the episode's start on zero observations, as the reference's QMIX-MLP)."""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

from typing import Any

import numpy as np
import pytest
import torch
from conftest import TINY_OVERRIDES
from ray.rllib.core.columns import Columns

from rllib_ff.connectors.entry_state import EntryState
from rllib_ff.experiment import build_config
from rllib_ff.modules import HIDDEN_STATE, QF_PREDS
from rllib_ff.modules.absent_agents import entry_state
from rllib_ff.qmix.constants import AGENT_MODULE
from rllib_ff.qmix.episodes import EpisodeCols as C
from rllib_ff.qmix.episodes import episode_to_arrays
from rllib_ff.qmix.replay import stack_episodes
from rllib_ff.qmix.torch.qmix_torch_learner import every_slot

TINY = {**TINY_OVERRIDES, "epsilon": [[0, 1.0]]}


def config(rule: str, method: str = "qmix_mlp", **overrides: Any):
    cfg = build_config("spread", method, seed=0, overrides={**TINY, "absent_agents": rule, **overrides})
    cfg.env_runners(num_env_runners=0)
    return cfg


def agent_module(rule: str):
    torch.manual_seed(0)
    return config(rule).get_multi_rl_module_spec(inference_only=True).build()[AGENT_MODULE]


def test_entry_state_by_hand() -> None:
    masked, ref = agent_module("masked"), agent_module("reference")
    zero = torch.zeros(ref.hidden_dim)
    assert torch.equal(entry_state(masked, 17)[HIDDEN_STATE], zero)
    assert torch.equal(entry_state(ref, 0)[HIDDEN_STATE], zero)
    # Three GRU steps on the zero observation's encoding (the MLP's relu(fc bias)).
    x = torch.relu(ref.nets["encoder"].fc.bias)[None]
    h = zero[None]
    for _ in range(3):
        h = ref.nets["gru"](x, h)
    torch.testing.assert_close(entry_state(ref, 3)[HIDDEN_STATE], h[0])
    assert not torch.allclose(h[0], zero)


def test_reference_rule_needs_the_mlp_backbone() -> None:
    with pytest.raises(ValueError, match=r"absent_agents='reference'.*backbone='mlp'.*allowed with attention"):
        config("reference", "qmix_attention").validate()
    with pytest.raises(
        ValueError, match=r"absent_agents='sometimes' is not allowed; allowed: \['masked', 'reference'\]"
    ):
        config("sometimes").validate()
    assert config("reference").agent_model_config()["absent_agents"] == "reference"


@pytest.fixture(scope="module")
def ood1_episodes() -> dict[str, Any]:
    """A sampled Spread OOD1 episode per rule (agents enter mid-episode), with the runner's module."""
    out = {}
    for rule in ("masked", "reference"):
        from ray.rllib.env.multi_agent_env_runner import MultiAgentEnvRunner

        cfg = config(rule)
        cfg.environment(env_config={**cfg.env_config, "domain": "ood1"})
        runner = MultiAgentEnvRunner(config=cfg)
        try:
            assert any(isinstance(c, EntryState) for c in runner._env_to_module.connectors) == (rule == "reference")
            episodes = runner.sample(num_episodes=1, explore=False)
            out[rule] = (episodes[0], runner.module[AGENT_MODULE], cfg)
        finally:
            runner.stop()
    return out


@pytest.mark.parametrize("rule", ["masked", "reference"])
def test_runner_starts_an_entering_agent_from_the_rules_entry_state(ood1_episodes, rule: str) -> None:
    """The first state an entering agent's GRU produced on the runner is the GRU step from the
    rule's entry state on its first observation (reference: not from zero)."""
    episode, module, _ = ood1_episodes[rule]
    entering = [(aid, sa) for aid, sa in episode.agent_episodes.items() if episode.env_t_to_agent_t[aid].data[0] == "S"]
    assert entering, "the OOD1 episode must have an agent entering mid-episode"
    for aid, sa in entering:
        t_enter = next(t for t, j in enumerate(episode.env_t_to_agent_t[aid].data) if j != "S")
        obs = sa.get_observations(0)
        batch = {
            Columns.OBS: {k: torch.as_tensor(np.asarray(v))[None, None] for k, v in obs.items()},
            Columns.STATE_IN: {HIDDEN_STATE: entry_state(module, t_enter)[HIDDEN_STATE][None]},
        }
        with torch.no_grad():
            expected = module.compute_q_values(batch)[Columns.STATE_OUT][HIDDEN_STATE][0]
        got = torch.as_tensor(sa.get_extra_model_outputs(Columns.STATE_OUT, 0)[HIDDEN_STATE])
        torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)
        if rule == "reference":
            zero_start = {**batch, Columns.STATE_IN: {HIDDEN_STATE: torch.zeros(1, module.hidden_dim)}}
            with torch.no_grad():
                other = module.compute_q_values(zero_start)[Columns.STATE_OUT][HIDDEN_STATE][0]
            assert not torch.allclose(got, other, atol=1e-4)


def test_learner_reference_rule_unrolls_every_slot_from_the_start(ood1_episodes) -> None:
    """Under "reference" the learner's Q of an entering agent at its entry step is the runner's
    (its slot's GRU ran on zero observations from step 0)."""
    episode, runner_module, cfg = ood1_episodes["reference"]
    arrays = episode_to_arrays(episode, agent_ids=cfg.env_info().agent_ids)
    learner = cfg.build_learner()
    learner.module[AGENT_MODULE].set_state(runner_module.get_state())
    b = learner._tensors(stack_episodes([arrays]))
    n = cfg.env_info().n_agents
    full = every_slot(b, n)
    assert full[C.PRESENT].shape[2] == n and bool(full[C.ACTIVE].all())
    q, _ = learner._agent_q_pair(full)
    present = arrays[C.PRESENT]
    for k in range(present.shape[1]):
        steps = np.flatnonzero(present[:, k])
        if len(steps) and steps[0] > 0:
            t = int(steps[0])
            obs = {
                "entities": torch.as_tensor(arrays[C.OBS_ENTITIES][t, k])[None, None],
                "entity_mask": torch.as_tensor(arrays[C.OBS_ENTITY_MASK][t, k])[None, None],
                "last_action": torch.as_tensor(arrays[C.OBS_LAST_ACTION][t, k])[None, None],
            }
            batch = {
                Columns.OBS: obs,
                Columns.STATE_IN: {HIDDEN_STATE: entry_state(runner_module, t)[HIDDEN_STATE][None]},
            }
            with torch.no_grad():
                expected = runner_module.compute_q_values(batch)[QF_PREDS][0, 0]
            torch.testing.assert_close(q[0, t, k].detach(), expected, rtol=1e-4, atol=1e-5)
            break
    else:
        pytest.fail("no agent entered mid-episode")


@pytest.mark.parametrize("rule", ["masked", "reference"])
def test_evaluation_rollout_starts_entering_agents_like_the_runner(rule: str) -> None:
    """rllib_ff.rollout's policy (evaluation) starts an agent first seen at step t from the rule's
    entry state, as the training runners do."""
    from rllib_ff.rollout import RecurrentModulePolicy

    module = agent_module(rule)
    policy = RecurrentModulePolicy(module)
    policy.start_episode()
    space = module.observation_space
    rng = np.random.default_rng(0)

    def obs(n: int) -> dict[str, np.ndarray]:
        return {k: rng.normal(size=(n, *space[k].shape)).astype(space[k].dtype) for k in space.spaces}

    policy.act(["agent_0"], obs(1))
    policy.act(["agent_0"], obs(1))
    step2 = obs(2)
    policy.act(["agent_0", "agent_1"], step2)  # agent_1 enters at step 2
    one = {k: torch.as_tensor(v[1:2])[:, None] for k, v in step2.items()}
    start = entry_state(module, 2)[HIDDEN_STATE][None]
    with torch.no_grad():
        expected = module.compute_q_values({Columns.OBS: one, Columns.STATE_IN: {HIDDEN_STATE: start}})
    torch.testing.assert_close(policy._state["agent_1"][HIDDEN_STATE], expected[Columns.STATE_OUT][HIDDEN_STATE][0])
