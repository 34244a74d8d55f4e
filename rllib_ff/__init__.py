"""rllib_ff: FlickerFusion and QMIX on Ray RLlib over MPEv2.

Importing the package registers the ``"mpev2/<env>"`` env ids with ``ray.tune``.
"""

from __future__ import annotations

from mpev2 import register_rllib_envs

register_rllib_envs()
