"""The two-step cooperative matrix game of the QMIX paper as a contract-following env.

Bring your own env: any RLlib ``MultiAgentEnv`` whose agents observe the entity dict of
``rllib_ff.contract`` trains with ``QMIX``; this one is the smallest useful example (the config
of ``tests/test_qmix_e2e.py``, about 5 s on one CPU)::

    from rllib_ff import QMIXConfig
    from rllib_ff.examples import TwoStepGame

    config = (
        QMIXConfig()
        .environment(TwoStepGame)  # the class: called with the env_config, like any RLlib env
        .env_runners(num_env_runners=0, num_envs_per_env_runner=8)
        .training(epsilon=[[0, 1.0]], lr=5e-3, train_batch_size=32, target_network_update_freq=40,
                  replay_buffer_config={"capacity": 500}, rnn_input_dim=32, rnn_hidden_dim=32,
                  mixing_embed_dim=8,
                  hypernet_embed_dim=32)
        .debugging(seed=0)
    )
    algo = config.build_algo()
    for _ in range(200):
        algo.train()
    algo.evaluate()["env_runners"]["team_returns"]  # [8.0, ...] (mixer="vdn": 7.0)

Game (Rashid et al. 2018, section 6.1)
--------------------------------------
Two agents, ``Discrete(2)`` actions each, a fully cooperative team reward, two steps:

1. State 1, reward 0. Agent 0's action picks the next state: 0 -> state 2A, 1 -> state 2B
   (agent 1's action does not matter; in the ``"swapped"`` domain, 0 -> 2B and 1 -> 2A).
2. State 2A pays 7 whatever the agents do; state 2B pays ``PAYOFF_2B[a0][a1]`` =
   ``[[0, 1], [1, 8]]``. Then the episode terminates.

The optimal team return is 8 (go to 2B, both play 1). Fitted to uniformly explored data
(epsilon held at 1), an additive decomposition (VDN) values 2B at 2.5 + 2 + 2 = 6.5 and an
independent learner at (1 + 8) / 2 = 4.5, both below 7, so their greedy policies settle for 2A;
QMIX's state-conditioned monotonic mixer can rank (1, 1) in 2B at about 8 and goes there. (With
epsilon annealed towards 0 the data concentrate on the greedy joint action and VDN can find 8
too: the contrast needs exploratory data.)

Observation (the contract)
--------------------------
Three entity rows in two type blocks: ``agent`` (2 rows, own row first) and ``state``
(1 row), ``F = 7`` features per row:

=========  =====================================================
columns    meaning
=========  =====================================================
0:2        type one-hot (``agent``, ``state``)
2:4        agent id one-hot (agent rows only)
4:7        game-state one-hot (1, 2A, 2B) (the ``state`` row only)
=========  =====================================================

``entity_type = [0, 0, 1]``, ``entity_mask`` all ones, ``last_action`` the one-hot previous
action (zeros at the first step), ``entity_last_action`` every agent row's previous action index
(-1 at the first step and on the ``state`` row), ``state`` / ``state_mask`` / ``state_last_action``
the same rows in world order (agent 0 first). ``n_train`` is every block's full size. Every
agent gets the team reward each step, and its info ``{"team_return": <team return so far>}``
(what ``rllib_ff``'s evaluation reads). The game is deterministic; ``reset(seed=...)`` is accepted for the API only.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from mpev2.spaces import entity_observation_space
from ray.rllib.env.multi_agent_env import MultiAgentEnv

from rllib_ff.contract import DOMAIN_KEY, TEAM_RETURN, Keys

AGENTS = ("agent_0", "agent_1")
N_ACTIONS = 2
TYPE_NAMES = ("agent", "state")
#: Game states: index into the game-state one-hot.
STATE_1, STATE_2A, STATE_2B = 0, 1, 2
REWARD_2A = 7.0
PAYOFF_2B = ((0.0, 1.0), (1.0, 8.0))
#: The best team return (2B, both agents play 1).
OPTIMAL_RETURN = 8.0
#: The game's domains (env-config key ``"domain"``): as the paper, and with agent 0's first choice
#: swapped (0 -> state 2B, 1 -> state 2A), a test-time shift a team trained in the first never saw:
#: its greedy policy then lands in 2A (return 7). The example of an out-of-domain evaluation.
SWAPPED = "swapped"
DOMAINS = ("in_domain", SWAPPED)


_N_ROWS = len(AGENTS) + 1
_N_FEATURES = len(TYPE_NAMES) + len(AGENTS) + 3


class TwoStepGame(MultiAgentEnv):
    """The QMIX paper's two-step game (see the module docstring). ``config`` takes one optional key,
    ``"domain"`` (:data:`DOMAINS`)."""

    entity_type_names = TYPE_NAMES
    n_train = {"agent": len(AGENTS), "state": 1}

    def __init__(self, config: Mapping[str, Any] | None = None) -> None:
        super().__init__()
        config = dict(config or {})
        unknown = sorted(set(config) - {DOMAIN_KEY})
        if unknown:
            raise ValueError(f"TwoStepGame config: unknown key(s) {unknown}; allowed: [{DOMAIN_KEY!r}]")
        self.domain = config.get(DOMAIN_KEY, DOMAINS[0])
        if self.domain not in DOMAINS:
            raise ValueError(
                f"TwoStepGame config {DOMAIN_KEY!r}={self.domain!r} is not allowed; allowed: {list(DOMAINS)}"
            )
        space = entity_observation_space(
            _N_ROWS, _N_FEATURES, n_types=len(TYPE_NAMES), n_actions=N_ACTIONS, low=0.0, high=1.0
        )
        self.possible_agents = list(AGENTS)
        self.agents = []
        self.observation_spaces = dict.fromkeys(AGENTS, space)
        self.action_spaces = dict.fromkeys(AGENTS, gym.spaces.Discrete(N_ACTIONS))
        self._state, self._t, self._return = STATE_1, 0, 0.0

    def _world_rows(self) -> np.ndarray:
        rows = np.zeros((_N_ROWS, _N_FEATURES), np.float32)
        for k in range(len(AGENTS)):
            rows[k, 0] = 1.0
            rows[k, 2 + k] = 1.0
        rows[-1, 1] = 1.0
        rows[-1, 4 + self._state] = 1.0
        return rows

    def _obs(self, last_actions: Mapping[str, int] | None) -> dict[str, dict[str, np.ndarray]]:
        world = self._world_rows()
        ones = np.ones(_N_ROWS, np.int8)
        types = np.array([0] * len(AGENTS) + [1], np.int8)
        row_last = np.full(_N_ROWS, -1, np.int8)  # world order; -1: no previous action / not an agent
        if last_actions is not None:
            row_last[: len(AGENTS)] = [int(last_actions[aid]) for aid in AGENTS]
        obs = {}
        for k, aid in enumerate(AGENTS):
            order = [k, *(j for j in range(len(AGENTS)) if j != k), _N_ROWS - 1]  # own row first
            last = np.zeros(N_ACTIONS, np.float32)
            if last_actions is not None:
                last[int(last_actions[aid])] = 1.0
            obs[aid] = {
                Keys.ENTITIES: world[order],
                Keys.ENTITY_TYPE: types.copy(),
                Keys.ENTITY_MASK: ones.copy(),
                Keys.LAST_ACTION: last,
                Keys.ENTITY_LAST_ACTION: row_last[order],
                Keys.STATE: world.copy(),
                Keys.STATE_MASK: ones.copy(),
                Keys.STATE_LAST_ACTION: row_last.copy(),
            }
        return obs

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed, options=options)
        self._state, self._t, self._return = STATE_1, 0, 0.0
        self.agents = list(AGENTS)
        return self._obs(None), {aid: {TEAM_RETURN: 0.0} for aid in AGENTS}

    def step(self, action_dict: Mapping[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise RuntimeError("TwoStepGame.step() after the episode ended: call reset()")
        missing = [aid for aid in AGENTS if aid not in action_dict]
        if missing:
            raise ValueError(f"TwoStepGame.step(): no action for {missing}")
        acts = {aid: int(action_dict[aid]) for aid in AGENTS}
        if self._t == 0:
            reward = 0.0
            to_2b = acts[AGENTS[0]] == (0 if self.domain == SWAPPED else 1)
            self._state = STATE_2B if to_2b else STATE_2A
        else:
            reward = REWARD_2A if self._state == STATE_2A else PAYOFF_2B[acts[AGENTS[0]]][acts[AGENTS[1]]]
        self._t += 1
        self._return += reward
        done = self._t == 2
        obs = self._obs(acts)
        if done:
            self.agents = []
        terms = {**dict.fromkeys(AGENTS, done), "__all__": done}
        truncs = {**dict.fromkeys(AGENTS, False), "__all__": False}
        infos = {aid: {TEAM_RETURN: self._return} for aid in AGENTS}
        return obs, dict.fromkeys(AGENTS, reward), terms, truncs, infos
