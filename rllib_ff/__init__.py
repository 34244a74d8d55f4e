"""rllib_ff: QMIX (and FlickerFusion) on Ray RLlib's new API stack, over MPEv2.

- ``QMIX``, ``QMIXConfig``: QMIX over a dynamic agent set (``rllib_ff.qmix``);
- ``evaluate(checkpoint_or_algo, env, domain, episodes=15, seed=None)``: greedy team returns of a
  checkpoint's (or a live QMIX algorithm's) agent module in any MPEv2 domain, by default on the
  episodes ``algo.evaluate()`` plays (``rllib_ff.evaluation``).

Importing the package registers the ``"mpev2/<env>"`` env ids with ``ray.tune``.
"""

from __future__ import annotations

from mpev2 import register_rllib_envs

from rllib_ff.evaluation import EvalResult, evaluate
from rllib_ff.qmix.qmix import QMIX, QMIXConfig

register_rllib_envs()

__all__ = ["QMIX", "EvalResult", "QMIXConfig", "evaluate"]
