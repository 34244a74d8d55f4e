"""Small example envs that follow the ``rllib_ff.contract`` observation contract."""

from rllib_ff.examples.coop_env import TwoStepGame

__all__ = ["TwoStepGame"]
