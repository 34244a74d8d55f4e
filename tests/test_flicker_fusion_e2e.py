"""FlickerFusion in QMIX end to end: the connector runs on the env runner and writes the dropped
view into the replayed episodes; one checkpoint evaluates in every domain with the same
parameters; configuration errors name the field."""

from __future__ import annotations

from pathlib import Path

import mpev2
import numpy as np
import pytest
from conftest import TINY_OVERRIDES

import rllib_ff
from rllib_ff.configs import METHODS
from rllib_ff.experiment import build_config
from rllib_ff.qmix.episodes import EpisodeCols as C

TINY = {**TINY_OVERRIDES, "epsilon": [[0, 1.0], [1000, 0.05]]}


def test_ff_methods_registered():
    for m in ("ff_mlp", "ff_attention", "ff_mlp_noda", "ff_attention_noda"):
        cfg = build_config("spread", m, overrides=TINY, num_env_runners=0)
        cfg.validate()
        assert cfg.flicker_fusion_config["enabled"] is True
        assert cfg.flicker_fusion_config["mode"] == ("uniform" if m.endswith("noda") else "domain_aware")
        assert cfg.ff_layout() == ((7, 7), (4, 4))
    assert build_config("spread", "qmix_mlp", overrides=TINY).ff_layout() is None
    assert set(METHODS) >= {"qmix_mlp", "qmix_attention", "ff_mlp", "ff_attention", "ff_mlp_noda", "ff_attention_noda"}


@pytest.mark.parametrize(
    ("kwargs", "words"),
    [({"mode": "sometimes"}, ["mode", "domain_aware", "uniform"]), ({"enabled": "yes"}, ["enabled", "bool"])],
)
def test_bad_flicker_fusion_values(kwargs, words):
    cfg = build_config("spread", "ff_mlp", overrides=TINY, num_env_runners=0).flicker_fusion(**kwargs)
    with pytest.raises(ValueError) as err:
        cfg.validate()
    for w in words:
        assert w in str(err.value)


@pytest.mark.slow
def test_ff_trains_and_evaluates_everywhere_with_same_parameters(ray_session, tmp_path: Path):
    cfg = build_config("spread", "ff_mlp", seed=0, overrides=TINY, num_env_runners=1).evaluation(evaluation_duration=2)
    algo = cfg.build_algo()
    try:
        pieces = algo.env_runner_group.foreach_env_runner(
            lambda r: [type(c).__name__ for c in r._env_to_module.connectors], local_env_runner=False
        )[0]
        assert pieces[0] == "EntityDropout"
        for _ in range(2):
            algo.train()
        # Replayed episodes hold the dropped view: training-mode dropout hides entities that the
        # (never dropped) mixer state shows.
        batch = algo.replay.sample(len(algo.replay))
        seen = batch[C.OBS_ENTITY_MASK].sum(-1)  # [B, T+1, N]
        in_state = batch[C.STATE_MASK].sum(-1)[:, :, None]  # [B, T+1, 1]
        present = batch[C.PRESENT]
        assert (seen[present] <= np.broadcast_to(in_state, seen.shape)[present]).all()
        assert (seen[present] < np.broadcast_to(in_state, seen.shape)[present]).any()
        # The live algorithm through rllib_ff.evaluate: the same dropout and episodes as algo.evaluate().
        live = rllib_ff.evaluate(algo, "spread", "in_domain", episodes=2)
        assert live.returns == algo.evaluate()["env_runners"]["team_returns"]
        path = tmp_path / "ckpt"
        algo.save_to_path(str(path))
    finally:
        algo.stop()
    results = {d: rllib_ff.evaluate(path, "spread", d, episodes=2, seed=7) for d in mpev2.DOMAINS}
    params = {r.n_params for r in results.values()}
    assert len(params) == 1 and params.pop() > 0
    for r in results.values():
        assert all(np.isfinite(r.returns))
    again = rllib_ff.evaluate(path, "spread", "ood1", episodes=2, seed=7)
    assert again.returns == results["ood1"].returns


def test_reference_draw_on_a_real_env_runner():
    """Episodes stored by RLlib's MultiAgentEnvRunner (8 envs, episodes ending and restarting within
    one sample() call): never a view without targets or other agents, one count per composition
    shared by the agents, draws made at every episode's reset observation (not all full view), and
    FlickerFusion's composition weights on the training runner. scripts/ff_dropout_stats.py measures
    the statistics on many episodes."""
    from ray.rllib.env.multi_agent_env_runner import MultiAgentEnvRunner

    from rllib_ff.qmix.constants import AGENT_MODULE

    cfg = build_config("spread", "ff_mlp", seed=0, overrides=TINY | {"num_envs_per_env_runner": 8}, num_env_runners=0)
    cfg.validate()
    assert cfg.env_config["composition_weights"] == "flicker_fusion"
    runner = MultiAgentEnvRunner(config=cfg)
    runner.module[AGENT_MODULE].epsilon = 1.0
    episodes = [ep for ep in runner.sample(num_episodes=24, explore=True) if ep.is_done]
    assert len({ep.id_ for ep in episodes}) == len(episodes) >= 24
    full_view = []
    for ep in episodes:
        by_composition: dict[tuple, set] = {}
        for aid, sa in ep.agent_episodes.items():
            obs = sa.get_observations(slice(None))
            present = obs["state_mask"].reshape(-1, 2, 7).sum(-1)
            visible = obs["entity_mask"].reshape(-1, 2, 7).sum(-1)
            assert np.all(visible[:, 1] >= 1)
            assert np.all(visible[present[:, 0] >= 2, 0] >= 2)
            for p, v in zip(map(tuple, present), map(tuple, present - visible)):
                by_composition.setdefault(p, set()).add(v)
            if aid == "agent_0":
                full_view.append(bool(np.all(present == visible)))
        assert all(len(v) == 1 for v in by_composition.values()), by_composition
    assert np.mean(full_view) < 0.5, full_view


@pytest.mark.parametrize("domain", ["in_domain", "ood1", "ood2"])
def test_runner_connector_takes_its_envs_intra_max(domain: str) -> None:
    """The EntityDropout piece an env runner builds reads intra_max from that runner's env (its
    domain), which the "without DA" evaluation rule's count range needs; a regression left it at 0."""
    from conftest import mpev2_intra_max
    from ray.rllib.env.multi_agent_env_runner import MultiAgentEnvRunner

    from rllib_ff.connectors import EntityDropout

    cfg = build_config("spread", "ff_mlp_noda", seed=0, overrides=TINY, num_env_runners=0)
    cfg.environment(env_config={**cfg.env_config, "domain": domain})
    runner = MultiAgentEnvRunner(config=cfg)
    try:
        (piece,) = [c for c in runner._env_to_module.connectors if isinstance(c, EntityDropout)]
        assert list(piece._layout.intra_max) == mpev2_intra_max("spread", domain)
        assert domain == "in_domain" or any(mpev2_intra_max("spread", domain))  # the check has teeth
    finally:
        runner.stop()
