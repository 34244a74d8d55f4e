"""What an agent slot does while its agent is absent: two rules, chosen by ``absent_agents``.

MPEv2's agents enter and leave mid-episode, and the authors' reference code (a pymarl fork)
runs every agent slot of the capacity at every step, present or not. The two rules:

- ``"masked"`` (this library's rule): an absent agent contributes nothing. The learner encodes
  and unrolls an agent's steps only from the step it first appears, its GRU starting there from
  the initial (zero) state; the mixer zeroes absent agents' Q-values and their rows of the first
  mixing matrix, so ``Q_tot`` does not depend on them.
- ``"reference"`` (the reference's QMIX-MLP): every agent slot's Q-value is computed at every
  step, from the all-zero observation where the agent is absent (zero entity rows, zero mask,
  zero last action), its GRU running from the episode's first step and never reset on entry;
  the mixer mixes all ``N`` slots (an absent slot's chosen action is ``no_action``, 0, the
  action stored for it; the reference's runner draws an epsilon-greedy action for it, which the
  env ignores). So an agent entering at env step ``t`` starts from :func:`entry_state` ``(t)``,
  the GRU state after ``t`` steps on the zero observation, on env runners
  (:class:`rllib_ff.connectors.EntryState`) and in evaluation rollouts alike. MLP backbone only:
  the reference's attention agent zeroes absent agents' Q-values and its mixer masks them, as
  ``"masked"`` does.

The rule is a key of the agent module's ``model_config`` (:data:`MODEL_CONFIG_KEY`; missing:
``"masked"``), so a checkpoint says which one it was trained with.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from rllib_ff.contract import Keys

#: Allowed values of ``absent_agents`` (the first is the default).
ABSENT_AGENTS = ("masked", "reference")
#: The agent module's ``model_config`` key holding the rule.
MODEL_CONFIG_KEY = "absent_agents"


def absent_agents_rule(model_config: Mapping[str, Any] | None) -> str:
    """The rule an agent module's ``model_config`` names (default ``"masked"``); bad values raise."""
    rule = (model_config or {}).get(MODEL_CONFIG_KEY) or ABSENT_AGENTS[0]
    if rule not in ABSENT_AGENTS:
        raise ValueError(f"model_config[{MODEL_CONFIG_KEY!r}]={rule!r} is not allowed; allowed: {list(ABSENT_AGENTS)}")
    return rule


def entry_state(module: Any, t: int) -> dict[str, torch.Tensor]:
    """The recurrent state ``{HIDDEN_STATE: [H]}`` of an agent of ``module`` (a
    ``QMIXAgentModule``) that first appears at env step ``t``: the initial state under
    ``"masked"`` (or at ``t = 0``), else the GRU state after ``t`` steps on the zero observation."""
    init = module.get_initial_state()
    if t <= 0 or absent_agents_rule(module.model_config) == ABSENT_AGENTS[0]:
        return init
    (key,) = init
    space = module.observation_space
    n_rows, n_features = space[Keys.ENTITIES].shape
    device = next(module.nets.parameters()).device  # a learner's module may be on a GPU
    with torch.no_grad():
        x = module.nets["encoder"](
            torch.zeros(1, n_rows, n_features, device=device),
            torch.zeros(1, n_rows, dtype=torch.bool, device=device),
            torch.zeros(1, int(module.action_space.n), device=device),
        )
        h = init[key].reshape(1, -1).to(dtype=x.dtype, device=device)
        for _ in range(int(t)):
            h = module.nets["gru"](x, h)
    return {key: h[0]}


__all__ = ["ABSENT_AGENTS", "MODEL_CONFIG_KEY", "absent_agents_rule", "entry_state"]
