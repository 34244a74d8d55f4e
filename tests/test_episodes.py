"""episode_to_arrays on episodes exactly as RLlib's MultiAgentEnvRunner builds them, and the replay.

A tiny deterministic MultiAgentEnv (:class:`AlignEnv`) encodes ``(agent slot, env t)`` in every
observation, pays reward ``100 + t`` for env step ``t -> t+1`` and lets agents enter / leave on a
fixed schedule; a deterministic torch module acts ``(slot + t) % 5`` from the observation. So every
array of the conversion can be checked against a closed form.
"""

from __future__ import annotations

import math
import pickle
import time

import gymnasium as gym
import mpev2
import numpy as np
import pytest
import torch
from mpev2 import Keys
from mpev2.pettingzoo_env import ENTITY_COUNTS, TEAM_RETURN
from mpev2.spaces import entity_observation_space
from ray.rllib.algorithms.ppo import PPOConfig
from ray.rllib.core.columns import Columns
from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
from ray.rllib.core.rl_module.rl_module import RLModuleSpec
from ray.rllib.core.rl_module.torch.torch_rl_module import TorchRLModule
from ray.rllib.env.multi_agent_env import MultiAgentEnv
from ray.rllib.env.multi_agent_env_runner import MultiAgentEnvRunner
from ray.rllib.env.multi_agent_episode import MultiAgentEpisode

from rllib_ff.qmix.episodes import EpisodeCols, episode_to_arrays, team_return
from rllib_ff.qmix.replay import EpisodeReplayBuffer, stack_episodes

# Every directly built MultiAgentEnvRunner re-registers gymnasium's "rllib-multi-agent-env-v0".
pytestmark = pytest.mark.filterwarnings("ignore:.*Overriding environment:UserWarning")

E, F, A, N = 3, 3, 5, 3
ALL = "__all__"
SKIP = MultiAgentEpisode.SKIP_ENV_TS_TAG
REWARD_OFFSET = 100.0
ENTITY_TYPE = np.array([0, 0, 1], np.int8)
#: agent_2 enters at t=3, agent_1 leaves at t=5, truncation at T=8.
TRUNC_CFG = {"enter": {2: 3}, "leave": {1: 5}, "t_max": 8}
#: agent_2 enters at t=2; agent_0 leaves at t=4, agents 1 and 2 at t=6: terminated at T=6.
TERM_CFG = {"enter": {2: 2}, "leave": {0: 4, 1: 6, 2: 6}, "t_max": 100}


def agent_id(k: int) -> str:
    return f"agent_{k}"


class AlignEnv(MultiAgentEnv):
    """Deterministic env with the entity-observation contract; E=3, F=3, 3 agent slots.

    Config: ``enter`` {slot: env t of its first obs} (others exist from reset), ``leave``
    {slot: env t of its last obs, terminated there}, ``t_max`` (truncation). Agent ``k`` at env t
    sees ``entities[e] = (k, t, e)``; the state is ``state[e] = (t, e, n_present)`` with
    ``state_mask[e] = e < n_present``; the reward of step ``t -> t+1`` is ``100 + t``.
    """

    def __init__(self, config: dict | None = None) -> None:
        super().__init__()
        cfg = dict(config or {})
        self.enter = dict(cfg.get("enter", {}))
        self.leave = dict(cfg.get("leave", {}))
        self.t_max = int(cfg.get("t_max", 8))
        self.possible_agents = [agent_id(k) for k in range(N)]
        space = entity_observation_space(E, F, n_types=2, n_actions=A)
        self.observation_spaces = dict.fromkeys(self.possible_agents, space)
        self.action_spaces = dict.fromkeys(self.possible_agents, gym.spaces.Discrete(A))
        self.agents = []

    def _obs(self, ids: list[str]) -> dict:
        n_present = len(ids)
        state = np.stack([np.array([self.t, e, n_present], np.float32) for e in range(E)])
        state_mask = (np.arange(E) < n_present).astype(np.int8)
        out = {}
        for aid in ids:
            k = int(aid.split("_")[1])
            ents = np.stack([np.array([k, self.t, e], np.float32) for e in range(E)])
            last = np.zeros(A, np.float32)
            row_last = np.full(E, -1, np.int8)  # only the own row (0) holds an agent
            if aid in self.last_action:
                last[self.last_action[aid]] = 1.0
                row_last[0] = self.last_action[aid]
            out[aid] = {
                Keys.ENTITIES: ents,
                Keys.ENTITY_TYPE: ENTITY_TYPE.copy(),
                Keys.ENTITY_MASK: np.array([1, 1, 0], np.int8),
                Keys.LAST_ACTION: last,
                Keys.ENTITY_LAST_ACTION: row_last,
                Keys.STATE: state,
                Keys.STATE_MASK: state_mask,
                Keys.STATE_LAST_ACTION: np.array([self.t % A, -1, -1], np.int8),  # a marker of t
            }
        return out

    def reset(self, *, seed=None, options=None):
        self.t = 0
        self.last_action = {}
        self.agents = [agent_id(k) for k in range(N) if self.enter.get(k, 0) == 0]
        return self._obs(self.agents), {aid: {"t": 0} for aid in self.agents}

    def step(self, action_dict):
        assert set(action_dict) == set(self.agents), (action_dict, self.agents)
        self.last_action.update({aid: int(a) for aid, a in action_dict.items()})
        reward = REWARD_OFFSET + self.t
        self.t += 1
        entering = [agent_id(k) for k, t in self.enter.items() if t == self.t]
        ids = sorted(self.agents + entering)
        leaving = {agent_id(k) for k, t in self.leave.items() if t == self.t}
        truncated = self.t >= self.t_max
        obs = self._obs(ids)
        rewards = dict.fromkeys(ids, reward)
        terms = {aid: aid in leaving for aid in ids}
        truncs = dict.fromkeys(ids, truncated)
        self.agents = [] if truncated else [aid for aid in ids if aid not in leaving]
        terms[ALL] = not truncated and not self.agents
        truncs[ALL] = truncated
        return obs, rewards, terms, truncs, {aid: {"t": self.t} for aid in ids}


def expected_action(k: int, t: int) -> int:
    return (k + t) % A


class ObsActionModule(TorchRLModule):
    """Deterministic: action ``(slot + t) % 5`` read from ``entities[0] = (slot, t, 0)``."""

    def _forward(self, batch, **kwargs):
        ents = batch[Columns.OBS][Keys.ENTITIES]
        return {Columns.ACTIONS: (ents[:, 0, 0] + ents[:, 0, 1]).long() % A}


class RandomActionModule(TorchRLModule):
    """Uniform random actions from a seeded torch generator."""

    def setup(self):
        self._gen = torch.Generator().manual_seed(0)

    def _forward(self, batch, **kwargs):
        b = batch[Columns.OBS][Keys.ENTITIES].shape[0]
        return {Columns.ACTIONS: torch.randint(0, self.action_space.n, (b,), generator=self._gen)}


def make_runner(env, env_config: dict, module_class) -> MultiAgentEnvRunner:
    config = (
        PPOConfig()
        .environment(env, env_config=env_config)
        .multi_agent(policies={"p"}, policy_mapping_fn=lambda aid, *a, **k: "p")
        .rl_module(rl_module_spec=MultiRLModuleSpec(rl_module_specs={"p": RLModuleSpec(module_class=module_class)}))
        .env_runners(num_env_runners=0, num_envs_per_env_runner=1)
        .debugging(seed=0)
    )
    return MultiAgentEnvRunner(config=config)


@pytest.fixture(scope="module")
def align_runners():
    return {
        "trunc": make_runner(AlignEnv, TRUNC_CFG, ObsActionModule),
        "term": make_runner(AlignEnv, TERM_CFG, ObsActionModule),
    }


def sample_one(runner: MultiAgentEnvRunner) -> MultiAgentEpisode:
    (episode,) = runner.sample(num_episodes=1)
    assert episode.is_done
    return episode


def drive_by_hand(cfg: dict) -> MultiAgentEpisode:
    """The same episode as the runner's, built with the calls the runner makes (list-based data)."""
    env = AlignEnv(cfg)
    ep = MultiAgentEpisode(observation_space=env.observation_spaces, action_space=env.action_spaces)
    obs, infos = env.reset()
    ep.add_env_reset(observations=obs, infos=infos)
    while not ep.is_done:
        acts = {
            aid: expected_action(int(o[Keys.ENTITIES][0, 0]), int(o[Keys.ENTITIES][0, 1])) for aid, o in obs.items()
        }
        acts = {aid: a for aid, a in acts.items() if aid in env.agents}
        obs, rew, terms, truncs, infos = env.step(acts)
        ep.add_env_step(obs, acts, rew, infos, terminateds=terms, truncateds=truncs)
    return ep


def closed_form(cfg: dict, t_len: int, truncated: bool) -> dict[str, np.ndarray]:
    """What episode_to_arrays must return for AlignEnv(cfg)."""
    enter = [cfg["enter"].get(k, 0) for k in range(N)]
    leave = [cfg["leave"].get(k, math.inf) for k in range(N)]
    t = np.arange(t_len + 1)[:, None]
    present = (t >= np.array(enter)) & (t <= np.array(leave))
    active = present & (t < np.array(leave))
    if not truncated:
        active[t_len] = False
    n_present = present.sum(1)
    ents = np.zeros((t_len + 1, N, E, F), np.float32)
    for tt in range(t_len + 1):
        for k in range(N):
            if present[tt, k]:
                ents[tt, k] = [[k, tt, e] for e in range(E)]
    state = np.array([[[tt, e, n_present[tt]] for e in range(E)] for tt in range(t_len + 1)], np.float32)
    actions = np.array([[expected_action(k, tt) for k in range(N)] for tt in range(t_len)], np.int64)
    actions[~active[:t_len]] = 0
    terminated = np.zeros(t_len, bool)
    terminated[-1] = not truncated
    # The own row's last action: the action of the step before, where the agent acted in it.
    row_last = np.full((t_len + 1, N, E), -1, np.int8)
    acted = present[1:] & active[:-1]
    row_last[1:, :, 0] = np.where(acted, actions, -1)
    state_last = np.full((t_len + 1, E), -1, np.int8)
    state_last[:, 0] = np.arange(t_len + 1) % A
    return {
        EpisodeCols.PRESENT: present,
        EpisodeCols.OBS_ENTITY_LAST_ACTION: row_last,
        EpisodeCols.STATE_LAST_ACTION: state_last,
        EpisodeCols.ACTIVE: active,
        EpisodeCols.OBS_ENTITIES: ents,
        EpisodeCols.OBS_ENTITY_MASK: np.where(present[..., None], np.array([1, 1, 0], np.int8), 0).astype(np.int8),
        EpisodeCols.STATE: state,
        EpisodeCols.STATE_MASK: (np.arange(E) < n_present[:, None]).astype(np.int8),
        EpisodeCols.ACTIONS: actions,
        EpisodeCols.REWARD: (REWARD_OFFSET + np.arange(t_len)).astype(np.float32),
        EpisodeCols.TERMINATED: terminated,
        EpisodeCols.TRUNCATED: ~terminated & (np.arange(t_len) == t_len - 1),
        EpisodeCols.FILLED: np.ones(t_len, bool),
        EpisodeCols.ENTITY_TYPE: ENTITY_TYPE,
    }


def check_dtypes_and_shapes(arr: dict[str, np.ndarray], t_len: int, n: int, e: int, f: int) -> None:
    expect = {
        EpisodeCols.OBS_ENTITIES: ((t_len + 1, n, e, f), np.float32),
        EpisodeCols.OBS_ENTITY_MASK: ((t_len + 1, n, e), np.int8),
        EpisodeCols.OBS_LAST_ACTION: ((t_len + 1, n, A), np.float32),
        EpisodeCols.OBS_ENTITY_LAST_ACTION: ((t_len + 1, n, e), np.int8),
        EpisodeCols.STATE: ((t_len + 1, e, f), np.float32),
        EpisodeCols.STATE_MASK: ((t_len + 1, e), np.int8),
        EpisodeCols.STATE_LAST_ACTION: ((t_len + 1, e), np.int8),
        EpisodeCols.PRESENT: ((t_len + 1, n), np.bool_),
        EpisodeCols.ACTIVE: ((t_len + 1, n), np.bool_),
        EpisodeCols.ACTIONS: ((t_len, n), np.int64),
        EpisodeCols.REWARD: ((t_len,), np.float32),
        EpisodeCols.TERMINATED: ((t_len,), np.bool_),
        EpisodeCols.TRUNCATED: ((t_len,), np.bool_),
        EpisodeCols.FILLED: ((t_len,), np.bool_),
        EpisodeCols.ENTITY_TYPE: ((e,), np.int8),
    }
    assert set(arr) == set(EpisodeCols.ALL) == set(expect)
    for key, (shape, dtype) in expect.items():
        assert arr[key].shape == shape, key
        assert arr[key].dtype == dtype, key


def check_against_closed_form(arr: dict[str, np.ndarray], cfg: dict, t_len: int, truncated: bool) -> None:
    check_dtypes_and_shapes(arr, t_len, N, E, F)
    for key, want in closed_form(cfg, t_len, truncated).items():
        np.testing.assert_array_equal(arr[key], want, err_msg=key)
    # last_action in the obs at t+1 is the one-hot of the action taken at t; zeros at an agent's first obs.
    act = arr[EpisodeCols.ACTIVE][:t_len]
    onehot = np.eye(A, dtype=np.float32)[arr[EpisodeCols.ACTIONS]]
    np.testing.assert_array_equal(arr[EpisodeCols.OBS_LAST_ACTION][1:][act], onehot[act])
    present = arr[EpisodeCols.PRESENT]
    first = present & ~np.concatenate([np.zeros((1, N), bool), present[:-1]])
    assert not arr[EpisodeCols.OBS_LAST_ACTION][first].any()
    assert not arr[EpisodeCols.OBS_LAST_ACTION][~present].any()
    assert team_return(arr) == pytest.approx(float(np.sum(REWARD_OFFSET + np.arange(t_len))))


# ---------------------------------------------------------------------------- (a) truncation
def test_truncated_episode_with_entering_and_leaving_agent(align_runners):
    episode = sample_one(align_runners["trunc"])
    assert len(episode) == 8 and episode.is_truncated
    arr = episode_to_arrays(episode, agent_ids=AlignEnv().possible_agents)
    check_against_closed_form(arr, TRUNC_CFG, 8, truncated=True)
    present, active = arr[EpisodeCols.PRESENT], arr[EpisodeCols.ACTIVE]
    # Spelled out for the scenario of the brief.
    assert not present[:3, 2].any() and present[3:, 2].all() and active[3:, 2].all()
    assert present[:6, 1].all() and not present[6:, 1].any()
    assert active[:5, 1].all() and not active[5:, 1].any()
    assert active[:, 0].all()
    np.testing.assert_array_equal(arr[EpisodeCols.REWARD], REWARD_OFFSET + np.arange(8))
    assert not arr[EpisodeCols.TERMINATED].any()


def test_rllib_episode_semantics_this_relies_on(align_runners):
    """Documents MultiAgentEpisode behaviour (ray 2.60) that episode_to_arrays depends on."""
    episode = sample_one(align_runners["trunc"])
    maps = {aid: list(episode.env_t_to_agent_t[aid].data) for aid in episode.agent_episodes}
    assert maps["agent_0"] == list(range(9))
    assert maps["agent_1"] == [0, 1, 2, 3, 4, 5, SKIP, SKIP, SKIP]
    assert maps["agent_2"] == [SKIP] * 3 + [0, 1, 2, 3, 4, 5]
    # The reward agent_2 got in the step that first showed it (100 + 2) is NOT stored: its rewards
    # start with the reward after its first action (env step 3).
    np.testing.assert_array_equal(episode.agent_episodes["agent_2"].get_rewards(), REWARD_OFFSET + np.arange(3, 8))
    np.testing.assert_array_equal(episode.agent_episodes["agent_1"].get_rewards(), REWARD_OFFSET + np.arange(0, 5))
    # Truncation also sets is_terminated, and marks every remaining agent terminated AND truncated.
    assert episode.is_truncated and episode.is_terminated
    sa2, sa1 = episode.agent_episodes["agent_2"], episode.agent_episodes["agent_1"]
    assert sa2.is_terminated and sa2.is_truncated
    assert sa1.is_terminated and not sa1.is_truncated
    # The runner numpy'izes episodes: Dict observations come back as a dict of [len+1, ...] arrays.
    obs = sa2.get_observations()
    assert obs[Keys.ENTITIES].shape == (6, E, F)


def test_hand_driven_list_episode_matches_runner(align_runners):
    by_hand = drive_by_hand(TRUNC_CFG)
    assert not by_hand.agent_episodes["agent_0"].is_numpy
    ids = AlignEnv().possible_agents
    a = episode_to_arrays(by_hand, agent_ids=ids)
    b = episode_to_arrays(sample_one(align_runners["trunc"]), agent_ids=ids)
    for key in EpisodeCols.ALL:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


# ---------------------------------------------------------------------------- (b) termination
def test_terminated_episode(align_runners):
    episode = sample_one(align_runners["term"])
    assert len(episode) == 6 and episode.is_terminated and not episode.is_truncated
    arr = episode_to_arrays(episode, agent_ids=AlignEnv().possible_agents)
    check_against_closed_form(arr, TERM_CFG, 6, truncated=False)
    assert arr[EpisodeCols.TERMINATED].tolist() == [False] * 5 + [True]
    assert arr[EpisodeCols.PRESENT][6].tolist() == [False, True, True]
    assert not arr[EpisodeCols.ACTIVE][6].any()
    assert not arr[EpisodeCols.PRESENT][:2, 2].any()


def test_slot_follows_agent_ids_order(align_runners):
    episode = sample_one(align_runners["trunc"])
    ids = AlignEnv().possible_agents
    ref = episode_to_arrays(episode, agent_ids=ids)
    rev = episode_to_arrays(episode, agent_ids=[*ids[::-1], "agent_9"])
    assert rev[EpisodeCols.PRESENT].shape == (9, 4)
    np.testing.assert_array_equal(rev[EpisodeCols.PRESENT][:, [2, 1, 0]], ref[EpisodeCols.PRESENT])
    np.testing.assert_array_equal(rev[EpisodeCols.ACTIONS][:, [2, 1, 0]], ref[EpisodeCols.ACTIONS])
    assert not rev[EpisodeCols.PRESENT][:, 3].any()


def test_bad_inputs(align_runners):
    episode = sample_one(align_runners["trunc"])
    with pytest.raises(ValueError, match="not in agent_ids"):
        episode_to_arrays(episode, agent_ids=["agent_0", "agent_1"])
    with pytest.raises(ValueError, match="duplicates"):
        episode_to_arrays(episode, agent_ids=["agent_0", "agent_0", "agent_1", "agent_2"])
    env = AlignEnv(TRUNC_CFG)
    ongoing = MultiAgentEpisode(observation_space=env.observation_spaces, action_space=env.action_spaces)
    ongoing.add_env_reset(observations=env.reset()[0])
    with pytest.raises(ValueError, match="finished"):
        episode_to_arrays(ongoing, agent_ids=env.possible_agents)


# ---------------------------------------------------------------------------- (c) MPEv2
MPEV2_CFG = {"env": "spread", "domain": "ood1", "evaluation": True}


@pytest.fixture(scope="module")
def mpev2_episodes():
    runner = make_runner(mpev2.MPEv2Env, MPEV2_CFG, RandomActionModule)
    ids = runner.env.envs[0].unwrapped.possible_agents
    return ids, runner.sample(num_episodes=3)


def _infos_per_t(episode: MultiAgentEpisode, t_len: int) -> list[dict]:
    """The (shared) info dict of every env t, from any agent that observed t."""
    out: list[dict | None] = [None] * (t_len + 1)
    for aid, sa in episode.agent_episodes.items():
        infos = sa.get_infos()
        for t, j in enumerate(episode.env_t_to_agent_t[aid].data):
            if j != SKIP and out[t] is None:
                out[t] = infos[j]
    assert all(i is not None for i in out)
    return out


def test_mpev2_spread_ood1_invariants(mpev2_episodes):
    ids, episodes = mpev2_episodes
    assert len(ids) == 7
    e, f = mpev2.MPEv2Env(MPEV2_CFG).observation_spaces[ids[0]][Keys.ENTITIES].shape
    for episode in episodes:
        arr = episode_to_arrays(episode, agent_ids=ids)
        t_len = len(episode)
        assert t_len == 100
        check_dtypes_and_shapes(arr, t_len, len(ids), e, f)
        infos = _infos_per_t(episode, t_len)
        assert team_return(arr) == pytest.approx(infos[-1][TEAM_RETURN], rel=1e-5, abs=1e-4)
        np.testing.assert_allclose(np.cumsum(arr[EpisodeCols.REWARD]), [i[TEAM_RETURN] for i in infos[1:]], rtol=1e-4)
        present, active = arr[EpisodeCols.PRESENT], arr[EpisodeCols.ACTIVE]
        # ood1: 5 agents from reset, 1-2 enter in [10, 90) and stay; nobody leaves.
        assert present[:, :5].all()
        assert 6 <= present[-1].sum() <= 7
        for k in range(len(ids)):
            col = present[:, k].astype(np.int8)
            assert (np.diff(col) >= 0).all(), f"agent {k} left"
            if col.any() and not col[0]:
                assert 10 <= int(np.argmax(col)) < 90
        # Truncation: every present agent acts, also at t = T (bootstrapping).
        np.testing.assert_array_equal(active, present)
        assert not arr[EpisodeCols.TERMINATED].any() and arr[EpisodeCols.FILLED].all()
        counts = np.array([sum(i[ENTITY_COUNTS].values()) for i in infos])
        np.testing.assert_array_equal(arr[EpisodeCols.STATE_MASK].sum(1), counts)
        np.testing.assert_array_equal(present.sum(1), [i[ENTITY_COUNTS]["agent"] for i in infos])
        # Each agent's own row (row 0 of its obs) is one of the state rows; absent agents see zeros.
        state = arr[EpisodeCols.STATE]
        for t, k in zip(*np.nonzero(present)):
            own = arr[EpisodeCols.OBS_ENTITIES][t, k, 0]
            assert np.isclose(state[t], own).all(-1).any()
        assert not arr[EpisodeCols.OBS_ENTITIES][~present].any()
        assert not arr[EpisodeCols.OBS_ENTITY_MASK][~present].any()
        # Actions are aligned: the next obs carries the one-hot of the action taken.
        act = active[:t_len]
        onehot = np.eye(A, dtype=np.float32)[arr[EpisodeCols.ACTIONS]]
        np.testing.assert_array_equal(arr[EpisodeCols.OBS_LAST_ACTION][1:][act], onehot[act])
        assert not arr[EpisodeCols.ACTIONS][~act].any()
        # Every row's last action: the own row's is last_action's index (-1 before the first
        # action); the state's agent rows hold the present agents' (slot order, no one leaves), and
        # every agent's view holds them on its agent rows (own first) and -1 on every other row.
        row_last = arr[EpisodeCols.OBS_ENTITY_LAST_ACTION]
        own_last = np.where(arr[EpisodeCols.OBS_LAST_ACTION].any(-1), arr[EpisodeCols.OBS_LAST_ACTION].argmax(-1), -1)
        np.testing.assert_array_equal(row_last[..., 0][present], own_last[present])
        assert (row_last[~present] == -1).all()
        cap_a = int((arr[EpisodeCols.ENTITY_TYPE] == 0).sum())
        state_last = arr[EpisodeCols.STATE_LAST_ACTION]
        assert (state_last[:, cap_a:] == -1).all() and (row_last[..., cap_a:] == -1).all()
        for t in range(t_len + 1):
            slots = np.flatnonzero(present[t])
            np.testing.assert_array_equal(state_last[t, : len(slots)], own_last[t, slots])
            assert (state_last[t, len(slots) : cap_a] == -1).all()
            for k in slots:
                others = [j for j in slots if j != k]
                np.testing.assert_array_equal(row_last[t, k, : len(slots)], own_last[t, [k, *others]])
        assert (state_last[1:, : present.sum(1).min()] >= 0).any()
        np.testing.assert_array_equal(
            arr[EpisodeCols.ENTITY_TYPE], episode.agent_episodes[ids[0]].get_observations(0)[Keys.ENTITY_TYPE]
        )


def test_mpev2_conversion_is_fast(mpev2_episodes):
    ids, episodes = mpev2_episodes
    episode = max(episodes, key=lambda ep: len(ep.agent_episodes))
    episode_to_arrays(episode, agent_ids=ids)
    times = []
    for _ in range(30):
        start = time.perf_counter()
        episode_to_arrays(episode, agent_ids=ids)
        times.append(time.perf_counter() - start)
    # ~0.4 ms on 2 CPUs for 100 steps x 7 agents; loose bound for loaded machines.
    assert np.median(times) < 0.02


# ---------------------------------------------------------------------------- (d) replay
def fake_episode(t_len: int, marker: float, n: int = 2) -> dict[str, np.ndarray]:
    """A converted-episode dict of length ``t_len`` whose rewards all equal ``marker``."""
    return {
        EpisodeCols.OBS_ENTITIES: np.full((t_len + 1, n, E, F), marker, np.float32),
        EpisodeCols.OBS_ENTITY_MASK: np.ones((t_len + 1, n, E), np.int8),
        EpisodeCols.OBS_LAST_ACTION: np.ones((t_len + 1, n, A), np.float32),
        EpisodeCols.OBS_ENTITY_LAST_ACTION: np.full((t_len + 1, n, E), 2, np.int8),
        EpisodeCols.STATE: np.full((t_len + 1, E, F), marker, np.float32),
        EpisodeCols.STATE_MASK: np.ones((t_len + 1, E), np.int8),
        EpisodeCols.STATE_LAST_ACTION: np.full((t_len + 1, E), 2, np.int8),
        EpisodeCols.PRESENT: np.ones((t_len + 1, n), bool),
        EpisodeCols.ACTIVE: np.ones((t_len + 1, n), bool),
        EpisodeCols.ACTIONS: np.full((t_len, n), 3, np.int64),
        EpisodeCols.REWARD: np.full(t_len, marker, np.float32),
        EpisodeCols.TERMINATED: np.zeros(t_len, bool),
        EpisodeCols.TRUNCATED: np.arange(t_len) == t_len - 1,
        EpisodeCols.FILLED: np.ones(t_len, bool),
        EpisodeCols.ENTITY_TYPE: ENTITY_TYPE.copy(),
    }


def markers(batch: dict[str, np.ndarray]) -> list[float]:
    return sorted(batch[EpisodeCols.REWARD][:, 0].tolist())


def test_replay_fifo_and_counters():
    buf = EpisodeReplayBuffer(3, seed=0)
    assert len(buf) == 0 and buf.num_env_steps_added == 0
    buf.add([fake_episode(2, 1.0), fake_episode(3, 2.0)])
    buf.add([fake_episode(4, 3.0), fake_episode(5, 4.0), fake_episode(6, 5.0)])
    assert len(buf) == 3
    assert buf.num_env_steps_added == 2 + 3 + 4 + 5 + 6
    assert buf.num_episodes_added == 5
    assert buf.num_env_steps_stored == 4 + 5 + 6
    # Without replacement: a batch of 3 is exactly the 3 newest episodes.
    for _ in range(5):
        assert markers(buf.sample(3)) == [3.0, 4.0, 5.0]
    # Iteration and nbytes: the stored episodes (oldest first) and their arrays' bytes, public.
    stored = list(buf)
    assert [float(ep[EpisodeCols.REWARD][0]) for ep in stored] == [3.0, 4.0, 5.0]
    assert buf.nbytes == sum(v.nbytes for ep in stored for v in ep.values()) > 0


def test_replay_padding_and_shapes():
    buf = EpisodeReplayBuffer(10, seed=1)
    buf.add([fake_episode(2, 1.0), fake_episode(4, 2.0)])
    batch = buf.sample(2)
    assert set(batch) == set(EpisodeCols.ALL)
    for key in EpisodeCols.OBS_TIME:
        assert batch[key].shape[:2] == (2, 5), key
    for key in EpisodeCols.STEP_TIME:
        assert batch[key].shape[:2] == (2, 4), key
    assert batch[EpisodeCols.OBS_ENTITIES].shape == (2, 5, 2, E, F)
    assert batch[EpisodeCols.ACTIONS].shape == (2, 4, 2) and batch[EpisodeCols.ACTIONS].dtype == np.int64
    assert batch[EpisodeCols.ENTITY_TYPE].shape == (2, E) and batch[EpisodeCols.ENTITY_TYPE].dtype == np.int8
    short = int(np.argmin(batch[EpisodeCols.REWARD][:, 0]))
    assert batch[EpisodeCols.FILLED][short].tolist() == [True, True, False, False]
    assert batch[EpisodeCols.FILLED][1 - short].all()
    assert not batch[EpisodeCols.PRESENT][short, 3:].any() and batch[EpisodeCols.PRESENT][short, :3].all()
    assert not batch[EpisodeCols.ACTIVE][short, 3:].any()
    assert not batch[EpisodeCols.REWARD][short, 2:].any()
    assert not batch[EpisodeCols.OBS_ENTITIES][short, 3:].any()
    assert not batch[EpisodeCols.ACTIONS][short, 2:].any()
    # More than stored: with replacement.
    assert buf.sample(5)[EpisodeCols.REWARD].shape[0] == 5


def test_replay_of_converted_episodes(align_runners):
    ids = AlignEnv().possible_agents
    arrs = [episode_to_arrays(sample_one(align_runners[k]), agent_ids=ids) for k in ("trunc", "term")]
    batch = stack_episodes(arrs)
    assert batch[EpisodeCols.FILLED].tolist() == [[True] * 8, [True] * 6 + [False] * 2]
    assert batch[EpisodeCols.TERMINATED].tolist() == [[False] * 8, [False] * 5 + [True, False, False]]
    np.testing.assert_array_equal(batch[EpisodeCols.STATE][1, :7], arrs[1][EpisodeCols.STATE])
    assert not batch[EpisodeCols.STATE][1, 7:].any()


def test_replay_state_round_trip():
    buf = EpisodeReplayBuffer(4, seed=3)
    buf.add([fake_episode(t, float(t)) for t in range(1, 7)])
    buf.sample(2)
    state = pickle.loads(pickle.dumps(buf.get_state()))
    other = EpisodeReplayBuffer(4, seed=99)
    other.set_state(state)
    assert len(other) == 4
    assert other.num_env_steps_added == buf.num_env_steps_added == 21
    assert other.num_episodes_added == 6
    for _ in range(3):
        a, b = buf.sample(3), other.sample(3)
        for key in EpisodeCols.ALL:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    smaller = EpisodeReplayBuffer(2, seed=0)
    smaller.set_state(state)
    assert markers(smaller.sample(2)) == [5.0, 6.0]


@pytest.mark.parametrize("bad", [0, -1, 1.5, True, "3", None])
def test_replay_bad_args(bad):
    with pytest.raises(ValueError, match="capacity"):
        EpisodeReplayBuffer(bad, seed=0)
    buf = EpisodeReplayBuffer(2, seed=0)
    buf.add([fake_episode(2, 1.0)])
    with pytest.raises(ValueError, match="batch_size"):
        buf.sample(bad)


def test_replay_bad_episodes():
    buf = EpisodeReplayBuffer(2, seed=0)
    with pytest.raises(ValueError, match="empty"):
        buf.sample(1)
    broken = fake_episode(3, 1.0)
    del broken[EpisodeCols.STATE]
    with pytest.raises(ValueError, match="state"):
        buf.add([broken])
    short = fake_episode(3, 1.0)
    short[EpisodeCols.PRESENT] = short[EpisodeCols.PRESENT][:3]
    with pytest.raises(ValueError, match="present"):
        buf.add([short])
    with pytest.raises(ValueError, match="list"):
        buf.add(fake_episode(3, 1.0))
    assert len(buf) == 0


def test_replay_stores_used_slots_only():
    """Slots after the last present one are dropped on add; a batch pads to its widest episode."""
    buf = EpisodeReplayBuffer(4, seed=0)
    narrow, wide = fake_episode(3, 1.0, n=4), fake_episode(2, 2.0, n=4)
    for ep, used in ((narrow, 1), (wide, 3)):
        ep[EpisodeCols.PRESENT][:, used:] = False
        ep[EpisodeCols.ACTIVE][:, used:] = False
        ep[EpisodeCols.OBS_ENTITIES][:, used:] = 0.0
    buf.add([narrow, wide])
    assert [ep[EpisodeCols.OBS_ENTITIES].shape[1] for ep in buf._episodes] == [1, 3]
    assert all(
        ep[k].shape[1] == ep[EpisodeCols.PRESENT].shape[1] for ep in buf._episodes for k in EpisodeCols.AGENT_AXIS
    )
    batch = buf.sample(2)
    assert batch[EpisodeCols.OBS_ENTITIES].shape == (2, 4, 3, E, F)
    assert batch[EpisodeCols.ACTIONS].shape == (2, 3, 3)
    i = int(np.argmin(batch[EpisodeCols.REWARD][:, 0]))  # the narrow one (marker 1.0)
    assert batch[EpisodeCols.PRESENT][i, :, :1].all() and not batch[EpisodeCols.PRESENT][i, :, 1:].any()
    assert (batch[EpisodeCols.OBS_ENTITIES][i, :, 0] == 1.0).all() and not batch[EpisodeCols.OBS_ENTITIES][
        i, :, 1:
    ].any()


def test_replay_stores_unmasked_entity_rows_only():
    """Rows masked in every observation and state are dropped on add and come back as zeros."""
    ep = fake_episode(3, 1.0, n=2)
    rng = np.random.default_rng(0)
    ep[EpisodeCols.OBS_ENTITIES] = rng.normal(size=ep[EpisodeCols.OBS_ENTITIES].shape).astype(np.float32)
    ep[EpisodeCols.STATE] = rng.normal(size=ep[EpisodeCols.STATE].shape).astype(np.float32)
    ep[EpisodeCols.OBS_ENTITY_MASK][:, :, 1:] = 0
    ep[EpisodeCols.OBS_ENTITY_MASK][2, 1, E - 1] = 1  # seen once: kept
    ep[EpisodeCols.STATE_MASK][:, 1:] = 0
    kept = [0, E - 1]
    buf = EpisodeReplayBuffer(2, seed=0)
    buf.add([ep])
    (stored,) = buf._episodes
    assert stored[EpisodeCols.OBS_ENTITIES].shape[2] == stored[EpisodeCols.STATE].shape[1] == len(kept)
    batch = buf.sample(1)
    for key in (EpisodeCols.OBS_ENTITIES, EpisodeCols.STATE):
        full = batch[key][0]
        assert full.shape == ep[key].shape, key
        np.testing.assert_array_equal(full[..., kept, :], ep[key][..., kept, :], err_msg=key)
        assert not np.delete(full, kept, axis=-2).any(), key
    for key in (EpisodeCols.OBS_ENTITY_MASK, EpisodeCols.STATE_MASK):
        np.testing.assert_array_equal(batch[key][0], ep[key], err_msg=key)
    # A snapshot of the compacted replay restores the same batches.
    other = EpisodeReplayBuffer(2, seed=5)
    other.set_state(pickle.loads(pickle.dumps(buf.get_state())))
    np.testing.assert_array_equal(other.sample(1)[EpisodeCols.OBS_ENTITIES], batch[EpisodeCols.OBS_ENTITIES])
