"""FlickerFusionSpec: one object for the dropout's facts, built once, stored with checkpoints."""

from __future__ import annotations

import json
from pathlib import Path

import mpev2
import numpy as np
import pytest
import torch

from rllib_ff.checkpoints import load_trained_agent
from rllib_ff.connectors import DropoutLayout
from rllib_ff.contract import check_n_train, inspect_env, resolve_n_train
from rllib_ff.experiment import build_config
from rllib_ff.flicker_fusion import MODEL_CONFIG_KEY, FlickerFusionSpec
from rllib_ff.modules import QMIXAgentModule

ROOT = Path(__file__).resolve().parents[1]
#: Checkpoints committed with the evidence run, written before the spec was stored in the module.
LEGACY = ROOT / "results" / "evidence" / "runs" / "spread"
TINY = {"rnn_input_dim": 8, "rnn_hidden_dim": 8, "mixing_embed_dim": 4, "hypernet_embed_dim": 8}


def test_spec_from_the_config_follows_the_env() -> None:
    spec = build_config("adversary", "ff_mlp", overrides=TINY).flicker_fusion_spec()
    env = mpev2.MPEv2Env({"env": "adversary"})
    caps = [dict(t) if t is not None else None for t in mpev2.domains.ff_count_caps("adversary").values()]
    assert spec.type_caps == inspect_env(env).type_caps
    assert spec.n_train == tuple(mpev2.n_train("adversary").values())
    assert list(spec.count_caps) == caps and spec.count_caps[2] is None  # targets are never dropped
    assert (spec.mode, spec.train_draw) == ("domain_aware", "episode")
    assert build_config("adversary", "qmix_mlp", overrides=TINY).flicker_fusion_spec() is None


def test_spec_round_trips_through_plain_json() -> None:
    spec = build_config("adversary", "ff_attention_noda", overrides=TINY).flicker_fusion_spec()
    assert spec.mode == "uniform"
    data = json.loads(json.dumps(spec.to_dict()))
    assert FlickerFusionSpec.from_dict(data) == spec


@pytest.mark.parametrize("method", ["ff_mlp", "qmix_mlp"])
def test_the_agent_module_carries_the_spec(method: str) -> None:
    cfg = build_config("spread", method, overrides=TINY)
    model_config = cfg.agent_model_config()
    spec = cfg.flicker_fusion_spec()
    assert model_config[MODEL_CONFIG_KEY] == (None if spec is None else spec.to_dict())
    module = cfg.get_multi_rl_module_spec(inference_only=True).build()["agent"]
    assert FlickerFusionSpec.from_model_config(module.model_config) == spec


def test_one_rule_for_n_train_everywhere() -> None:
    caps = (7, 7)
    rule = r"n_train.* must satisfy 1 <= n_train\[l\] <= type_caps\[l\] = \[7, 7\]"
    for bad in ((0, 4), (4, 8)):
        with pytest.raises(ValueError, match=rule):
            check_n_train(bad, caps)
        with pytest.raises(ValueError, match=rule):
            resolve_n_train(bad, caps, ("agent", "target"))
        with pytest.raises(ValueError, match=rule):
            DropoutLayout(caps, bad)
        with pytest.raises(ValueError, match=rule):
            FlickerFusionSpec(type_caps=caps, n_train=bad)
        env = mpev2.MPEv2Env({"env": "spread"})
        space, act = env.observation_spaces["agent_0"], env.action_spaces["agent_0"]
        with pytest.raises(ValueError, match=rule):
            QMIXAgentModule(
                observation_space=space,
                action_space=act,
                model_config={"type_caps": list(caps), "n_train": list(bad), "rnn_hidden_dim": 4},
            )
    assert check_n_train((1, 7), caps) == (1, 7)


@pytest.mark.parametrize(("domain", "intra"), [("in_domain", [1, 1]), ("ood1", [2, 0]), ("ood2", [0, 2])])
def test_evaluation_transform_reads_the_evaluated_env(domain: str, intra: list[int]) -> None:
    spec = build_config("spread", "ff_mlp_noda", overrides=TINY).flicker_fusion_spec()
    transform = spec.obs_transform(mpev2.MPEv2Env({"env": "spread", "domain": domain}))
    assert transform.layout.intra_max.tolist() == intra and transform.layout.mode == "uniform"
    assert spec.obs_transform().layout.intra_max.tolist() == [0, 0]  # no env: nothing added


@pytest.mark.skipif(not LEGACY.is_dir(), reason="the committed evidence checkpoints are not in this checkout")
def test_checkpoints_written_before_the_spec_was_stored_still_evaluate_with_it() -> None:
    ff = load_trained_agent(LEGACY / "ff_mlp" / "seed0" / "checkpoint")
    assert MODEL_CONFIG_KEY not in ff.module.model_config  # a legacy checkpoint
    assert ff.flicker_fusion == build_config("spread", "ff_mlp").flicker_fusion_spec()
    plain = load_trained_agent(LEGACY / "qmix_mlp" / "seed0" / "checkpoint")
    assert plain.flicker_fusion is None and plain.env == "mpev2/spread"
    # And it still acts: one greedy step on an OOD observation batch.
    env = mpev2.MPEv2Env({"env": "spread", "domain": "ood2"})
    obs, _ = env.reset(seed=0)
    stacked = {k: np.stack([o[k] for o in obs.values()]) for k in next(iter(obs.values()))}
    stacked = ff.flicker_fusion.obs_transform(env)(stacked, np.random.default_rng(0))
    from rllib_ff.rollout import RecurrentModulePolicy

    actions = RecurrentModulePolicy(ff.module).act(list(obs), stacked)
    assert len(actions) == len(obs) and all(0 <= a < 5 for a in actions)


def test_noda_mlp_reads_the_extra_entities_its_uniform_count_keeps() -> None:
    """The "without DA" MLP reads every capacity row (the reference's no-DA input width): out of
    domain the rows past ``n_train`` that its uniform count keeps reach the network's input; the
    domain-aware MLP reads ``n_train`` rows, and its rule never keeps more."""
    noda = build_config("spread", "ff_mlp_noda", overrides=TINY)
    spec = noda.flicker_fusion_spec()
    assert spec.mlp_rows == spec.type_caps == (7, 7) and spec.n_train == (4, 4)
    assert build_config("spread", "ff_mlp", overrides=TINY).flicker_fusion_spec().mlp_rows == (4, 4)
    module = noda.get_multi_rl_module_spec(inference_only=True).build()["agent"]
    assert module.mlp_rows == [7, 7]
    env = mpev2.MPEv2Env({"env": "spread", "domain": "ood2", "evaluation": True})
    transform = spec.obs_transform(env)
    beyond = 0
    for seed in range(20):
        obs, _ = env.reset(seed=seed)
        transform.start_episode()
        stacked = {k: np.stack([o[k] for o in obs.values()]) for k in next(iter(obs.values()))}
        kept = transform(stacked, np.random.default_rng(seed))
        # Rows 4..6 of the target block (rows 11..13): kept targets past n_train.
        beyond += int(kept["entity_mask"][:, 11:].sum())
        prepared = module.nets["encoder"].prepare(
            torch.as_tensor(kept["entities"]),
            torch.as_tensor(kept["entity_mask"]) != 0,
            torch.as_tensor(kept["last_action"]),
        )
        n_f = kept["entities"].shape[-1]
        target_rows = prepared[:, 11 * n_f : 14 * n_f]
        assert bool((target_rows.abs().sum(-1) > 0).eq(torch.as_tensor(kept["entity_mask"][:, 11:].sum(-1) > 0)).all())
    assert beyond > 0  # the check has teeth: some kept targets lie past n_train
