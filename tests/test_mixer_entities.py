"""``mixer_entities``: which state rows the attention mixer (``flex_qmix``) attends. "agents" (the
default) is the reference code's computation: its MPEv2 envs mark only living agents present in the
mask its mixer attends with, so non-agent entities never reach its mixer."""

from __future__ import annotations

import pytest
import torch
from conftest import TINY_OVERRIDES

from rllib_ff.experiment import build_config
from rllib_ff.qmix.constants import MIXER_MODULE


def mixer_of(entities: str | None, env: str = "tag"):
    overrides = dict(TINY_OVERRIDES)
    if entities is not None:
        overrides["mixer_entities"] = entities
    cfg = build_config(env, "qmix_attention", seed=0, overrides=overrides)
    torch.manual_seed(0)
    return cfg, cfg.get_multi_rl_module_spec().build()[MIXER_MODULE]


def tag_state(seed: int = 0) -> dict[str, torch.Tensor]:
    """One step of a Tag-shaped state: agent slots 0-2 and adversaries 0-1 present."""
    cfg, _ = mixer_of(None)
    info = cfg.env_info()
    e, f, n = info.n_entities, info.n_features, info.n_agents
    g = torch.Generator().manual_seed(seed)
    mask = torch.zeros(1, 1, e, dtype=torch.int8)
    mask[..., :3] = 1
    mask[..., n : n + 2] = 1
    state = torch.randn(1, 1, e, f, generator=g) * mask.unsqueeze(-1)
    last = torch.full((1, 1, e), -1, dtype=torch.int8)
    last[..., :3] = torch.tensor([1, 4, 2], dtype=torch.int8)
    present = torch.zeros(1, 1, n, dtype=torch.bool)
    present[..., :3] = True
    return {"state": state, "state_mask": mask, "state_last_action": last, "agent_present": present, "n": n}


def q_tot(mixer, s: dict[str, torch.Tensor], n_used: int | None = None) -> torch.Tensor:
    """``q_tot`` of the step, over the first ``n_used`` agent slots (the learner passes the slots up to
    the last one present in its batch; default all)."""
    n = s["n"] if n_used is None else n_used
    present = s["agent_present"][..., :n]
    state = mixer.state_input(s["state"], s["state_mask"], s["state_last_action"], present)
    q = torch.linspace(-1.0, 2.0, n).reshape(1, 1, -1)
    with torch.no_grad():
        return mixer.mix(q, state, present)


def test_default_is_the_references_agents_only() -> None:
    cfg, mixer = mixer_of(None)
    assert cfg.mixer_entities == "agents" and mixer.mixer_entities == "agents"
    assert cfg.mixer_model_config()["mixer_entities"] == "agents"


@pytest.mark.parametrize("entities", ["agents", "all"])
def test_non_agent_rows_reach_the_mixer_only_with_all(entities: str) -> None:
    """Moving an adversary changes q_tot with "all" and leaves it exactly unchanged with "agents";
    moving an agent changes it with both."""
    _, mixer = mixer_of(entities)
    s = tag_state()
    base = q_tot(mixer, s)
    adv = {**s, "state": s["state"].clone()}
    adv["state"][..., s["n"], -4:] += 1.5  # adversary 0's position and velocity
    agent = {**s, "state": s["state"].clone()}
    agent["state"][..., 0, -4:] += 1.5
    assert not torch.allclose(q_tot(mixer, agent), base)
    for n_used in (None, 3):  # every slot, and only the slots up to the last present one
        if entities == "agents":
            assert torch.equal(q_tot(mixer, adv, n_used), q_tot(mixer, s, n_used))
        else:
            assert not torch.allclose(q_tot(mixer, adv, n_used), q_tot(mixer, s, n_used))


def test_refil_groups_leave_non_agent_rows_out_with_agents() -> None:
    """REFIL's imagined w1 rows attend their group's rows; with "agents" no non-agent row is in any
    group mask, with "all" the non-agent rows of a group are."""
    s = tag_state()
    n = s["n"]
    e = s["state"].shape[2]
    group = torch.zeros(1, e, dtype=torch.long)
    group[:, 1::2] = 1
    agent_group = (group[:, None, :n] == 0).expand(1, 1, n)
    for entities in ("agents", "all"):
        _, mixer = mixer_of(entities)
        masks = mixer.imagined_groups(group, agent_group, s["state"], s["state_mask"], n)["group_masks"]
        others = torch.cat([m[..., n:] for m in masks]).any()
        assert bool(others) == (entities == "all")


def test_bad_mixer_entities_names_the_field() -> None:
    cfg, _ = mixer_of(None)
    cfg.training(mixer_entities="landmarks")
    with pytest.raises(ValueError, match=r"mixer_entities='landmarks' is not allowed; allowed: \['agents', 'all'\]"):
        cfg.validate()
