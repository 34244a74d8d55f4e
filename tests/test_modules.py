"""Unit tests of the QMIX agent RLModule (MLP / attention) and the mixers (QMIX, VDN)."""

from __future__ import annotations

import functools
from typing import Any

import gymnasium as gym
import mpev2
import numpy as np
import pytest
import torch
from mpev2 import Keys
from ray.rllib.core.columns import Columns
from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
from ray.rllib.core.rl_module.rl_module import RLModuleSpec

from rllib_ff.modules import (
    HIDDEN_STATE,
    QF_PREDS,
    RESETS,
    MixerModule,
    QMIXAgentModule,
    QMixer,
    VDNMixer,
    state_features,
)

N_ACTIONS = 5
HIDDEN = 16


@functools.cache
def env_spaces(env: str = "spread", max_entities: int | None = None) -> tuple[gym.spaces.Dict, gym.Space, list, list]:
    pz = mpev2.parallel_env(env, max_entities=max_entities)
    caps = [pz.capacity[t] for t in mpev2.ENTITY_TYPES[env]]
    n_train = [mpev2.n_train(env)[t] for t in mpev2.ENTITY_TYPES[env]]
    return pz.observation_space("agent_0"), pz.action_space("agent_0"), caps, n_train


def build_agent(backbone: str = "mlp", env: str = "spread", max_entities: int | None = None, **overrides: Any):
    obs_space, act_space, caps, n_train = env_spaces(env, max_entities)
    cfg = {
        "backbone": backbone,
        "rnn_input_dim": HIDDEN,
        "rnn_hidden_dim": HIDDEN,
        "attn_embed_dim": HIDDEN,
        "type_caps": caps,
        "n_train": n_train,
        "n_heads": 2,
    }
    cfg.update(overrides)
    return RLModuleSpec(
        module_class=QMIXAgentModule, observation_space=obs_space, action_space=act_space, model_config=cfg
    ).build()


def random_obs(module: QMIXAgentModule, b: int, t: int, *, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random contract-shaped observations ``[B, T, ...]`` (row 0 always present)."""
    g = torch.Generator().manual_seed(seed)
    e, f = module.observation_space[Keys.ENTITIES].shape
    mask = (torch.rand(b, t, e, generator=g) < 0.6).to(torch.int8)
    mask[..., 0] = 1
    entities = torch.randn(b, t, e, f, generator=g) * mask.unsqueeze(-1)
    last_action = torch.nn.functional.one_hot(torch.randint(0, N_ACTIONS, (b, t), generator=g), N_ACTIONS).float()
    # Every row's last action, -1 (none) on some; the own row's is last_action's.
    row_actions = torch.randint(-1, N_ACTIONS, (b, t, e), generator=g).to(torch.int8)
    row_actions[..., 0] = last_action.argmax(-1).to(torch.int8)
    return {
        Keys.ENTITIES: entities,
        Keys.ENTITY_TYPE: torch.zeros(b, t, e, dtype=torch.int8),
        Keys.ENTITY_MASK: mask,
        Keys.LAST_ACTION: last_action,
        Keys.ENTITY_LAST_ACTION: row_actions,
        Keys.STATE: torch.randn(b, t, e, f, generator=g),
        Keys.STATE_MASK: torch.ones(b, t, e, dtype=torch.int8),
        Keys.STATE_LAST_ACTION: torch.randint(-1, N_ACTIONS, (b, t, e), generator=g).to(torch.int8),
    }


def q_values(module: QMIXAgentModule, obs: dict, h: torch.Tensor | None = None, **extra: Any) -> torch.Tensor:
    batch = {Columns.OBS: obs, **extra}
    if h is not None:
        batch[Columns.STATE_IN] = {HIDDEN_STATE: h}
    with torch.no_grad():
        return module.compute_q_values(batch)[QF_PREDS]


def mixers(n: int, s: int) -> dict[str, torch.nn.Module]:
    torch.manual_seed(0)
    return {
        "qmix-abs": QMixer(n, s, embed_dim=8, hypernet_embed=16, activation="abs"),
        "qmix-softmax": QMixer(n, s, embed_dim=8, hypernet_embed=16, activation="softmax"),
        "vdn": VDNMixer(),
    }


# ---------------------------------------------------------------------------- mixers
@pytest.mark.parametrize("activation", ["abs", "softmax"])
def test_qmixer_monotonic(activation: str) -> None:
    torch.manual_seed(1)
    n, s = 4, 12
    mixer = QMixer(n, s, embed_dim=8, hypernet_embed=16, activation=activation)
    q = torch.randn(6, 5, n, requires_grad=True)
    state = torch.randn(6, 5, s) * 3
    mask = torch.rand(6, 5, n) < 0.7
    q_tot = mixer(q, state, mask)
    assert q_tot.shape == (6, 5)
    (grad,) = torch.autograd.grad(q_tot.sum(), q)  # each q_tot depends only on its own step's q
    assert (grad >= 0).all()
    assert (grad[~mask] == 0).all()
    with torch.no_grad():
        for i in range(n):
            bumped = q.detach().clone()
            bumped[..., i] += 0.5
            assert (mixer(bumped, state, mask) >= q_tot - 1e-6).all()


@pytest.mark.parametrize("name", ["qmix-abs", "qmix-softmax", "vdn"])
def test_absent_agent_has_no_effect(name: str) -> None:
    n, s = 4, 12
    mixer = mixers(n, s)[name]
    torch.manual_seed(2)
    q = torch.randn(3, 7, n)
    state = torch.randn(3, 7, s)
    mask = torch.ones(3, 7, n, dtype=torch.bool)
    mask[..., 2] = False
    mask[0, :, 0] = False
    ref = mixer(q, state, mask)
    wild = q.clone()
    wild[..., 2] = 1e6
    wild[0, :, 0] = -1e6
    assert torch.equal(mixer(wild, state, mask), ref)
    if name == "vdn":
        assert torch.allclose(ref, (q * mask).sum(-1))


@pytest.mark.parametrize("name", ["qmix-abs", "qmix-softmax", "vdn"])
def test_all_absent_step_is_finite(name: str) -> None:
    n, s = 3, 6
    mixer = mixers(n, s)[name]
    q = torch.randn(2, 4, n, requires_grad=True)
    state = torch.randn(2, 4, s)
    mask = torch.zeros(2, 4, n, dtype=torch.bool)
    mask[0, 1] = True
    q_tot = mixer(q, state, mask)
    assert torch.isfinite(q_tot).all()
    q_tot.sum().backward()
    assert torch.isfinite(q.grad).all()
    params = list(mixer.parameters())
    assert all(torch.isfinite(p.grad).all() for p in params)


def test_state_features_masks_and_flattens() -> None:
    state = torch.randn(2, 3, 5, 4)
    mask = torch.tensor([1, 0, 1, 0, 0], dtype=torch.int8).expand(2, 3, 5)
    out = state_features(state, mask)
    assert out.shape == (2, 3, 20)
    assert torch.equal(out.reshape(2, 3, 5, 4)[..., 1, :], torch.zeros(2, 3, 4))
    assert torch.equal(out.reshape(2, 3, 5, 4)[..., 0, :], state[..., 0, :])


def test_mixer_module_builds_learner_only_and_targets() -> None:
    obs_space, act_space, _, _ = env_spaces()
    e, f = obs_space[Keys.STATE].shape
    agent_cfg = {"backbone": "mlp", "rnn_hidden_dim": HIDDEN, "type_caps": [7, 7], "n_train": [4, 4]}
    spec = MultiRLModuleSpec(
        rl_module_specs={
            "agent": RLModuleSpec(
                module_class=QMIXAgentModule,
                observation_space=obs_space,
                action_space=act_space,
                model_config=agent_cfg,
            ),
            "mixer": RLModuleSpec(
                module_class=MixerModule,
                observation_space=obs_space,
                action_space=act_space,
                learner_only=True,
                model_config={"mixer": "qmix", "n_agents": 7, "state_dim": e * f, "mixing_embed_dim": 8},
            ),
        }
    )
    multi = spec.build()
    mod = multi["mixer"]
    assert mod.has_parameters and not mod.is_stateful()
    mod.make_target_networks()
    q = torch.randn(2, 3, 7)
    st = state_features(torch.randn(2, 3, e, f), torch.ones(2, 3, e))
    mask = torch.rand(2, 3, 7) < 0.5
    assert torch.equal(mod.mix(q, st, mask), mod.mix_target(q, st, mask))
    before = mod.mix_target(q, st, mask)
    with torch.no_grad():
        for p in mod.mixer.parameters():
            p.add_(0.3)
    assert torch.equal(mod.mix_target(q, st, mask), before)
    assert not torch.equal(mod.mix(q, st, mask), before)
    assert len(mod.get_target_network_pairs()) == 1
    with pytest.raises(NotImplementedError):
        mod.forward_inference({})

    vdn = RLModuleSpec(
        module_class=MixerModule, observation_space=obs_space, action_space=act_space, model_config={"mixer": "vdn"}
    ).build()
    assert not vdn.has_parameters
    vdn.make_target_networks()
    assert torch.equal(vdn.mix_target(q, st, mask), (q * mask).sum(-1))


@pytest.mark.parametrize(
    ("cfg", "key"),
    [
        ({"mixer": "qmx"}, "mixer"),
        ({"mixer": "qmix", "state_dim": 8}, "n_agents"),
        ({"mixer": "qmix", "n_agents": 3}, "state_dim"),
        ({"mixer": "qmix", "n_agents": 3, "state_dim": 0}, "state_dim"),
        ({"mixer": "qmix", "n_agents": 3, "state_dim": 8, "mixing_embed_dim": 2.5}, "mixing_embed_dim"),
        ({"mixer": "qmix", "n_agents": 3, "state_dim": 8, "hypernet_embed_dim": -1}, "hypernet_embed_dim"),
        ({"mixer": "qmix", "n_agents": 3, "state_dim": 8, "hypernet_activation": "relu"}, "hypernet_activation"),
    ],
)
def test_mixer_module_bad_config(cfg: dict, key: str) -> None:
    obs_space, act_space, _, _ = env_spaces()
    spec = RLModuleSpec(module_class=MixerModule, observation_space=obs_space, action_space=act_space, model_config=cfg)
    with pytest.raises(ValueError, match=key):
        spec.build()


# ---------------------------------------------------------------------------- agent module
@pytest.mark.parametrize("backbone", ["mlp", "attention"])
def test_agent_shapes_and_runner_forward(backbone: str) -> None:
    module = build_agent(backbone)
    assert module.is_stateful()
    init = module.get_initial_state()
    assert set(init) == {HIDDEN_STATE} and init[HIDDEN_STATE].shape == (HIDDEN,)
    b, t = 3, 9
    out = module.compute_q_values({Columns.OBS: random_obs(module, b, t)})
    assert out[QF_PREDS].shape == (b, t, N_ACTIONS)
    assert out[Columns.STATE_OUT][HIDDEN_STATE].shape == (b, HIDDEN)
    assert module.forward_train({Columns.OBS: random_obs(module, b, t)})[QF_PREDS].shape == (b, t, N_ACTIONS)

    # Runner-shaped: obs [B, 1, ...], STATE_IN [B, H]; actions keep the time axis, state_out not.
    obs = random_obs(module, 4, 1, seed=3)
    h = torch.randn(4, HIDDEN)
    for fwd in (module.forward_inference, module.forward_exploration):
        res = fwd({Columns.OBS: obs, Columns.STATE_IN: {HIDDEN_STATE: h}})
        assert res[Columns.ACTIONS].shape == (4, 1) and res[Columns.ACTIONS].dtype == torch.int64
        assert res[Columns.STATE_OUT][HIDDEN_STATE].shape == (4, HIDDEN)
        # What RLlib's RemoveSingleTsTimeRankFromBatch does to each per-agent item:
        assert np.squeeze(res[Columns.ACTIONS].numpy()[0], axis=0).shape == ()
    greedy = q_values(module, obs, h).argmax(-1)
    assert torch.equal(
        module.forward_inference({Columns.OBS: obs, Columns.STATE_IN: {HIDDEN_STATE: h}})[Columns.ACTIONS], greedy
    )
    # QMIX's runners drop RLlib's time-rank piece: obs [B, ...] give actions [B], the same ones.
    flat = {k: v[:, 0] for k, v in obs.items()}
    for fwd in (module.forward_inference, module.forward_exploration):
        res = fwd({Columns.OBS: flat, Columns.STATE_IN: {HIDDEN_STATE: h}})
        assert res[Columns.ACTIONS].shape == (4,) and res[Columns.STATE_OUT][HIDDEN_STATE].shape == (4, HIDDEN)
    assert torch.equal(
        module.forward_inference({Columns.OBS: flat, Columns.STATE_IN: {HIDDEN_STATE: h}})[Columns.ACTIONS],
        greedy[:, 0],
    )


@pytest.mark.parametrize("backbone", ["mlp", "attention"])
def test_resets_reinitialise_state(backbone: str) -> None:
    module = build_agent(backbone)
    obs = random_obs(module, 2, 7, seed=4)
    h = torch.randn(2, HIDDEN)
    resets = torch.zeros(2, 7, dtype=torch.bool)
    resets[:, 3] = True
    with_reset = q_values(module, obs, h, **{RESETS: resets})
    no_reset = q_values(module, obs, h)
    fresh = q_values(module, {k: v[:, 3:] for k, v in obs.items()})
    assert torch.allclose(with_reset[:, :3], no_reset[:, :3])
    assert torch.allclose(with_reset[:, 3:], fresh, atol=1e-6)
    assert not torch.allclose(no_reset[:, 3:], fresh, atol=1e-4)
    # A reset at t=0 ignores STATE_IN.
    resets0 = torch.zeros(2, 7, dtype=torch.bool)
    resets0[:, 0] = True
    assert torch.allclose(q_values(module, obs, h, **{RESETS: resets0}), q_values(module, obs), atol=1e-6)


def test_epsilon_greedy() -> None:
    module = build_agent("mlp")
    assert isinstance(module.epsilon, float) and module.epsilon == 0.0
    assert not any("epsilon" in k for k in module.state_dict())
    n = 4000
    obs = random_obs(module, n, 1, seed=5)
    batch = {Columns.OBS: obs, Columns.STATE_IN: {HIDDEN_STATE: torch.zeros(n, HIDDEN)}}
    greedy = q_values(module, obs).argmax(-1)
    assert torch.equal(module.forward_exploration(batch)[Columns.ACTIONS], greedy)
    module.epsilon = 1.0
    module.set_state(module.get_state())  # weight sync leaves epsilon alone
    assert module.epsilon == 1.0
    torch.manual_seed(0)
    counts = torch.bincount(module.forward_exploration(batch)[Columns.ACTIONS].flatten(), minlength=N_ACTIONS)
    freq = counts.float() / n
    assert freq.shape == (N_ACTIONS,) and ((freq - 0.2).abs() < 0.04).all(), freq


def test_attention_params_independent_of_entities_and_mask() -> None:
    small = build_agent("attention")
    big = build_agent("attention", max_entities=10)
    assert big.observation_space[Keys.ENTITIES].shape[0] != small.observation_space[Keys.ENTITIES].shape[0]
    n_small = sum(p.numel() for p in small.parameters())
    assert n_small == sum(p.numel() for p in big.parameters())
    # The same weights run on the larger observation.
    big.set_state(small.get_state())
    assert q_values(big, random_obs(big, 2, 3)).shape == (2, 3, N_ACTIONS)

    obs = random_obs(small, 3, 4, seed=6)
    mask = obs[Keys.ENTITY_MASK]
    mask[..., 5] = 0
    mask[..., 9] = 1
    ref = q_values(small, obs)
    changed = {k: v.clone() for k, v in obs.items()}
    changed[Keys.ENTITIES][..., 5, :] = 123.0
    assert torch.allclose(q_values(small, changed), ref, atol=1e-6)
    changed[Keys.ENTITIES][..., 9, :] += 1.0  # a present row does matter
    assert not torch.allclose(q_values(small, changed), ref, atol=1e-4)
    # A fully masked observation (learner padding) still gives finite Qs.
    pad = {k: torch.zeros_like(v) for k, v in obs.items()}
    assert torch.isfinite(q_values(small, pad)).all()


def test_mlp_reads_only_first_n_train_rows() -> None:
    module = build_agent("mlp")  # caps [7, 7], n_train [4, 4], no mlp_rows: n_train rows
    assert module.mlp_rows == [4, 4]
    obs = random_obs(module, 2, 3, seed=7)
    obs[Keys.ENTITY_MASK][:] = 1
    ref = q_values(module, obs)
    for row in (4, 6, 7 + 4, 13):  # beyond n_train in the agent and target blocks
        changed = {k: v.clone() for k, v in obs.items()}
        changed[Keys.ENTITIES][..., row, :] += 5.0
        assert torch.equal(q_values(module, changed), ref), row
    for row in (1, 3, 7, 10):  # within n_train
        changed = {k: v.clone() for k, v in obs.items()}
        changed[Keys.ENTITIES][..., row, :] += 5.0
        assert not torch.allclose(q_values(module, changed), ref), row
    # A masked row within n_train is read as zeros.
    masked = {k: v.clone() for k, v in obs.items()}
    masked[Keys.ENTITY_MASK][..., 2] = 0
    zeroed = {k: v.clone() for k, v in masked.items()}
    zeroed[Keys.ENTITIES][..., 2, :] = 0.0
    assert torch.equal(q_values(module, masked), q_values(module, zeroed))


def test_mlp_with_four_types() -> None:
    module = build_agent("mlp", env="adversary")
    obs = random_obs(module, 2, 3)
    assert q_values(module, obs).shape == (2, 3, N_ACTIONS)


@pytest.mark.parametrize("backbone", ["mlp", "attention"])
def test_target_networks(backbone: str) -> None:
    module = build_agent(backbone)
    with pytest.raises(RuntimeError, match="make_target_networks"):
        module.forward_target({Columns.OBS: random_obs(module, 1, 1)})
    module.make_target_networks()
    pairs = module.get_target_network_pairs()
    assert len(pairs) == 3
    assert all(not p.requires_grad for _, tgt in pairs for p in tgt.parameters())
    obs = random_obs(module, 2, 5, seed=8)
    h = torch.randn(2, HIDDEN)
    batch = {Columns.OBS: obs, Columns.STATE_IN: {HIDDEN_STATE: h}}
    target_q = module.forward_target(batch)[QF_PREDS]
    assert torch.equal(target_q, q_values(module, obs, h))
    with torch.no_grad():
        for p in module.nets.parameters():
            p.add_(0.1)
    assert torch.equal(module.forward_target(batch)[QF_PREDS], target_q)
    assert not torch.allclose(q_values(module, obs, h), target_q)

    # Weight sync to an inference-only runner module carries no target weights.
    state = module.get_state(inference_only=True)
    assert state and not any(k.startswith("_target_nets") for k in state)
    obs_space, act_space, _, _ = env_spaces()
    runner = RLModuleSpec(
        module_class=QMIXAgentModule,
        observation_space=obs_space,
        action_space=act_space,
        inference_only=True,
        model_config=module.model_config,
    ).build()
    runner.set_state(state)
    assert torch.equal(q_values(runner, obs, h), q_values(module, obs, h))


@pytest.mark.parametrize(
    ("overrides", "key"),
    [
        ({"backbone": "transformer"}, "backbone"),
        ({"rnn_input_dim": 0}, "rnn_input_dim"),
        ({"rnn_input_dim": "64"}, "rnn_input_dim"),
        ({"rnn_hidden_dim": 0}, "rnn_hidden_dim"),
        ({"rnn_hidden_dim": 2.5}, "rnn_hidden_dim"),
        ({"backbone": "attention", "attn_embed_dim": 0}, "attn_embed_dim"),
        ({"backbone": "attention", "attn_embed_dim": 10, "n_heads": 4}, "attn_embed_dim"),
        ({"mlp_rows": [8, 4]}, "mlp_rows"),
        ({"mlp_rows": [0, 4]}, "mlp_rows"),
        ({"mlp_rows": [7]}, "mlp_rows"),
        ({"type_caps": None}, "type_caps"),
        ({"type_caps": [7, 6]}, "type_caps"),
        ({"n_train": None}, "n_train"),
        ({"n_train": [4, 8]}, "n_train"),
        ({"n_train": [4]}, "n_train"),
        ({"n_train": [0, 4]}, "n_train"),
        ({"backbone": "attention", "n_heads": 3}, "n_heads"),
        ({"backbone": "attention", "n_heads": 0}, "n_heads"),
    ],
)
def test_agent_bad_config(overrides: dict, key: str) -> None:
    with pytest.raises(ValueError, match=key):
        build_agent(**overrides)


@pytest.mark.parametrize("backbone", ["mlp", "attention"])
def test_separate_widths(backbone: str) -> None:
    """fc (rnn_input_dim) -> GRU (rnn_hidden_dim) -> head; attention tokens at attn_embed_dim."""
    module = build_agent(backbone, rnn_input_dim=12, rnn_hidden_dim=20, attn_embed_dim=8)
    gru = module.nets["gru"]
    assert (gru.input_size, gru.hidden_size) == (12, 20)
    encoder = module.nets["encoder"]
    fc = encoder.fc if backbone == "mlp" else encoder.fc2
    assert module.nets["head"].in_features == 20 and fc.out_features == 12
    assert module.get_initial_state()[HIDDEN_STATE].shape == (20,)
    if backbone == "attention":
        # The reference's fc2 reads the attention output only (8), tokens are attn_embed_dim wide.
        assert encoder.embed_dim == 8 and encoder.fc1.out_features == 8 and fc.in_features == 8
    out = module.compute_q_values({Columns.OBS: random_obs(module, 2, 3)})
    assert out[QF_PREDS].shape == (2, 3, N_ACTIONS)


def test_legacy_hidden_dim_sets_every_width() -> None:
    """Checkpoints made before the widths were separate carry only ``hidden_dim``."""
    obs_space, act_space, caps, n_train = env_spaces()
    for backbone in ("mlp", "attention"):
        cfg = {"backbone": backbone, "hidden_dim": 16, "type_caps": caps, "n_train": n_train, "n_heads": 2}
        module = RLModuleSpec(
            module_class=QMIXAgentModule, observation_space=obs_space, action_space=act_space, model_config=cfg
        ).build()
        assert (module.rnn_input_dim, module.hidden_dim) == (16, 16)


def test_plain_mlp_reads_every_capacity_slot() -> None:
    """mlp_rows = type_caps (plain QMIX-MLP): every slot of every type is an input, in row order;
    absent rows are zero inputs; FlickerFusion's n_train rows give a smaller first layer."""
    plain = build_agent("mlp", mlp_rows=[7, 7])
    ff = build_agent("mlp", mlp_rows=[4, 4])
    n_features = plain.observation_space[Keys.ENTITIES].shape[1]
    assert plain.nets["encoder"].fc.in_features == 14 * n_features + N_ACTIONS
    assert ff.nets["encoder"].fc.in_features == 8 * n_features + N_ACTIONS
    assert plain.nets["encoder"].rows.tolist() == list(range(14))
    obs = random_obs(plain, 2, 3, seed=7)
    obs[Keys.ENTITY_MASK][:] = 1
    ref = q_values(plain, obs)
    for row in (4, 6, 7 + 4, 13):  # beyond n_train: plain QMIX-MLP reads them
        changed = {k: v.clone() for k, v in obs.items()}
        changed[Keys.ENTITIES][..., row, :] += 5.0
        assert not torch.allclose(q_values(plain, changed), ref, atol=1e-5), row
        # ... unless the row is absent (zero input whatever it holds).
        changed[Keys.ENTITY_MASK][..., row] = 0
        obs_absent = {k: v.clone() for k, v in obs.items()}
        obs_absent[Keys.ENTITY_MASK][..., row] = 0
        assert torch.equal(q_values(plain, changed), q_values(plain, obs_absent)), row


def reference_encoder(
    enc: Any,
    ent: torch.Tensor,
    mask: torch.Tensor,
    row_actions: torch.Tensor,
    attend: torch.Tensor | None = None,
    weights: list | None = None,
) -> torch.Tensor:
    """The attention encoder as its docstring states it (the reference code's EntityAttentionRNNAgent
    up to the GRU), written plainly: every row ++ the one-hot of its last action (zeros for -1),
    absent rows zeroed, through ``relu(fc1)``; ``q, k, v = in_trans(tokens)``; the own token's query
    against every row's key per head (scaled dot product; absent rows masked, the own row always
    present unless ``attend`` says which rows count), an all-masked softmax as 0; ``out_trans`` of
    the heads' weighted values; ``relu(fc2)``. Appends the per-head weights ``[*lead, heads, E]`` to
    ``weights`` when given."""
    e, k, heads = ent.shape[-2], enc.embed_dim, enc.n_heads
    d = k // heads
    one_hot = (
        torch.nn.functional.one_hot(row_actions.long().clamp(min=0), enc.n_actions) * (row_actions >= 0)[..., None]
    )
    x = torch.cat([ent, one_hot.to(ent.dtype)], dim=-1) * mask[..., None]
    tokens = torch.relu(enc.fc1(x)).reshape(-1, e, k)
    q, key, value = enc.in_trans(tokens).chunk(3, dim=-1)
    q = q[:, 0].reshape(-1, heads, d)
    key, value = key.reshape(-1, e, heads, d), value.reshape(-1, e, heads, d)
    scores = torch.einsum("mhd,mehd->mhe", q, key) / d**0.5
    if attend is None:
        ignore = ~mask.reshape(-1, e)
        ignore[:, 0] = False
    else:
        ignore = ~(attend & mask).reshape(-1, e)
    w = torch.softmax(scores.masked_fill(ignore[:, None], float("-inf")), -1).nan_to_num(0.0)
    if weights is not None:
        weights.append(w.reshape(*ent.shape[:-2], heads, e).detach())
    out = enc.out_trans(torch.einsum("mhe,mehd->mhd", w, value).reshape(-1, k))
    return torch.relu(enc.fc2(out)).reshape(*ent.shape[:-2], -1)


def outputs_and_grads(enc: Any, fn: Any, *args: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``fn(*args)`` and the gradients of ``enc``'s parameters of a fixed linear function of it."""
    enc.zero_grad()
    out = fn(*args)
    (out * torch.linspace(-1, 1, out.numel()).reshape(out.shape)).sum().backward()
    return out.detach(), {k: p.grad.clone() for k, p in enc.named_parameters()}


def require_native() -> Any:
    """The native attention kernel; the test fails if it cannot be built (skipped only when
    ``RLLIB_FF_NATIVE=0`` turned it off)."""
    from rllib_ff.modules import native

    if not native.ENABLED:
        pytest.skip(f"{native.ENV_VAR}=0: the native kernel is off")
    kernel = native.attend_rows()
    assert kernel is not None, "the native attention kernel did not build (see the RuntimeWarning)"
    return kernel


@pytest.fixture(params=["masked", "sorted", "native"])
def attend_path(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """The encoder's three ways through the rows: the native kernel on ragged rows, or its pure-torch
    path with one masked block (small batches, acting) or with the agent-steps sorted into blocks
    of equal attended-row counts (learner batches), here with blocks of at most 5 rows so that a
    count spans several blocks."""
    from rllib_ff.modules import attention_rows, native

    if request.param == "native":
        require_native()
    else:
        monkeypatch.setattr(native, "ENABLED", False)
    if request.param == "sorted":
        monkeypatch.setattr(attention_rows, "ATTEND_MASKED_MAX", 0)
        monkeypatch.setattr(attention_rows, "ATTEND_ROWS", 5)
    return request.param


@pytest.mark.parametrize("imagined", [False, True])
def test_attention_encoder_equals_its_plain_reference(imagined: bool, attend_path: str) -> None:
    """The folded encoder (per row only the token, the key and value projections folded into the
    query, out_trans into fc2, the bias inside the matmul, only attended rows encoded, its own
    attention backward) gives the output, the per-head attention weights and the gradient of every
    parameter of the plain definition, both when the batch is one masked block and when it is
    sorted into blocks of equal row counts; also with REFIL's explicit attended rows (the own row
    left out, agent-steps that attend no row)."""
    from rllib_ff.modules.encoders import AttentionEncoder

    torch.manual_seed(0)
    enc = AttentionEncoder(6, 5, 32, 16, 4)
    ent = torch.randn(2, 3, 14, 6)
    mask = torch.rand(2, 3, 14) > 0.5
    mask[..., 12:] = False  # rows no query attends
    mask[0, 0, 0] = False  # a padding row: the own row still counts
    mask[1, 2, 1:] = False  # only the own row
    acts = torch.randint(-1, 5, (2, 3, 14), dtype=torch.int8)
    ent[~mask] = float("nan")  # junk in padding never leaks through
    attend = None
    if imagined:
        attend = torch.rand(2, 3, 14) > 0.4
        attend[0, 1, 0] = False  # the own row left out
        attend[1, 0] = False  # no row at all
    enc.record_weights = True
    out, grads = outputs_and_grads(enc, lambda *xs: enc(*xs, attend), ent, mask, acts)
    ref_weights: list[torch.Tensor] = []
    ref, ref_grads = outputs_and_grads(
        enc,
        functools.partial(reference_encoder, enc, attend=attend, weights=ref_weights),
        ent.nan_to_num(0.0),
        mask,
        acts,
    )
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(enc.weights, ref_weights[0], rtol=1e-5, atol=1e-6)  # [B, T, heads, E]
    for k in grads:
        torch.testing.assert_close(grads[k], ref_grads[k], rtol=1e-5, atol=1e-6)


def _plain_attend_hidden_rows(rows, w_first, q, w_k2, w_v2, blocks, ignore):
    """What :class:`rllib_ff.modules.attention_rows.AttendHiddenRows` computes, in plain differentiable ops."""
    values = []
    lo = p = 0
    for n, c in blocks:
        hidden = torch.relu(rows[p : p + n * c].view(n, c, -1) @ w_first)
        u = torch.einsum("mhd,hdk->mhk", q[lo : lo + n], w_k2)
        scores = u @ hidden.transpose(1, 2)
        if ignore is not None:
            scores = scores.masked_fill(ignore[:, None], float("-inf"))
        values.append(torch.einsum("mhk,hdk->mhd", torch.softmax(scores, -1) @ hidden, w_v2))
        lo, p = lo + n, p + n * c
    return torch.cat(values)


@pytest.mark.parametrize("path", ["masked", "sorted"])
def test_attend_hidden_rows_gradients(path: str) -> None:
    """The blockwise single-query attention over hidden layers, one masked block, and blocks of
    1 to 4 rows per agent-step (counts spanning several blocks): its
    hand-written backward passes torch's gradcheck for every input; its weights are not
    differentiable, each head's summing to 1 per agent-step, 0 on ignored rows; its values and
    gradients equal the plain ops', also when the rows need no gradient (the learner's rows are
    data)."""
    from rllib_ff.modules import attention_rows

    torch.manual_seed(0)
    m, f, heads, d, k = 7, 3, 2, 3, 6
    if path == "masked":
        blocks = [(m, 4)]
        ignore = torch.rand(m, 4) > 0.5
        ignore[:, 0] = False
    else:
        blocks, ignore = [(2, 1), (1, 2), (2, 3), (1, 3), (1, 4)], None
    p = sum(n * c for n, c in blocks)
    inputs = [
        torch.randn(*shape, dtype=torch.float64, requires_grad=True)
        for shape in ((p, f), (f, k), (m, heads, d), (heads, d, k), (heads, d, k))
    ]

    def fused(*xs, keep_weights=False):
        return attention_rows.AttendHiddenRows.apply(*xs, blocks, ignore, keep_weights)

    torch.autograd.gradcheck(lambda *xs: fused(*xs)[0], inputs)
    values, weights = fused(*inputs, keep_weights=True)
    assert not weights.requires_grad
    assert weights.shape == (p, heads)
    if ignore is not None:
        assert (weights.view(m, 4, heads)[ignore] == 0).all()
    step = torch.cat([torch.full((n * c,), i) for i, (n, c) in enumerate(blocks)])  # block of each row
    for i, (n, c) in enumerate(blocks):
        per_step = weights[step == i].view(n, c, heads).sum(1)
        torch.testing.assert_close(per_step, torch.ones(n, heads, dtype=torch.float64))
    assert fused(*inputs)[1].numel() == 0  # weights only when asked for
    torch.testing.assert_close(values, _plain_attend_hidden_rows(*inputs, blocks, ignore))
    data = [inputs[0].detach(), *inputs[1:]]
    got = torch.autograd.grad(fused(*data)[0].square().sum(), data[1:])
    want = torch.autograd.grad(_plain_attend_hidden_rows(*data, blocks, ignore).square().sum(), data[1:])
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w)


def _plain_attend_ragged_rows(rows, w_first, u, start):
    """What :class:`_AttendRaggedRows` computes, written with plain differentiable ops."""
    contexts, weights = [], []
    for i in range(len(start) - 1):
        hidden = torch.relu(rows[start[i] : start[i + 1]] @ w_first)  # [c, K]
        a = torch.softmax(u[:, i] @ hidden.T, -1)  # [heads, c]
        contexts.append(a @ hidden)
        weights.append(a.T)
    return torch.stack(contexts, 1), torch.cat(weights)


@pytest.mark.parametrize("threads", [1, 2])
def test_attend_ragged_rows_native_kernel(threads: int) -> None:
    """The native kernel: its forward and hand-written backward pass torch's gradcheck for every
    input (float64), also with an agent-step of no rows; in float32 (the learner's) its context,
    weights and gradients equal the plain ops', and its weights are not differentiable and sum to
    1 per head and agent-step; with 2 threads (several tasks, ``M`` > the kernel's grain of 64)
    the results are the same to the last bit as with 1. Bad input (start of the wrong length,
    decreasing, or past the rows; widths it is not compiled for) is refused with a message."""
    from rllib_ff.modules import attention_rows

    kernel = require_native()
    old_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        torch.manual_seed(0)
        counts = torch.tensor([1, 3, 0, 2, 5])
        start = torch.cat([torch.zeros(1, dtype=torch.long), counts.cumsum(0)])
        f, heads, k = 3, 2, 16  # float64: K = 2 vectors of 8
        inputs = [
            torch.randn(*shape, dtype=torch.float64, requires_grad=True)
            for shape in ((int(start[-1]), f), (f, k), (heads, len(counts), k))
        ]
        fn = attention_rows.AttendRaggedRows.apply
        torch.autograd.gradcheck(lambda *xs: fn(*xs, start, kernel)[0], inputs)

        m = 300  # several of the kernel's tasks
        counts = torch.randint(1, 8, (m,))
        start = torch.cat([torch.zeros(1, dtype=torch.long), counts.cumsum(0)])
        f, heads, k = 5, 4, 32  # float32: K = 2 vectors of 16
        rows = torch.randn(int(start[-1]), f)
        params = [torch.randn(f, k, requires_grad=True), torch.randn(heads, m, k, requires_grad=True)]
        context, weights = fn(rows, *params, start, kernel)
        assert not weights.requires_grad and weights.shape == (len(rows), heads)
        step = torch.repeat_interleave(torch.arange(m), counts)
        sums = torch.zeros(m, heads).index_add_(0, step, weights)
        torch.testing.assert_close(sums, torch.ones(m, heads))
        want_context, want_weights = _plain_attend_ragged_rows(rows, *params, start)
        torch.testing.assert_close(context, want_context, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(weights, want_weights, rtol=1e-5, atol=1e-6)
        probe = torch.randn_like(context)
        got = torch.autograd.grad((context * probe).sum(), params)
        want = torch.autograd.grad((want_context * probe).sum(), params)
        for g, w in zip(got, want, strict=True):
            torch.testing.assert_close(g, w, rtol=1e-4, atol=1e-4)
        torch.set_num_threads(1)
        again = torch.autograd.grad((fn(rows, *params, start, kernel)[0] * probe).sum(), params)
        for g, a in zip(got, again, strict=True):
            assert torch.equal(g, a)
    finally:
        torch.set_num_threads(old_threads)
    w, u = params[0].detach(), params[1].detach()
    with pytest.raises(RuntimeError, match="start must have M \\+ 1 entries"):
        kernel.forward(rows, w, u, start[:-1])
    with pytest.raises(RuntimeError, match="not a multiple of 16"):
        kernel.forward(rows, torch.randn(f, 24), torch.randn(heads, m, 24), start)
    with pytest.raises(RuntimeError, match="start must be non-decreasing"):
        kernel.forward(rows, w, u, start.flip(0).contiguous().clamp(max=len(rows)))
    with pytest.raises(RuntimeError, match="start must index rows"):
        kernel.forward(rows, w, u, start + 1)


def test_native_kernel_width_and_switch(monkeypatch: pytest.MonkeyPatch) -> None:
    """The encoder takes the native kernel for the widths and dtypes it is compiled for, on the CPU,
    and the pure-torch path otherwise (other widths and dtypes, a GPU) or when switched off."""
    from rllib_ff.modules import attention_rows, native

    require_native()
    cpu = torch.device("cpu")
    assert attention_rows.native_kernel(128, torch.float32, cpu) is not None
    assert attention_rows.native_kernel(64, torch.float64, cpu) is not None
    assert attention_rows.native_kernel(48, torch.float32, cpu) is None  # 3 vectors: not compiled
    assert attention_rows.native_kernel(24, torch.float32, cpu) is None  # not whole vectors
    assert attention_rows.native_kernel(128, torch.float16, cpu) is None
    assert attention_rows.native_kernel(128, torch.float32, torch.device("meta")) is None  # not the CPU (a GPU)
    monkeypatch.setattr(native, "ENABLED", False)
    assert attention_rows.native_kernel(128, torch.float32, cpu) is None


def test_native_stale_build_lock_is_removed(tmp_path: Any) -> None:
    """A build lock left by a killed build (older than STALE_LOCK_S) is removed, a fresh one (a
    build under way in another process) is kept, a missing one is nothing to do."""
    import os
    import time

    from rllib_ff.modules import native

    lock = tmp_path / "lock"
    assert not native.clear_stale_lock(tmp_path)
    lock.touch()
    assert not native.clear_stale_lock(tmp_path) and lock.exists()
    old = time.time() - native.STALE_LOCK_S - 5
    os.utime(lock, (old, old))
    assert native.clear_stale_lock(tmp_path) and not lock.exists()


def test_native_build_failure_warns_and_falls_back(monkeypatch: pytest.MonkeyPatch) -> None:
    """When the kernel cannot be built the loader warns, naming the error and the switch, and
    returns None, and the attention encoder still runs (its pure-torch path)."""
    from torch.utils import cpp_extension

    from rllib_ff.modules import attention_rows, encoders, native

    def fail(**kwargs: Any) -> None:
        raise RuntimeError("no compiler here")

    native._build.cache_clear()
    monkeypatch.setattr(native, "ENABLED", True)
    monkeypatch.setattr(cpp_extension, "load", fail)
    try:
        with pytest.warns(RuntimeWarning, match="no compiler here.*RLLIB_FF_NATIVE=0"):
            assert native.attend_rows() is None
        assert attention_rows.native_kernel(128, torch.float32, torch.device("cpu")) is None
        enc = encoders.AttentionEncoder(6, 5, 32, 16, 4)
        out = enc(torch.randn(3, 7, 6), torch.ones(3, 7, dtype=torch.bool), torch.zeros(3, 7, dtype=torch.int8))
        assert out.shape == (3, 16) and torch.isfinite(out).all()
    finally:
        native._build.cache_clear()  # the next caller builds (loads) the real kernel again


def test_ragged_layout_packs_attended_rows_in_order() -> None:
    """The native kernel's layout: every agent-step's attended rows, in order, and where each starts."""
    from rllib_ff.modules import attention_rows

    attend = torch.tensor([[1, 0, 1, 0], [1, 1, 1, 1], [1, 0, 0, 0]], dtype=torch.bool)
    flat, start = attention_rows.ragged_layout(attend)
    assert flat.tolist() == [0, 2, 4, 5, 6, 7, 8]
    assert start.tolist() == [0, 2, 6, 7]


def test_attend_layout_packs_attended_rows_in_blocks_of_equal_counts(monkeypatch: pytest.MonkeyPatch) -> None:
    """Large batches: agent-steps sorted by attended-row count, only attended rows packed, agent-step
    after agent-step, blocks of one count each and at most ATTEND_ROWS rows (one agent-step when
    it has more); small batches: one masked block of the rows any agent-step attends, in order."""
    from rllib_ff.modules import attention_rows

    monkeypatch.setattr(attention_rows, "ATTEND_MASKED_MAX", 3)
    monkeypatch.setattr(attention_rows, "ATTEND_ROWS", 4)
    attend = torch.tensor(
        [[1, 0, 1, 0, 0], [1, 1, 1, 0, 0], [1, 0, 0, 0, 0], [1, 0, 1, 0, 0], [1, 1, 1, 1, 1]], dtype=torch.bool
    )
    order, flat, blocks, ignore = attention_rows.attend_layout(attend)
    assert ignore is None
    assert order.tolist() == [2, 0, 3, 1, 4]
    assert blocks == [(1, 1), (2, 2), (1, 3), (1, 5)]
    assert flat.tolist() == [10, 0, 2, 15, 17, 5, 6, 7, 20, 21, 22, 23, 24]
    order, flat, blocks, ignore = attention_rows.attend_layout(attend[:3])
    assert order is None and blocks == [(3, 3)]
    assert flat.tolist() == [0, 1, 2, 5, 6, 7, 10, 11, 12]
    assert ignore.tolist() == [[False, True, False], [False, False, False], [False, True, True]]


def test_recorded_attention_weights_are_the_forward_pass_weights() -> None:
    """With recording on, the module keeps the weights of the pass that computed the Q-values: each
    head sums to 1 over the attended rows, absent rows get 0; recording changes no Q-value."""
    module = build_agent("attention")
    obs = random_obs(module, 3, 2, seed=4)
    q = q_values(module, obs)
    assert module.attention_weights() is None
    module.record_attention(True)
    torch.testing.assert_close(q_values(module, obs), q)
    w = module.attention_weights()
    assert w is not None and w.shape == (3, 2, 2, obs[Keys.ENTITIES].shape[-2])  # [B, T, heads, E]
    torch.testing.assert_close(w.sum(-1), torch.ones(3, 2, 2))
    assert (w[(obs[Keys.ENTITY_MASK] == 0).unsqueeze(-2).expand_as(w)] == 0).all()
    module.record_attention(False)
    assert module.attention_weights() is None
    with pytest.raises(ValueError, match="attention backbone"):
        build_agent("mlp").record_attention(True)


def test_attention_sees_teammates_last_actions() -> None:
    """A teammate's last action (its row's ``entity_last_action``) changes the agent's Q-values, as
    its own does (through row 0); a non-agent row's, or an absent row's, value is never read
    beyond its one-hot: -1 and an absent row give no input. The own ``last_action`` key is not
    read (row 0 carries it). The number of parameters does not depend on the number of rows."""
    module = build_agent("attention")
    obs = random_obs(module, 2, 3, seed=5)
    obs[Keys.ENTITY_MASK][..., 1] = 1  # a present teammate in row 1
    q = q_values(module, obs)
    for row in (0, 1):
        other = {k: v.clone() for k, v in obs.items()}
        other[Keys.ENTITY_LAST_ACTION][..., row] = (other[Keys.ENTITY_LAST_ACTION][..., row] + 2) % N_ACTIONS
        assert not torch.allclose(q_values(module, other), q, atol=1e-6), row
    ignored = {k: v.clone() for k, v in obs.items()}
    ignored[Keys.LAST_ACTION] = torch.zeros_like(obs[Keys.LAST_ACTION])
    torch.testing.assert_close(q_values(module, ignored), q)
    absent = {k: v.clone() for k, v in obs.items()}
    absent[Keys.ENTITY_MASK][..., 1] = 0
    junk = {k: v.clone() for k, v in absent.items()}
    junk[Keys.ENTITY_LAST_ACTION][..., 1] = 3
    torch.testing.assert_close(q_values(module, junk), q_values(module, absent))
    small = build_agent("attention")
    big = build_agent("attention", max_entities=10)
    assert sum(p.numel() for p in small.parameters()) == sum(p.numel() for p in big.parameters())


def test_attention_relative_features_are_refused() -> None:
    """The old encoder's relative features no longer exist: a nonzero value (an old checkpoint's
    model_config) is refused with a message; 0 (what old MLP checkpoints stored) is ignored."""
    with pytest.raises(ValueError, match="relative_features"):
        build_agent("attention", relative_features=4)
    build_agent("attention", relative_features=0)
    build_agent("mlp", relative_features=0)


#: Parameters of the reference code's EntityAttentionRNNAgent (flickerfusion305/FlickerFusion,
#: src/modules/agents/entity_rnn_agent.py) at its Spread qmix_atten.yaml args (attn_embed_dim 128,
#: attn_n_heads 4, rnn_input_dim 64, rnn_hidden_dim 64, entity_last_action True, n_actions 5,
#: entity_shape 6 = 2 types + pos 2 + vel 2): obtained by instantiating that class with those args
#: under the reference's own torch and summing ``p.numel()`` over ``parameters()``; fc1 11x128+128,
#: in_trans 128x384, out_trans 128x128+128, fc2 128x64+64, GRUCell(64, 64), fc3 64x5+5.
REFERENCE_SPREAD_AGENT_PARAMS = 100_741


def test_attention_agent_has_the_reference_parameter_count() -> None:
    """Spread's QMIX-Attention agent at the reference widths has exactly the reference network's
    parameters (per layer, and in all)."""
    module = build_agent("attention", rnn_input_dim=64, rnn_hidden_dim=64, attn_embed_dim=128, n_heads=4)
    shapes = {k: tuple(p.shape) for k, p in module.nets.named_parameters()}
    assert shapes == {
        "encoder.fc1.weight": (128, 6 + N_ACTIONS),
        "encoder.fc1.bias": (128,),
        "encoder.in_trans.weight": (384, 128),
        "encoder.out_trans.weight": (128, 128),
        "encoder.out_trans.bias": (128,),
        "encoder.fc2.weight": (64, 128),
        "encoder.fc2.bias": (64,),
        "gru.weight_ih": (192, 64),
        "gru.weight_hh": (192, 64),
        "gru.bias_ih": (192,),
        "gru.bias_hh": (192,),
        "head.weight": (N_ACTIONS, 64),
        "head.bias": (N_ACTIONS,),
    }
    assert sum(p.numel() for p in module.nets.parameters()) == REFERENCE_SPREAD_AGENT_PARAMS


def test_attention_weights_of_unattended_rows_are_zero() -> None:
    """Rows no query attends are left out of the attention, and the recorded weights still cover
    every row (0 on the left-out ones)."""
    module = build_agent("attention")
    obs = random_obs(module, 2, 3, seed=1)
    obs[Keys.ENTITY_MASK][..., 5:] = 0
    module.record_attention(True)
    q = q_values(module, obs)
    w = module.attention_weights()
    assert w is not None and w.shape[-1] == obs[Keys.ENTITIES].shape[-2]
    assert (w[..., 5:] == 0).all()
    wider = {k: v.clone() for k, v in obs.items()}
    wider[Keys.ENTITIES][..., 5:, :] = 123.0  # junk in rows nobody attends
    torch.testing.assert_close(q_values(module, wider), q)


@pytest.mark.parametrize("activation", ["abs", "softmax"])
def test_qmixer_on_the_first_slots_equals_padded(activation: str) -> None:
    """Mixing the first n < N slots gives q_tot and gradients of all N with the rest absent."""
    from rllib_ff.modules import QMixer

    torch.manual_seed(0)
    mixer = QMixer(7, 12, embed_dim=4, hypernet_embed=8, activation=activation)
    q = torch.randn(2, 5, 3, requires_grad=True)
    state = torch.randn(2, 5, 12)
    mask = torch.rand(2, 5, 3) > 0.3
    pad = torch.zeros(2, 5, 4)
    results = []
    for q_in, m_in in ((q, mask), (torch.cat([q, pad], -1), torch.cat([mask, pad.bool()], -1))):
        mixer.zero_grad()
        q.grad = None
        out = mixer(q_in, state, m_in)
        out.sum().backward()
        results.append((out.detach(), q.grad.clone(), {k: p.grad.clone() for k, p in mixer.named_parameters()}))
    (o1, g1, p1), (o2, g2, p2) = results
    torch.testing.assert_close(o1, o2, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(g1, g2, rtol=1e-6, atol=1e-6)
    for k in p1:
        torch.testing.assert_close(p1[k], p2[k], rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="agents"):
        mixer(torch.randn(2, 5, 8), state)


def _plain_qmix(mixer, q, state, mask, group_states=None, agent_group=None):
    """The definition of QMixer.forward in plain ops: each hypernetwork as an nn.Sequential on the
    state, the products as einsums."""
    n = q.shape[-1] if group_states is None else q.shape[-1] // 2
    e = mixer.embed_dim

    def w1_of(s):
        return mixer.hyper_w1(s)[..., : n * e].reshape(*s.shape[:-1], n, e)

    present = mask
    if group_states is None:
        w1 = w1_of(state)
    else:
        w1_a, w1_b = (w1_of(s) for s in group_states)
        g = agent_group.unsqueeze(-1)
        w1 = torch.cat([torch.where(g, w1_a, w1_b), torch.where(g, w1_b, w1_a)], dim=-2)
        present = torch.cat([mask, mask], dim=-1)
    q = torch.where(present, q, torch.zeros_like(q))
    if mixer.activation == "abs":
        w1 = w1.abs()
    else:
        w1 = w1.masked_fill(~present.unsqueeze(-1), torch.finfo(w1.dtype).min).softmax(dim=-2)
    w1 = w1 * present.unsqueeze(-1).to(q.dtype)
    w_final = mixer.hyper_w_final(state).abs().unsqueeze(-1)
    hidden = torch.nn.functional.elu(torch.einsum("...n,...ne->...e", q, w1) + mixer.hyper_b1(state))
    return (torch.einsum("...e,...eo->...o", hidden, w_final) + mixer.V(state)).squeeze(-1)


@pytest.mark.parametrize("imagined", [False, True], ids=["plain", "imagined"])
@pytest.mark.parametrize("activation", ["abs", "softmax"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_qmixer_equals_its_plain_reference(dtype: torch.dtype, activation: str, imagined: bool) -> None:
    """QMixer (which computes only the first n agents' rows of w1) gives the q_tot and the gradients
    (q, every parameter) of the plain definition, on sliced (non-contiguous) states as the learner
    passes them, with some agents and one whole step absent, and for REFIL's imagined mixing."""
    from rllib_ff.modules import QMixer

    torch.manual_seed(0)
    n_slots, s, n = 7, 12, 3
    mixer = QMixer(n_slots, s, embed_dim=4, hypernet_embed=8, activation=activation).to(dtype)
    states = torch.randn(2, 6, s, dtype=dtype)
    state = states[:, :-1]  # as the learner's state[:, :-1]: not contiguous
    assert not state.is_contiguous()
    mask = torch.rand(2, 5, n) > 0.3
    mask[1, 2] = False
    q = torch.randn(2, 5, 2 * n if imagined else n, dtype=dtype, requires_grad=True)
    kwargs = {}
    if imagined:
        kwargs = {
            "group_states": (states[:, 1:] * 0.5, states[:, 1:] - 1.0),
            "agent_group": torch.rand(2, 5, n) > 0.5,
        }
    results = []
    for forward in (lambda: mixer(q, state, mask, **kwargs), lambda: _plain_qmix(mixer, q, state, mask, **kwargs)):
        out = forward()
        params = [q, *mixer.parameters()]
        grads = torch.autograd.grad((out * torch.linspace(-1, 2, out.numel(), dtype=dtype).view_as(out)).sum(), params)
        results.append((out.detach(), grads))
    (out, grads), (ref, ref_grads) = results
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    assert out.shape == (2, 5)
    torch.testing.assert_close(out, ref, rtol=tol, atol=tol)
    for name, g, r in zip(["q", *(k for k, _ in mixer.named_parameters())], grads, ref_grads, strict=True):
        torch.testing.assert_close(g, r, rtol=tol, atol=tol, msg=lambda m, name=name: f"{name}: {m}")


# ---------------------------------------------------------------------- packed GRU (learner unroll)
def _stepped_gru(x: torch.Tensor, batch_sizes: list[int], cell: torch.nn.GRUCell) -> torch.Tensor:
    """The definition: ``cell`` stepped through the packed rows, autograd doing the backward."""
    h = x.new_zeros(batch_sizes[0], cell.hidden_size)
    outs = []
    for xi, bs in zip(x.split(batch_sizes), batch_sizes, strict=True):
        h = cell(xi, h[:bs])
        outs.append(h)
    return torch.cat(outs)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("batch_sizes", [[6, 6, 5, 3, 3, 1], [4], [3, 1, 1, 1]])
def test_packed_gru_equals_the_stepped_cell(dtype: torch.dtype, batch_sizes: list[int]) -> None:
    from rllib_ff.modules.packed_gru import packed_gru

    torch.manual_seed(0)
    cell = torch.nn.GRUCell(7, 5).to(dtype)
    with torch.no_grad():  # biases large enough that a dropped or misplaced one shows
        cell.bias_ih.normal_()
        cell.bias_hh.normal_()
    x = torch.randn(sum(batch_sizes), 7, dtype=dtype, requires_grad=True)
    weight = torch.randn(sum(batch_sizes), 5, dtype=dtype)  # a loss that reads every output
    outs, grads = [], []
    for fn in (_stepped_gru, packed_gru):
        x.grad = None
        cell.zero_grad()
        out = fn(x, batch_sizes, cell)
        (out * weight).sum().backward()
        outs.append(out.detach())
        grads.append({"x": x.grad.clone(), **{k: p.grad.clone() for k, p in cell.named_parameters()}})
    tol = {"rtol": 1e-12, "atol": 1e-12} if dtype == torch.float64 else {"rtol": 1e-5, "atol": 1e-6}
    torch.testing.assert_close(outs[1], outs[0], **tol)
    assert grads[1].keys() == grads[0].keys()
    for k in grads[0]:
        torch.testing.assert_close(grads[1][k], grads[0][k], **tol, msg=lambda m, k=k: f"{k}: {m}")
        if k != "weight_hh" or len(batch_sizes) > 1:  # one step: h = 0, so W_hh gets no gradient
            assert grads[0][k].abs().sum() > 0, k  # sanity: every gradient is exercised


def test_packed_gru_gradcheck_and_bad_input() -> None:
    from rllib_ff.modules.packed_gru import _PackedGRU, packed_gru

    torch.manual_seed(1)
    cell = torch.nn.GRUCell(3, 2).double()
    x = torch.randn(6, 3, dtype=torch.float64, requires_grad=True)
    params = [p.detach().clone().requires_grad_() for p in (cell.weight_ih, cell.bias_ih, cell.weight_hh, cell.bias_hh)]
    for sizes in ([3, 2, 1], [6], [2, 2, 1, 1]):
        assert torch.autograd.gradcheck(lambda x, *ps, s=sizes: _PackedGRU.apply(x, *ps, s), (x, *params))
    assert packed_gru(torch.zeros(0, 3, dtype=torch.float64), [], cell).shape == (0, 2)
    with pytest.raises(ValueError, match="sum"):
        packed_gru(x, [3, 2], cell)
    with pytest.raises(ValueError, match="non-increasing"):
        packed_gru(x, [2, 3, 1], cell)
    with pytest.raises(ValueError, match="biases"):
        packed_gru(x.float(), [3, 2, 1], torch.nn.GRUCell(3, 2, bias=False))


@pytest.mark.parametrize("batch_sizes", [[6, 6, 5, 3, 3, 1], [4]])
def test_packed_gru_with_frozen_steps_both_cells(batch_sizes: list[int]) -> None:
    """The frozen cell's output is the stepped frozen cell's, with no gradient; the live cell's output
    and gradients are packed_gru's alone."""
    from rllib_ff.modules.packed_gru import packed_gru_with_frozen

    torch.manual_seed(2)
    cell, frozen = torch.nn.GRUCell(7, 5).double(), torch.nn.GRUCell(7, 5).double()
    frozen.requires_grad_(False)
    m = sum(batch_sizes)
    x = torch.randn(m, 7, dtype=torch.float64, requires_grad=True)
    x_frozen = torch.randn(m, 7, dtype=torch.float64)
    weight = torch.randn(m, 5, dtype=torch.float64)
    out, out_frozen = packed_gru_with_frozen(x, batch_sizes, cell, x_frozen, frozen)
    assert not out_frozen.requires_grad
    torch.testing.assert_close(out_frozen, _stepped_gru(x_frozen, batch_sizes, frozen), rtol=1e-12, atol=1e-12)
    (out * weight).sum().backward()
    got = {"x": x.grad.clone(), **{k: p.grad.clone() for k, p in cell.named_parameters()}}
    x.grad = None
    cell.zero_grad()
    ref = _stepped_gru(x, batch_sizes, cell)
    (ref * weight).sum().backward()
    torch.testing.assert_close(out.detach(), ref.detach(), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(got["x"], x.grad, rtol=1e-12, atol=1e-12)
    for k, p in cell.named_parameters():
        torch.testing.assert_close(got[k], p.grad, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="must not require gradients"):
        packed_gru_with_frozen(x, batch_sizes, cell, x_frozen, torch.nn.GRUCell(7, 5).double())
    with pytest.raises(ValueError, match="frozen cell is 7 -> 4"):
        packed_gru_with_frozen(x, batch_sizes, cell, x_frozen, torch.nn.GRUCell(7, 4).double().requires_grad_(False))


@pytest.mark.parametrize("backbone", ["mlp", "attention"])
def test_packed_q_values_with_target_equal_the_two_passes(backbone: str) -> None:
    from rllib_ff.modules import QF_TARGET_PREDS

    module = build_agent(backbone)
    module.make_target_networks()
    with torch.no_grad():  # targets that differ from the live networks
        for _, target in module.get_target_network_pairs():
            for p in target.parameters():
                p.add_(0.1 * torch.randn_like(p))
    batch_sizes = [5, 5, 4, 2, 1]
    obs = {k: v[0] for k, v in random_obs(module, 1, sum(batch_sizes), seed=4).items()}  # [M, ...] rows
    both = module.compute_q_values_packed_with_target(obs, batch_sizes)
    live = module.compute_q_values_packed(obs, batch_sizes)[QF_PREDS]
    target = module.compute_q_values_packed(obs, batch_sizes, target=True)[QF_PREDS]
    torch.testing.assert_close(both[QF_PREDS], live, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(both[QF_TARGET_PREDS], target, rtol=1e-5, atol=1e-6)
    assert both[QF_PREDS].requires_grad and not both[QF_TARGET_PREDS].requires_grad
    assert not torch.allclose(live, target)


# ---------------------------------------------------------------------------- attention mixer
#: Parameters of the reference code's FlexQMixer (flickerfusion305/FlickerFusion,
#: src/modules/mixers/flex_qmix.py) at its Spread qmix_atten.yaml args (mixing_embed_dim 32,
#: hypernet_embed 128, attn_n_heads 4, entity_last_action True: entity rows of 6 + 5), obtained by
#: instantiating that class with those args under the reference's own torch and summing
#: ``p.numel()`` over ``parameters()``: four attention hypernetworks of 11x128+128 (fc1), 128x384
#: (in_trans), 128x128+128 (out_trans), 128x32+32 (fc2); none depends on the number of agents.
REFERENCE_SPREAD_MIXER_PARAMS = 285_312


def flex_state(b: int, t: int, n: int, r: int, d: int, *, seed: int = 0) -> Any:
    """A random :class:`MixerState` ``[B, T, R, D]``: ``n`` agent rows first (agent 1 absent)."""
    from rllib_ff.modules import MixerState

    g = torch.Generator().manual_seed(seed)
    mask = torch.rand(b, t, r, generator=g) < 0.7
    mask[..., 0] = True
    mask[..., 1] = False
    rows = torch.randn(b, t, r, d, generator=g) * mask.unsqueeze(-1)
    return MixerState(rows, mask)


def test_flex_mixer_weights_are_softmaxes_over_the_embedding() -> None:
    """With "softmax" (the reference's softmax_mixing_weights), every agent's w1 row sums to 1 over
    the embedding axis (absent agents' too: their hypernetwork rows are 0, a uniform softmax), and
    so does w_final; with "abs" they are |w|. q_tot is monotonic in every present agent's Q, and
    an absent agent's Q does not change it."""
    from rllib_ff.modules import FlexQMixer

    torch.manual_seed(0)
    n, r, d = 3, 7, 11
    state = flex_state(2, 4, n, r, d)
    agents = state.mask[..., :n]
    for activation in ("softmax", "abs"):
        mixer = FlexQMixer(5, d, embed_dim=8, hypernet_embed=16, n_heads=4, activation=activation)
        w1, b1, w_final, v = mixer.mixing_weights(state, n)
        assert w1.shape == (2, 4, n, 8) and b1.shape == w_final.shape == (2, 4, 8) and v.shape == (2, 4)
        assert (w1 >= 0).all() and (w_final >= 0).all()
        if activation == "softmax":
            torch.testing.assert_close(w1.sum(-1), torch.ones(2, 4, n))
            torch.testing.assert_close(w_final.sum(-1), torch.ones(2, 4))
        q = torch.randn(2, 4, n, requires_grad=True)
        q_tot = mixer(q, state, agents)
        (grad,) = torch.autograd.grad(q_tot.sum(), q)
        assert (grad[agents] >= 0).all() and (grad[~agents] == 0).all()
        other = q.detach().clone()
        other[..., 1] = 100.0  # agent 1 is absent
        torch.testing.assert_close(mixer(other, state, agents), q_tot.detach())


def test_flex_mixer_means_over_every_agent_slot() -> None:
    """b1, w_final and V average the hypernetworks' agent rows over all N slots (absent or unused
    slots count as zeros, as the reference's mean over its n_agents): mixing the first n slots of N
    equals mixing N slots of which the last ones are absent."""
    from rllib_ff.modules import FlexQMixer, MixerState

    torch.manual_seed(1)
    n, big, d = 2, 4, 11
    state = flex_state(2, 3, n, 6, d, seed=2)
    mixer = FlexQMixer(big, d, embed_dim=8, hypernet_embed=16, n_heads=2, activation="softmax")
    pad_rows = torch.zeros(2, 3, big - n, d)
    padded = MixerState(
        torch.cat([state.rows[..., :n, :], pad_rows, state.rows[..., n:, :]], dim=-2),
        torch.cat([state.mask[..., :n], torch.zeros(2, 3, big - n, dtype=torch.bool), state.mask[..., n:]], dim=-1),
    )
    q = torch.randn(2, 3, n)
    q_padded = torch.cat([q, torch.randn(2, 3, big - n)], dim=-1)
    torch.testing.assert_close(
        mixer(q, state, state.mask[..., :n]), mixer(q_padded, padded, padded.mask[..., :big]), rtol=1e-5, atol=1e-6
    )


def test_flex_mixer_has_the_reference_parameter_count() -> None:
    """Spread's attention mixer at the reference widths has exactly the reference FlexQMixer's
    parameters (independent of N, as there)."""
    spaces = env_spaces("spread")
    for n_agents in (7, 8):
        module = MixerModule(
            observation_space=spaces[0],
            action_space=spaces[1],
            model_config={
                "mixer": "flex_qmix",
                "n_agents": n_agents,
                "n_features": 6,
                "n_actions": N_ACTIONS,
                "hypernet_activation": "softmax",
            },
        )
        assert sum(p.numel() for p in module.parameters()) == REFERENCE_SPREAD_MIXER_PARAMS


def test_entity_state_puts_agent_slots_first_with_their_last_actions() -> None:
    """entity_state: row k is agent slot k's state row (the agent block holds the observing slots
    in slot order: slot 2 sits in block row 1 when slot 1 is absent), then the other rows; each row
    ++ the one-hot of its state_last_action (zeros for -1 and for absent rows)."""
    from rllib_ff.modules import entity_state

    e, f, n_rows = 6, 2, 3  # agent block of 3 rows, then 3 other rows
    state = torch.arange(e * f, dtype=torch.float32).reshape(1, e, f) + 1
    state_mask = torch.tensor([[1, 1, 0, 1, 0, 1]])
    last = torch.tensor([[4, -1, 2, 3, 1, -1]])
    present = torch.tensor([[True, False, True]])
    out = entity_state(state, state_mask, last, present, n_actions=5, n_agent_rows=n_rows)
    assert out.mask.tolist() == [[True, False, True, True, False, True]]
    one_hot = torch.eye(5)
    want = torch.stack(
        [
            torch.cat([state[0, 0], one_hot[4]]),  # slot 0: block row 0
            torch.zeros(f + 5),  # slot 1: absent
            torch.cat([state[0, 1], torch.zeros(5)]),  # slot 2: block row 1 (its first step: -1)
            torch.cat([state[0, 3], one_hot[3]]),  # the other rows, as they are
            torch.zeros(f + 5),
            torch.cat([state[0, 5], torch.zeros(5)]),
        ]
    )
    torch.testing.assert_close(out.rows[0], want)


def plain_flex_mixer(
    mixer: Any, q: torch.Tensor, state: Any, agent_mask: torch.Tensor, group_masks=None
) -> torch.Tensor:
    """FlexQMixer as its docstring states it (the reference code's FlexQMixer), written plainly: per
    hypernetwork every row's token, key and value, the agent rows' queries, a scaled dot product
    over the attended rows (an all-masked softmax as 0), out_trans, absent agents zeroed, fc2,
    zeroed again; means over all N slots; softmax (or abs) weights."""
    n = agent_mask.shape[-1]
    agents = state.mask[..., :n]

    def hyper(net: Any, attend: torch.Tensor | None = None) -> torch.Tensor:
        tokens = torch.relu(net.fc1(state.rows))
        k = tokens.shape[-1]
        heads, d = net.n_heads, k // net.n_heads
        qq, kk, vv = net.in_trans(tokens).chunk(3, dim=-1)
        split = lambda x: x.reshape(*x.shape[:-1], heads, d)  # noqa: E731
        scores = torch.einsum("...ihd,...jhd->...hij", split(qq[..., :n, :]), split(kk)) / d**0.5
        allowed = agents.unsqueeze(-1) & state.mask.unsqueeze(-2)
        if attend is not None:
            allowed = allowed & attend
        w = torch.softmax(scores.masked_fill(~allowed.unsqueeze(-3), float("-inf")), -1).nan_to_num(0.0)
        out = torch.einsum("...hij,...jhd->...ihd", w, split(vv)).reshape(*agents.shape, k)
        out = net.out_trans(out).masked_fill(~agents.unsqueeze(-1), 0.0)
        return net.fc2(out).masked_fill(~agents.unsqueeze(-1), 0.0)

    act = (lambda w: torch.softmax(w, -1)) if mixer.activation == "softmax" else torch.abs
    w1 = (
        hyper(mixer.hyper_w_1)
        if group_masks is None
        else torch.cat([hyper(mixer.hyper_w_1, g) for g in group_masks], -2)
    )
    present = agent_mask if group_masks is None else torch.cat([agent_mask, agent_mask], -1)
    q = q * present
    b1 = hyper(mixer.hyper_b_1).mean(-2) * n / mixer.n_agents  # the mean over N slots, n of them here
    w_final = act(hyper(mixer.hyper_w_final).mean(-2) * n / mixer.n_agents)
    v = hyper(mixer.V).mean((-2, -1)) * n / mixer.n_agents
    hidden = torch.nn.functional.elu((q.unsqueeze(-1) * act(w1)).sum(-2) + b1)
    return (hidden * w_final).sum(-1) + v


@pytest.mark.parametrize("imagined", [False, True])
def test_flex_mixer_equals_its_plain_definition(imagined: bool, attend_path: str) -> None:
    """The folded hypernetworks (keys folded into the queries, values after the weighted sum,
    out_trans into fc2, agents summed first for b1 / w_final / V, the per-row part through the
    attention encoder's machinery) give the plain definition's q_tot and gradients on all three
    paths, also with REFIL's group masks (an agent attending no row)."""
    from rllib_ff.modules import FlexQMixer

    torch.manual_seed(0)
    n, r, d = 3, 9, 11
    state = flex_state(2, 4, n, r, d, seed=7)
    agents = state.mask[..., :n]
    mixer = FlexQMixer(6, d, embed_dim=8, hypernet_embed=32, n_heads=4, activation="softmax").double()
    state = type(state)(state.rows.double(), state.mask)
    group_masks = None
    q = torch.randn(2, 4, 2 * n if imagined else n, dtype=torch.float64)
    if imagined:
        g = torch.rand(2, 1, n, r) < 0.5
        g[0, 0, 0] = False  # agent 0 of episode 0 attends nothing in its in-group row
        group_masks = (g, ~g)

    def grads(fn: Any) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
        out = fn(q, state, agents, group_masks=group_masks)
        return out.detach(), torch.autograd.grad(out.sum(), list(mixer.parameters()))

    out, got = grads(mixer)
    want_out, want = grads(functools.partial(plain_flex_mixer, mixer))
    torch.testing.assert_close(out, want_out)
    for a, b in zip(got, want, strict=True):
        torch.testing.assert_close(a, b)
