"""Baselines on RLlib's built-in algorithms (no FlickerFusion), over MPEv2.

- :mod:`rllib_ff.baselines.ppo`: PPO with one RLModule shared by every agent over a flat view
  of the entity observation (the paper's "universal plug-in" path, without FlickerFusion), and
  greedy team-return evaluation on fresh MPEv2 envs.
"""
