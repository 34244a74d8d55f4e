"""QMIX on RLlib's new API stack: the knobs (``config.py``, checked by ``validation.py``), the algorithm
(``qmix.py``: ``QMIXConfig`` and ``QMIX``), framework-free learner logic
(``qmix_learner.py``), the torch learner (``torch/``), episode -> joint arrays conversion
(``episodes.py``) and the whole-episode replay (``replay.py``)."""

from rllib_ff.qmix.qmix import QMIX, QMIXConfig

__all__ = ["QMIX", "QMIXConfig"]
