"""MPEv2: six 2-D particle environments whose entities enter (and may leave) mid-episode.

Public API:

- ``ENVS``, ``DOMAINS``; ``n_train(env) -> {type_name: int}`` (in-domain maximum per type);
- ``parallel_env(env, domain="in_domain", *, evaluation=False, render_mode=None,
  max_entities=None)`` -> PettingZoo ``ParallelEnv``;
- ``MPEv2Env(config)`` -> RLlib ``MultiAgentEnv`` (imports ray on first use) and
  ``register_rllib_envs()`` for the ``"mpev2/<env>"`` ids;
- ``Domain`` for custom compositions (e.g. with entities that leave), ``Keys`` for the
  observation keys.

See ``mpev2.core`` for the observation layout and ``mpev2.scenarios.<env>`` for each env.
"""

from __future__ import annotations

from typing import Any

from mpev2.core import Keys
from mpev2.domains import DOMAINS, ENTITY_TYPES, ENVS, Domain, n_train
from mpev2.pettingzoo_env import MPEv2ParallelEnv, parallel_env

__all__ = [
    "DOMAINS",
    "ENTITY_TYPES",
    "ENVS",
    "Domain",
    "Keys",
    "MPEv2Env",
    "MPEv2ParallelEnv",
    "n_train",
    "parallel_env",
    "register_rllib_envs",
]


def __getattr__(name: str) -> Any:
    # Lazy: only the RLlib side needs ray; PettingZoo users never import it.
    if name in ("MPEv2Env", "register_rllib_envs"):
        from mpev2 import rllib_env

        return getattr(rllib_env, name)
    raise AttributeError(f"module 'mpev2' has no attribute {name!r}")
