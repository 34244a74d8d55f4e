"""rllib_ff: QMIX (and FlickerFusion) on Ray RLlib's new API stack, over MPEv2.

- ``QMIX``, ``QMIXConfig``: QMIX over a dynamic agent set (``rllib_ff.qmix``);
- ``evaluate(checkpoint_or_algo, env, domain, episodes=15, seed=None)``: greedy team returns of a
  checkpoint's (or a live QMIX algorithm's) agent module in any MPEv2 domain, by default on the
  episodes ``algo.evaluate()`` plays (``rllib_ff.evaluation``).

Importing the package registers the ``"mpev2/<env>"`` env ids with ``ray.tune`` and filters the
known-harmless Ray/RLlib warnings (``rllib_ff.logs``).
"""

from __future__ import annotations

from mpev2 import register_rllib_envs
from mpev2.rllib_env import ENV_ID

from rllib_ff.contract import register_env_family
from rllib_ff.evaluation import EvalResult, evaluate
from rllib_ff.logs import install_log_filters
from rllib_ff.qmix.qmix import QMIX, QMIXConfig

install_log_filters()  # the warnings come when a config is validated or built, not at import

register_rllib_envs()
register_env_family(ENV_ID.format(""), register_rllib_envs)  # Ray forgets ids at ray.shutdown()

__all__ = ["QMIX", "EvalResult", "QMIXConfig", "evaluate"]
