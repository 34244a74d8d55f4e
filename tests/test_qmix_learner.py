"""Unit tests of the QMIX torch learner, piece by piece, on tiny hand-made batches.

The learner is built directly from a ``QMIXConfig`` (``config.build_learner()``: no ray actors,
no env runners). Batches follow the replay layout (``rllib_ff.qmix.episodes`` /
``rllib_ff.qmix.replay.stack_episodes``) with B=2 episodes of T<=4 steps over the agent slots,
entity rows and features of ``mpev2/spread``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import torch
from conftest import MINI_WIDTHS, batch_dims
from mpev2 import Keys
from mpev2.pettingzoo_env import TEAM_RETURN
from ray.rllib.core.columns import Columns
from ray.rllib.utils.metrics import ALL_MODULES

import rllib_ff  # noqa: F401 - registers the mpev2/<env> ids
from rllib_ff.examples.coop_env import AGENTS, TwoStepGame
from rllib_ff.modules import QF_PREDS
from rllib_ff.qmix.constants import AGENT_MODULE, GRAD_NORM, MIXER_MODULE, TARGET_MEAN, TD_LOSS
from rllib_ff.qmix.episodes import EpisodeCols as C
from rllib_ff.qmix.episodes import episode_to_arrays
from rllib_ff.qmix.qmix import QMIXConfig
from rllib_ff.qmix.replay import stack_episodes
from rllib_ff.qmix.torch.qmix_torch_learner import standardize_rewards

ENV = "mpev2/spread"
GAMMA = 0.9
T = 4


# The mpev2 env ids, registered again after an earlier ray.shutdown() (see conftest.py).
pytestmark = pytest.mark.usefixtures("mpev2_env_ids")


# ---------------------------------------------------------------------------- fixtures / helpers
def make_config(**training: Any) -> QMIXConfig:
    kwargs: dict[str, Any] = dict(
        train_batch_size=2,
        **MINI_WIDTHS,
        n_heads=2,
        gamma=GAMMA,
        # The hand-computed TD targets below use raw rewards; standardization has its own test.
        reward_standardization=False,
    )
    kwargs.update(training)
    cfg = QMIXConfig().environment(ENV).training(**kwargs)
    cfg.validate()
    return cfg


def make_learner(seed: int = 0, **training: Any):
    torch.manual_seed(seed)
    return make_config(**training).build_learner()


@pytest.fixture(scope="module")
def dims() -> dict[str, Any]:
    return batch_dims(make_config().env_info())


def make_episode(
    dims: dict[str, Any],
    present: np.ndarray,
    *,
    terminated: bool = False,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """One episode dict (``EpisodeCols`` layout) with the given ``present [T+1, N]``.

    Simultaneous moves: an agent is active at ``t < T`` iff it is present at ``t`` and ``t+1``
    (its last observation before leaving is terminal); at ``T`` iff present and not terminated.
    Observation entries are random where present, zero elsewhere; the rows' last actions
    (``obs_entity_last_action``, ``state_last_action``) are random in ``[-1, A)``, drawn after
    everything else (so the other arrays are those of the same seed without them).
    """
    rng = np.random.default_rng(seed)
    n, e, f, a = dims["N"], dims["E"], dims["F"], dims["A"]
    present = np.asarray(present, bool)
    t1 = present.shape[0]
    t_len = t1 - 1
    assert present.shape == (t1, n)
    active = np.zeros_like(present)
    active[:-1] = present[:-1] & present[1:]
    active[-1] = present[-1] & (not terminated)
    pmask = present[..., None]
    entity_mask = (rng.random((t1, n, e)) < 0.7).astype(np.int8)
    entity_mask[..., 0] = 1
    entity_mask *= pmask
    obs_ent = rng.normal(size=(t1, n, e, f)).astype(np.float32) * entity_mask[..., None]
    last = np.eye(a, dtype=np.float32)[rng.integers(0, a, (t1, n))] * pmask
    actions = rng.integers(0, a, (t_len, n)) * active[:-1]
    term = np.zeros(t_len, bool)
    term[-1] = terminated
    trunc = np.zeros(t_len, bool)
    trunc[-1] = not terminated  # ended by the time limit
    ep = {
        C.OBS_ENTITIES: obs_ent,
        C.OBS_ENTITY_MASK: entity_mask,
        C.OBS_LAST_ACTION: last,
        C.STATE: rng.normal(size=(t1, e, f)).astype(np.float32),
        C.STATE_MASK: (rng.random((t1, e)) < 0.8).astype(np.int8),
        C.PRESENT: present,
        C.ACTIVE: active,
        C.ACTIONS: actions.astype(np.int64),
        C.REWARD: rng.normal(size=t_len).astype(np.float32),
        C.TERMINATED: term,
        C.TRUNCATED: trunc,
        C.FILLED: np.ones(t_len, bool),
        C.ENTITY_TYPE: dims["entity_type"].copy(),
    }
    ep[C.OBS_ENTITY_LAST_ACTION] = (rng.integers(-1, a, (t1, n, e)) * pmask).astype(np.int8)
    ep[C.STATE_LAST_ACTION] = rng.integers(-1, a, (t1, e)).astype(np.int8)
    return ep


def presence(dims: dict[str, Any], t_len: int, spans: dict[int, tuple[int, int]]) -> np.ndarray:
    """``present [t_len+1, N]``: slot ``k`` present on env steps ``spans[k] = (first, last)``."""
    p = np.zeros((t_len + 1, dims["N"]), bool)
    for k, (lo, hi) in spans.items():
        p[lo : hi + 1, k] = True
    return p


#: Slots 0, 1 present throughout; slot 2 enters at t=2; slot 3 leaves (last obs t=1); 4.. absent.
SPANS = {0: (0, T), 1: (0, T), 2: (2, T), 3: (0, 1)}


def default_batch(dims: dict[str, Any], *, terminated: tuple[bool, bool] = (True, False)) -> dict[str, np.ndarray]:
    eps = [
        make_episode(dims, presence(dims, T, SPANS), terminated=terminated[0], seed=1),
        make_episode(dims, presence(dims, T, {0: (0, T), 1: (1, T), 4: (0, 2)}), terminated=terminated[1], seed=2),
    ]
    return stack_episodes(eps)


def copy_batch(batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {k: v.copy() for k, v in batch.items()}


def loss_only(learner, batch: dict[str, np.ndarray]) -> dict[str, float]:
    """Run the learner's loss on ``batch`` without changing any parameter; return its metrics."""
    own = vars(learner).get("apply_gradients")
    learner.apply_gradients = lambda grads: None
    try:
        out = learner.update_from_arrays(batch)[ALL_MODULES]
    finally:
        if own is None:
            del learner.apply_gradients
        else:
            learner.apply_gradients = own
    return {k: float(v) for k, v in out.items() if k in (TD_LOSS, TARGET_MEAN, "q_tot_mean")}


def params_of(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def nets(learner) -> dict[str, torch.nn.Module]:
    """Main and target networks of both modules."""
    agent, mixer = learner.module[AGENT_MODULE], learner.module[MIXER_MODULE]
    return {
        "agent": agent.nets,
        "agent_target": agent._target_nets,
        "mixer": mixer.mixer,
        "mixer_target": mixer._target_mixer,
    }


def same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    assert a.keys() == b.keys()
    return all(torch.equal(a[k], b[k]) for k in a)


def changed_keys(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> set[str]:
    return {k for k in a if not torch.equal(a[k], b[k])}


# ---------------------------------------------------------------------------- (a) TD target
def fake_q(dims: dict[str, Any], batch: dict[str, np.ndarray], seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Fixed live and target Q-values ``[B, T+1, N, A]`` with distinct argmaxes."""
    rng = np.random.default_rng(seed)
    b, t1 = batch[C.PRESENT].shape[:2]
    shape = (b, t1, dims["N"], dims["A"])
    return rng.normal(size=shape).astype(np.float32), rng.normal(size=shape).astype(np.float32)


def patch_agent_q(monkeypatch, learner, q_live: np.ndarray, q_target: np.ndarray) -> None:
    def _agent_q(b: dict[str, torch.Tensor], *, target: bool) -> torch.Tensor:
        # The learner works on the batch's used slots only (b's agent axis).
        return torch.from_numpy(q_target if target else q_live)[:, :, : b[C.PRESENT].shape[2]]

    monkeypatch.setattr(learner, "_agent_q", _agent_q)
    monkeypatch.setattr(learner, "_agent_q_pair", lambda b: (_agent_q(b, target=False), _agent_q(b, target=True)))


def hand_targets(
    batch: dict[str, np.ndarray],
    q_live: np.ndarray,
    q_target: np.ndarray,
    *,
    double_q: bool,
    bootstrap_truncation: bool = False,
):
    """``y [B, T]`` and VDN ``Q_tot [B, T]`` computed with explicit loops (no bootstrap term where the
    episode terminated, nor, unless ``bootstrap_truncation``, where it was truncated)."""
    done = batch[C.TERMINATED] if bootstrap_truncation else batch[C.TERMINATED] | batch[C.TRUNCATED]
    b, t_len = batch[C.REWARD].shape
    n = q_live.shape[2]
    y = np.zeros((b, t_len))
    q_tot = np.zeros((b, t_len))
    for i in range(b):
        for t in range(t_len):
            boot = 0.0
            for a in range(n):
                if batch[C.ACTIVE][i, t + 1, a]:
                    sel = q_live[i, t + 1, a] if double_q else q_target[i, t + 1, a]
                    boot += q_target[i, t + 1, a, int(np.argmax(sel))]
                if batch[C.ACTIVE][i, t, a]:
                    q_tot[i, t] += q_live[i, t, a, batch[C.ACTIONS][i, t, a]]
            y[i, t] = batch[C.REWARD][i, t] + GAMMA * (1.0 - done[i, t]) * boot
    return y, q_tot


def loss_mask(batch: dict[str, np.ndarray]) -> np.ndarray:
    return batch[C.FILLED] & batch[C.ACTIVE][:, :-1].any(-1)


@pytest.mark.parametrize("double_q", [True, False])
def test_td_target_matches_hand_computed(dims, monkeypatch, double_q: bool) -> None:
    learner = make_learner(mixer="vdn", double_q=double_q)
    batch = default_batch(dims, terminated=(True, False))
    q_live, q_target = fake_q(dims, batch, seed=3)
    patch_agent_q(monkeypatch, learner, q_live, q_target)
    y, q_tot = hand_targets(batch, q_live, q_target, double_q=double_q)
    y_other, _ = hand_targets(batch, q_live, q_target, double_q=not double_q)
    assert not np.allclose(y, y_other), "fixture must make double-Q and plain-Q targets differ"

    mask = loss_mask(batch)
    out = loss_only(learner, batch)
    np.testing.assert_allclose(out[TARGET_MEAN], y[mask].mean(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out[TD_LOSS], ((q_tot - y)[mask] ** 2).mean(), rtol=1e-5, atol=1e-6)

    # Element by element: keep only step (i, t) in the loss via `filled`.
    for i, t in zip(*np.nonzero(mask)):
        single = copy_batch(batch)
        single[C.FILLED][:] = False
        single[C.FILLED][i, t] = True
        out = loss_only(learner, single)
        np.testing.assert_allclose(out[TARGET_MEAN], y[i, t], rtol=1e-5, atol=1e-6, err_msg=f"y[{i}, {t}]")
        np.testing.assert_allclose(out[TD_LOSS], (q_tot[i, t] - y[i, t]) ** 2, rtol=1e-5, atol=1e-6)


def test_standardize_rewards_by_hand() -> None:
    reward = torch.tensor([[1.0, 2.0, 3.0], [4.0, 7.0, -9.0]])
    filled = torch.tensor([[True, True, True], [True, False, False]])
    # Filled rewards 1, 2, 3, 4: mean 2.5, std (Bessel) sqrt(5/3) = 1.2909944.
    std = (5.0 / 3.0) ** 0.5
    expected = [[(r - 2.5) / (std + 1e-5) for r in (1.0, 2.0, 3.0)], [(4.0 - 2.5) / (std + 1e-5), 0.0, 0.0]]
    got = standardize_rewards(reward, filled)
    np.testing.assert_allclose(got.numpy(), np.array(expected), rtol=1e-6)
    np.testing.assert_allclose(got.numpy()[0, 0], -1.1618950, rtol=1e-5)
    assert torch.equal(standardize_rewards(reward, torch.zeros_like(filled)), torch.zeros_like(reward))


def test_reward_standardization_in_td_target(dims, monkeypatch) -> None:
    """On a batch with padding: the learner's targets use (r - mean) / (std + 1e-5) over the filled
    steps of the whole batch (numpy's ddof=1 std), and the default config standardizes."""
    assert QMIXConfig().reward_standardization is True
    learner = make_learner(mixer="vdn", reward_standardization=True)
    long = make_episode(dims, presence(dims, T, SPANS), seed=1)
    short = make_episode(dims, presence(dims, 3, {0: (0, 3), 1: (1, 3)}), seed=2)
    batch = stack_episodes([long, short])
    batch[C.REWARD][:] = np.array([[0.5, -1.0, 2.0, 3.5], [1.0, 0.0, -2.5, 99.0]], dtype=batch[C.REWARD].dtype)
    assert not batch[C.FILLED][1, 3]  # the 99 is padding: outside mean and std
    q_live, q_target = fake_q(dims, batch, seed=7)
    patch_agent_q(monkeypatch, learner, q_live, q_target)
    r = batch[C.REWARD][batch[C.FILLED]].astype(np.float64)
    hand = copy_batch(batch)
    hand[C.REWARD] = np.where(batch[C.FILLED], (batch[C.REWARD] - r.mean()) / (r.std(ddof=1) + 1e-5), 0.0)
    y, q_tot = hand_targets(hand, q_live, q_target, double_q=True)
    mask = loss_mask(batch)
    out = loss_only(learner, batch)
    np.testing.assert_allclose(out[TARGET_MEAN], y[mask].mean(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out[TD_LOSS], ((q_tot - y)[mask] ** 2).mean(), rtol=1e-5, atol=1e-6)
    raw = loss_only(make_learner(mixer="vdn"), batch)  # make_config's default here: off
    assert raw[TARGET_MEAN] != pytest.approx(out[TARGET_MEAN], abs=1e-3)


def test_terminated_kills_bootstrap(dims, monkeypatch) -> None:
    learner = make_learner(mixer="vdn")
    batch = default_batch(dims, terminated=(True, False))
    # Slots active at the final observation of episode 0 even though it terminated: the
    # (1 - terminated) factor alone must remove the bootstrap.
    batch[C.ACTIVE][0, T] = batch[C.PRESENT][0, T]
    q_live, q_target = fake_q(dims, batch, seed=4)
    patch_agent_q(monkeypatch, learner, q_live, q_target)
    last = copy_batch(batch)
    last[C.FILLED][:] = False
    last[C.FILLED][0, T - 1] = True
    assert loss_only(learner, last)[TARGET_MEAN] == pytest.approx(float(batch[C.REWARD][0, T - 1]), abs=1e-6)

    # Truncated at the time limit: by default (the reference's rule) no bootstrap either; with
    # bootstrap_truncation the same step bootstraps from the target network's Q at t = T.
    trunc = copy_batch(last)
    trunc[C.TERMINATED][0, T - 1] = False
    trunc[C.TRUNCATED][0, T - 1] = True
    assert loss_only(learner, trunc)[TARGET_MEAN] == pytest.approx(float(batch[C.REWARD][0, T - 1]), abs=1e-6)
    boot = make_learner(mixer="vdn", bootstrap_truncation=True)
    patch_agent_q(monkeypatch, boot, q_live, q_target)
    y, _ = hand_targets(trunc, q_live, q_target, double_q=True, bootstrap_truncation=True)
    got = loss_only(boot, trunc)[TARGET_MEAN]
    assert got == pytest.approx(y[0, T - 1], abs=1e-5)
    assert abs(got - float(batch[C.REWARD][0, T - 1])) > 1e-3


# ---------------------------------------------------------------------------- (b) absent agents
def junk_where(batch: dict[str, np.ndarray], where: np.ndarray, seed: int) -> dict[str, np.ndarray]:
    """Copy of ``batch`` with large random observations (and actions) of ``(b, t, n)`` in ``where``."""
    rng = np.random.default_rng(seed)
    out = copy_batch(batch)
    ent = out[C.OBS_ENTITIES]
    ent[where] = 50.0 * rng.normal(size=ent[where].shape)
    out[C.OBS_ENTITY_MASK][where] = rng.integers(0, 2, out[C.OBS_ENTITY_MASK][where].shape)
    out[C.OBS_LAST_ACTION][where] = 9.0 * rng.random(out[C.OBS_LAST_ACTION][where].shape)
    step_where = where[:, :-1] & ~batch[C.ACTIVE][:, :-1]
    out[C.ACTIONS][step_where] = rng.integers(0, out[C.OBS_LAST_ACTION].shape[-1], step_where.sum())
    return out


@pytest.mark.parametrize("backbone", ["mlp", "attention"])
def test_absent_agent_does_not_change_loss(dims, backbone: str) -> None:
    learner = make_learner(backbone=backbone)  # real agent module, QMIX mixer
    batch = default_batch(dims, terminated=(False, False))
    before = {k: params_of(v) for k, v in nets(learner).items()}
    base = loss_only(learner, batch)

    # Every (episode, t, slot) without `active`: never-present slots, slot 2 before it enters,
    # slot 3's terminal (present but inactive) observation and the time after it left.
    inactive = ~batch[C.ACTIVE]
    assert (batch[C.PRESENT] & inactive).any(), "fixture must have present-but-inactive observations"
    other = loss_only(learner, junk_where(batch, inactive, seed=5))
    for key in (TD_LOSS, TARGET_MEAN, "q_tot_mean"):
        assert other[key] == pytest.approx(base[key], rel=1e-6, abs=1e-7), key

    # Sanity: the same junk in an active agent's observations does change the loss.
    live = np.zeros_like(inactive)
    live[0, 1, 0] = True
    assert loss_only(learner, junk_where(batch, live, seed=5))[TD_LOSS] != pytest.approx(base[TD_LOSS], rel=1e-4)
    assert all(same(before[k], params_of(v)) for k, v in nets(learner).items())


# ---------------------------------------------------------------------------- (c) masking
def test_loss_masks_filled_and_steps_without_active_agent(dims, monkeypatch) -> None:
    """Exact denominators: padding and no-active steps are neither summed nor counted."""
    learner = make_learner(mixer="vdn")
    long = make_episode(dims, presence(dims, T, SPANS), seed=1)
    # Episode of 3 steps in which no agent acts at t=1 (slot 0 leaves, slot 1 enters at t=2).
    short = make_episode(dims, presence(dims, 3, {0: (0, 1), 1: (2, 3)}), seed=2)
    assert not short[C.ACTIVE][1].any()
    batch = stack_episodes([long, short])
    assert not batch[C.FILLED][1, 3]
    mask = loss_mask(batch)
    assert mask.sum() == T + 2

    q_live, q_target = fake_q(dims, batch, seed=6)
    patch_agent_q(monkeypatch, learner, q_live, q_target)
    y, q_tot = hand_targets(batch, q_live, q_target, double_q=True)
    out = loss_only(learner, batch)
    assert out[TD_LOSS] == pytest.approx(((q_tot - y)[mask] ** 2).mean(), rel=1e-5)
    assert out[TARGET_MEAN] == pytest.approx(y[mask].mean(), rel=1e-5)

    # Junk in the masked steps (rewards, termination, an active agent on padding) changes nothing.
    junk = copy_batch(batch)
    junk[C.REWARD][1, 1] = 1e4  # no active agent at t=1
    junk[C.REWARD][1, 3] = -1e4  # padding
    junk[C.TERMINATED][1, 3] = True
    junk[C.ACTIVE][1, 4] = True  # padding observation
    junk[C.PRESENT][1, 4] = True
    assert loss_only(learner, junk) == pytest.approx(out, rel=1e-6)


@pytest.mark.parametrize("backbone", ["mlp", "attention"])
def test_padding_does_not_change_loss_real_modules(dims, backbone: str) -> None:
    """Stacked (padded) batch loss == count-weighted mean of the per-episode losses."""
    learner = make_learner(backbone=backbone)
    long = make_episode(dims, presence(dims, T, SPANS), seed=1)
    short = make_episode(dims, presence(dims, 2, {0: (0, 2), 1: (0, 2), 5: (1, 2)}), seed=2)
    losses, counts = [], []
    for ep in (long, short):
        single = stack_episodes([ep])
        losses.append(loss_only(learner, single)[TD_LOSS])
        counts.append(loss_mask(single).sum())
    batch = stack_episodes([long, short])
    expected = float(np.dot(losses, counts) / np.sum(counts))
    assert loss_only(learner, batch)[TD_LOSS] == pytest.approx(expected, rel=1e-5)

    # Junk observations / rewards on the padded steps of the short episode change nothing.
    pad_obs = np.zeros(batch[C.PRESENT].shape, bool)
    pad_obs[1, 3:] = True
    junk = junk_where(batch, pad_obs, seed=7)
    junk[C.REWARD][1, 2:] = 1e3
    assert loss_only(learner, junk)[TD_LOSS] == pytest.approx(expected, rel=1e-5)


# ---------------------------------------------------------------------------- (d) gradients
class GradSpy:
    """Wraps ``compute_gradients`` / ``apply_gradients``: global norms of raw and applied grads."""

    def __init__(self, learner) -> None:
        self.raw_norm = self.applied_norm = None
        self.raw: dict[Any, torch.Tensor] = {}
        compute, apply = learner.compute_gradients, learner.apply_gradients

        def compute_gradients(*args: Any, **kwargs: Any):
            grads = compute(*args, **kwargs)
            self.raw = {k: g.detach().clone() for k, g in grads.items() if g is not None}
            self.raw_norm = float(torch.linalg.vector_norm(torch.cat([g.flatten() for g in self.raw.values()])))
            return grads

        def apply_gradients(grads: dict) -> None:
            self.applied = {k: g.detach().clone() for k, g in grads.items() if g is not None}
            vals = [g.flatten() for g in self.applied.values()]
            self.applied_norm = float(torch.linalg.vector_norm(torch.cat(vals)))
            apply(grads)

        learner.compute_gradients = compute_gradients
        learner.apply_gradients = apply_gradients


def test_one_update_changes_agent_and_mixer(dims) -> None:
    learner = make_learner()
    spy = GradSpy(learner)
    before = {k: params_of(v) for k, v in nets(learner).items()}
    learner.update_from_arrays(default_batch(dims))
    after = {k: params_of(v) for k, v in nets(learner).items()}
    # Grads reach every parameter tensor of both modules, and both optimizers step.
    params = {
        learner.get_param_ref(p): f"{mid}.{name}"
        for mid in (AGENT_MODULE, MIXER_MODULE)
        for name, p in learner.module[mid].named_parameters()
        if p.requires_grad
    }
    assert {n.split(".")[0] for n in params.values()} == {AGENT_MODULE, MIXER_MODULE}
    got = {params[k] for k, g in spy.raw.items() if g.abs().sum() > 0}
    assert got == set(params.values()), f"no gradient for {sorted(set(params.values()) - got)}"
    for key in ("agent", "mixer"):
        assert changed_keys(before[key], after[key]) == set(before[key]), key


def test_gradient_clipping_applied(dims) -> None:
    """Regression: clipping by handing gradient tensors to clip_grad_norm_ (which reads their
    `.grad`, None) clipped nothing and logged grad_norm 0."""
    clip = 1e-6
    learner = make_learner(grad_clip=clip)
    spy = GradSpy(learner)
    before = {k: params_of(nets(learner)[k]) for k in ("agent", "mixer")}
    metrics = learner.update_from_arrays(default_batch(dims))[ALL_MODULES]
    assert spy.raw_norm > 100 * clip
    assert float(metrics[GRAD_NORM]) == pytest.approx(spy.raw_norm, rel=1e-4), "grad_norm logs the pre-clip norm"
    assert spy.applied_norm <= clip * (1 + 1e-4)
    # RMSprop's first step moves each parameter by lr*g/(sqrt((1-alpha) g^2) + eps) <= lr*|g|/eps.
    cfg = learner.config
    bound = cfg.lr * clip / cfg.rmsprop_eps * (1 + 1e-3)
    for key in ("agent", "mixer"):
        after = params_of(nets(learner)[key])
        step = max(float((after[k] - before[key][k]).abs().max()) for k in after)
        assert step <= bound, f"{key}: parameter moved {step:.3g} > {bound:.3g}"


@pytest.mark.parametrize("mode", ["value", "norm"])
def test_grad_clip_by_is_rllibs(dims, mode: str) -> None:
    """``grad_clip_by`` picks RLlib's clipping: elementwise (``value``) or per tensor (``norm``)."""
    clip = 1e-4
    learner = make_learner(grad_clip=clip, grad_clip_by=mode)
    spy = GradSpy(learner)
    metrics = learner.update_from_arrays(default_batch(dims))[ALL_MODULES]
    assert float(metrics[GRAD_NORM]) == pytest.approx(spy.raw_norm, rel=1e-4), "grad_norm logs the pre-clip norm"
    for k, raw in spy.raw.items():
        applied = spy.applied[k]
        if mode == "value":
            torch.testing.assert_close(applied, raw.clamp(-clip, clip))
        else:
            norm = float(raw.norm())
            expected = raw * (clip / norm) if norm > clip else raw
            torch.testing.assert_close(applied, expected, rtol=1e-5, atol=1e-12)
    assert any(float(g.abs().max()) > clip for g in spy.raw.values())  # something was clipped


def test_bad_grad_clip_by_names_field_and_allowed() -> None:
    with pytest.raises(ValueError, match=r"grad_clip_by.*l1.*'value', 'norm', or 'global_norm'"):
        make_config(grad_clip_by="l1")  # RLlib's own check, in training()
    cfg = make_config()
    cfg.grad_clip_by = "l1"  # set around training(): our check in validate()
    with pytest.raises(ValueError, match=r"QMIXConfig.grad_clip_by='l1'.*'global_norm', 'norm', 'value'"):
        cfg.validate()


# ---------------------------------------------------------------------------- (e) target networks
def test_update_target_networks(dims) -> None:
    learner = make_learner()
    ns = nets(learner)
    assert same(params_of(ns["agent"]), params_of(ns["agent_target"]))
    assert same(params_of(ns["mixer"]), params_of(ns["mixer_target"]))
    assert all(not p.requires_grad for k in ("agent_target", "mixer_target") for p in ns[k].parameters())
    initial = {k: params_of(v) for k, v in ns.items()}

    batch = default_batch(dims)
    learner.update_from_arrays(batch)
    learner.update_from_arrays(batch)
    for key in ("agent", "mixer"):
        assert same(params_of(ns[f"{key}_target"]), initial[f"{key}_target"]), f"{key} target moved in an update"
        assert changed_keys(initial[key], params_of(ns[key])) == set(initial[key]), key

    learner.update_target_networks()
    copied = {k: params_of(v) for k, v in ns.items()}
    for key in ("agent", "mixer"):
        assert same(copied[key], copied[f"{key}_target"]), key

    # A copy, not an alias: the next update moves main but leaves the target where it was.
    learner.update_from_arrays(batch)
    for key in ("agent", "mixer"):
        assert same(params_of(ns[f"{key}_target"]), copied[f"{key}_target"]), key
        assert not same(params_of(ns[key]), copied[key]), key


def test_after_gradient_based_update_copies_targets_every_freq_episodes(dims) -> None:
    """RLlib's hook runs the target copy: only once target_network_update_freq episodes were added."""
    from ray.rllib.utils.metrics import NUM_ENV_STEPS_SAMPLED_LIFETIME, NUM_EPISODES_LIFETIME

    learner = make_learner(target_network_update_freq=10)
    ns = nets(learner)
    learner.update_from_arrays(default_batch(dims))

    def hook(episodes: int) -> None:
        learner.after_gradient_based_update(
            timesteps={NUM_EPISODES_LIFETIME: episodes, NUM_ENV_STEPS_SAMPLED_LIFETIME: 0}
        )

    hook(9)  # 9 episodes since the start: not yet
    assert not same(params_of(ns["agent"]), params_of(ns["agent_target"]))
    assert (learner.num_target_updates, learner.episodes_at_last_target_update) == (0, 0)
    hook(10)
    assert same(params_of(ns["agent"]), params_of(ns["agent_target"]))
    assert same(params_of(ns["mixer"]), params_of(ns["mixer_target"]))
    assert (learner.num_target_updates, learner.episodes_at_last_target_update) == (1, 10)
    learner.update_from_arrays(default_batch(dims))
    hook(19)  # 9 since the last copy
    assert learner.num_target_updates == 1 and not same(params_of(ns["agent"]), params_of(ns["agent_target"]))
    hook(20)
    assert (learner.num_target_updates, learner.episodes_at_last_target_update) == (2, 20)


# ---------------------------------------------------------------------------- (f) GRU resets
def obs_of(b: dict[str, torch.Tensor], slot: int, t0: int) -> dict[str, torch.Tensor]:
    """The slot's observation dict ``[B, T+1-t0, ...]`` for the agent module."""
    ent = b[C.OBS_ENTITIES][:, t0:, slot]
    bsz, t = ent.shape[:2]
    return {
        Keys.ENTITIES: ent,
        Keys.ENTITY_MASK: b[C.OBS_ENTITY_MASK][:, t0:, slot],
        Keys.LAST_ACTION: b[C.OBS_LAST_ACTION][:, t0:, slot],
        Keys.ENTITY_LAST_ACTION: b[C.OBS_ENTITY_LAST_ACTION][:, t0:, slot],
        Keys.ENTITY_TYPE: b[C.ENTITY_TYPE][:, None].expand(bsz, t, -1),
    }


@pytest.mark.parametrize("backbone", ["mlp", "attention"])
@pytest.mark.parametrize("target", [False, True])
def test_entering_agent_starts_from_fresh_state(dims, backbone: str, target: bool) -> None:
    learner = make_learner(backbone=backbone)
    agent = learner.module[AGENT_MODULE]
    ep = make_episode(dims, presence(dims, T, {0: (0, T), 2: (2, T)}), seed=8)
    # Non-zero junk before slot 2 enters (as padding could hold): a fresh start must ignore it.
    rng = np.random.default_rng(9)
    ep[C.OBS_ENTITIES][:2, 2] = rng.normal(size=ep[C.OBS_ENTITIES][:2, 2].shape)
    ep[C.OBS_ENTITY_MASK][:2, 2] = 1
    b = learner._tensors(stack_episodes([ep, ep]))
    unroll: Callable[[dict], dict] = agent.forward_target if target else agent.compute_q_values

    with torch.no_grad():
        q = learner._agent_q(b, target=target)  # [B, T+1, N, A]
        fresh = unroll({Columns.OBS: obs_of(b, 2, 2)})[QF_PREDS]
        carried = unroll({Columns.OBS: obs_of(b, 2, 0)})[QF_PREDS][:, 2:]
        from_start = unroll({Columns.OBS: obs_of(b, 0, 0)})[QF_PREDS]
    torch.testing.assert_close(q[:, 2:, 2], fresh, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(carried, fresh, atol=1e-4), "sanity: without a reset the state would carry over"
    # An agent present from t=0 is unrolled without resets.
    torch.testing.assert_close(q[:, :, 0], from_start, rtol=1e-5, atol=1e-6)


# ---------------------------------------------------------------------------- (g) packed unroll
def loss_and_grads(learner, batch: dict[str, np.ndarray]) -> tuple[float, dict[Any, torch.Tensor]]:
    """TD loss and raw gradients of one update on ``batch``; the parameters are left as they were."""
    spy = GradSpy(learner)
    out = loss_only(learner, batch)
    return out[TD_LOSS], spy.raw


def test_native_attention_update_equals_torch_path(dims, monkeypatch: pytest.MonkeyPatch) -> None:
    """One attention update on a fixed batch gives the same loss and gradients (1e-5) with the
    native kernel (rllib_ff.modules.native) as with the pure-torch path it replaces."""
    from rllib_ff.modules import attention_rows, native

    if not native.ENABLED:
        pytest.skip(f"{native.ENV_VAR}=0: the native kernel is off")
    learner = make_learner(backbone="attention", rnn_input_dim=16, rnn_hidden_dim=16, attn_embed_dim=32, n_heads=4)
    assert attention_rows.native_kernel(32, torch.float32, torch.device("cpu")) is not None, "the kernel did not build"
    long = make_episode(dims, presence(dims, 6, {0: (0, 6), 1: (2, 6), 2: (0, 3), 3: (5, 6)}), seed=21)
    short = make_episode(dims, presence(dims, 3, {0: (0, 3), 4: (1, 3), 2: (0, 0)}), terminated=True, seed=22)
    batch = stack_episodes([long, short, long])
    loss, grads = loss_and_grads(learner, batch)
    monkeypatch.setattr(native, "ENABLED", False)
    torch_loss, torch_grads = loss_and_grads(learner, batch)
    assert loss == pytest.approx(torch_loss, rel=1e-5, abs=1e-5)
    assert grads.keys() == torch_grads.keys()
    for k in grads:  # 1e-5 of each parameter's largest gradient (some are ~1e-5 themselves)
        scale = float(torch_grads[k].abs().max())
        torch.testing.assert_close(grads[k], torch_grads[k], rtol=1e-5, atol=1e-5 * scale)


@pytest.mark.parametrize("backbone", ["mlp", "attention"])
def test_packed_unroll_matches_stepwise_reference(dims, backbone: str) -> None:
    """The packed unroll (present steps only) gives the loss and gradients of the slow reference
    (every slot unrolled over all steps with resets) on a batch with entering, leaving and
    absent agents and padded steps."""
    learner = make_learner(backbone=backbone, rnn_input_dim=16, rnn_hidden_dim=16, attn_embed_dim=16, n_heads=4)
    long = make_episode(dims, presence(dims, 6, {0: (0, 6), 1: (2, 6), 2: (0, 3), 3: (5, 6)}), seed=11)
    short = make_episode(dims, presence(dims, 3, {0: (0, 3), 4: (1, 3), 2: (0, 0)}), terminated=True, seed=12)
    batch = stack_episodes([long, short, long])
    loss, grads = loss_and_grads(learner, batch)
    learner.reference_unroll = True  # the learner's own switch: every agent-Q path takes the reference
    ref_loss, ref_grads = loss_and_grads(learner, batch)
    assert loss == pytest.approx(ref_loss, rel=1e-5, abs=1e-5)
    assert grads.keys() == ref_grads.keys()
    for k in grads:
        torch.testing.assert_close(grads[k], ref_grads[k], rtol=1e-5, atol=1e-5)


def test_slot_with_two_spans_uses_the_reference(dims, monkeypatch) -> None:
    """A slot absent between two spans is re-initialised at each entry: the packed path declines."""
    learner = make_learner()
    present = presence(dims, T, {0: (0, T)})
    present[[0, 3, 4], 1] = True  # slot 1: t=0, then again from t=3
    batch = stack_episodes([make_episode(dims, present, seed=13)])
    calls = []
    reference = learner._agent_q_reference

    def spy(b: dict[str, torch.Tensor], *, target: bool) -> torch.Tensor:
        calls.append(target)
        return reference(b, target=target)

    monkeypatch.setattr(learner, "_agent_q_reference", spy)
    loss_only(learner, batch)
    assert sorted(calls) == [False, True]


# ---------------------------------------------------------------------------- the time limit
class ThreeStepLimit(TwoStepGame):
    """Two agents, reward 1 every step, ended by a time limit after 3 steps (truncated, never
    terminated): the env of the ``bootstrap_truncation`` test."""

    T_MAX = 3

    def step(self, action_dict: dict) -> tuple[dict, dict, dict, dict, dict]:
        acts = {aid: int(action_dict[aid]) for aid in AGENTS}
        self._t += 1
        self._return += 1.0
        limit = self._t == self.T_MAX
        if limit:
            self.agents = []
        terms = {**dict.fromkeys(AGENTS, False), "__all__": False}
        truncs = {**dict.fromkeys(AGENTS, limit), "__all__": limit}
        infos = {aid: {TEAM_RETURN: self._return} for aid in AGENTS}
        return self._obs(acts), dict.fromkeys(AGENTS, 1.0), terms, truncs, infos


@pytest.mark.parametrize("bootstrap_truncation", [False, True])
def test_time_limit_is_terminal_unless_bootstrap_truncation(bootstrap_truncation: bool) -> None:
    """An episode of a 3-step env, sampled by RLlib's runner and converted as training does: its
    last TD target is the reward alone by default (the time limit is terminal, the reference's
    rule), and reward + gamma * Q_tot_target(s_3) with ``bootstrap_truncation=True``; the first two
    targets bootstrap either way."""
    from ray.rllib.env.multi_agent_env_runner import MultiAgentEnvRunner

    cfg = (
        QMIXConfig()
        .environment(ThreeStepLimit)
        .env_runners(num_env_runners=0, num_envs_per_env_runner=1)
        .training(
            train_batch_size=1,
            **MINI_WIDTHS,
            gamma=GAMMA,
            reward_standardization=False,
            bootstrap_truncation=bootstrap_truncation,
        )
        .debugging(seed=0)
    )
    cfg.validate()
    assert QMIXConfig().bootstrap_truncation is False  # the default: the reference's rule
    runner = MultiAgentEnvRunner(config=cfg)
    try:
        (episode,) = runner.sample(num_episodes=1, explore=True)
    finally:
        runner.stop()
    arrays = episode_to_arrays(episode, agent_ids=list(AGENTS))
    assert arrays[C.TRUNCATED].tolist() == [False, False, True] and not arrays[C.TERMINATED].any()
    torch.manual_seed(0)
    learner = cfg.build_learner()
    # Perturb the target mixer so that Q_tot_target(s) cannot be 0 by accident.
    with torch.no_grad():
        for p in learner.module[MIXER_MODULE]._require_target().parameters():
            p.add_(0.5)
    targets = []
    for t in range(3):
        one = stack_episodes([arrays])
        one[C.FILLED][:] = False
        one[C.FILLED][0, t] = True
        targets.append(loss_only(learner, one)[TARGET_MEAN])
    for t in range(2):
        assert abs(targets[t] - 1.0) > 1e-3, f"step {t} must bootstrap"
    if bootstrap_truncation:
        assert abs(targets[2] - 1.0) > 1e-3
    else:
        assert targets[2] == pytest.approx(1.0, abs=1e-6)
