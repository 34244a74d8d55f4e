"""Names of what a training run records, defined once.

The same names are the columns of ``eval.csv`` (``rllib_ff.experiment``), the keys of a Tune
trial's reports and the metrics a sweep may tune (``rllib_ff.sweep``, ``rllib_ff.configs``), and
the columns the benchmark reads back:

- ``env_steps``, ``iteration``, ``wall_s``, ``epsilon``: where and when a row was recorded;
- ``eval_team_return_mean`` / ``_std``: the greedy evaluation in the training config's own env
  (in-domain), team return over the test episodes;
- ``eval_<domain>_team_return_mean`` / ``_std`` (:func:`eval_return`, :func:`eval_return_std`): the
  same evaluation (same module, episodes and reset seeds) in an MPEv2 domain;
- ``train_team_return_mean``: the mean team return of the last 100 training episodes;
- ``node_id``: the Ray node a sweep trial ran on.

Team return and RLlib's ``episode_return_mean``
-----------------------------------------------
Every return here is a *team* return: the env's one shared reward per step, summed over the
episode's steps once (the paper's metric; MPEv2's ``team_return`` info). ``algo.train()``'s results
hold it as ``team_return_mean`` (training episodes, with exploration) and, with
``evaluation_interval``, as ``result["evaluation"]["env_runners"]["team_return_mean"]`` (greedy,
fixed seeds; RLlib's layout). RLlib's own ``result["env_runners"]["episode_return_mean"]`` is
another number: RLlib sums *each agent's* return over the episode's agents, and every present agent
receives the team reward, so it is ``sum_t r_t * n_t`` (``n_t``: agents present at step ``t``), the
team return weighted by team size: ``n`` times the team return when the same ``n`` agents play the
whole episode; with agents entering or leaving, each step counts as often as agents are present
at it (so it is not comparable across domains of different team sizes). Rank and tune by
``team_return_mean``; QMIX's greedy evaluation (:meth:`rllib_ff.QMIX.evaluate`) reports
``episode_return_mean`` equal to ``team_return_mean``, so RLlib's usual
``evaluation/env_runners/episode_return_mean`` is the team return there.
"""

from __future__ import annotations

ENV_STEPS = "env_steps"
ITERATION = "iteration"
WALL_S = "wall_s"
EPSILON = "epsilon"
EVAL_RETURN = "eval_team_return_mean"
EVAL_RETURN_STD = "eval_team_return_std"
TRAIN_RETURN = "train_team_return_mean"
NODE_ID = "node_id"
#: Lifetime gradient updates of a run (its run state; a run's evaluation rows and sweep reports).
NUM_GRADIENT_UPDATES = "num_gradient_updates"


def eval_return(domain: str) -> str:
    """The column of the greedy evaluation's mean team return in ``domain``."""
    return f"eval_{domain}_team_return_mean"


def eval_return_std(domain: str) -> str:
    """The column of its standard deviation over the test episodes."""
    return f"eval_{domain}_team_return_std"


__all__ = [
    "ENV_STEPS",
    "EPSILON",
    "EVAL_RETURN",
    "EVAL_RETURN_STD",
    "ITERATION",
    "NODE_ID",
    "NUM_GRADIENT_UPDATES",
    "TRAIN_RETURN",
    "WALL_S",
    "eval_return",
    "eval_return_std",
]
