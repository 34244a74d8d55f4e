"""Every training reset starts a new episode, and the same seed gives the same episodes.

RLlib 2.60 force-resets every sub-env at each ``sample(num_episodes=...)`` with one fixed
seed (and, unseeded, gives all sub-envs the same first seed): without
``rllib_ff.env_runner.FreshEpisodeEnvRunner`` a seeded QMIX run replayed 8 episodes for the
whole run. Each test trains a few iterations and records the initial observations of every
episode an env runner starts (an ``on_episode_start`` callback writing one line per episode to
a file per runner, so remote runners report too): all distinct, seeded and unseeded, and the
same sequence per (runner, sub-env) for the same seed. Covered: QMIX on MPEv2 Spread (local
runner; one remote runner with 8 envs, forced and automatic resets), QMIX on a small random-start
env that follows the entity contract (not MPEv2), and the PPO baseline (two remote runners).

The seed derivation itself, the restore rule and MPEv2Env's standalone seeding are fast tests.
"""

from __future__ import annotations

import hashlib
import os
import sys
from collections import defaultdict
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before ray starts its worker processes

import mpev2
import ray.cloudpickle
import tree
from conftest import TINY_WIDTHS
from mpev2 import Keys
from mpev2.core import NO_LAST_ACTION
from mpev2.pettingzoo_env import TEAM_RETURN
from mpev2.spaces import entity_observation_space
from ray.rllib.algorithms.algorithm import Algorithm
from ray.rllib.callbacks.callbacks import RLlibCallback
from ray.rllib.env.multi_agent_env import MultiAgentEnv

from rllib_ff import QMIXConfig
from rllib_ff.baselines import ppo
from rllib_ff.env_runner import (
    RESET_SEEDS_STATE,
    SEED_BITS,
    FreshEpisodeEnvRunner,
    connector_seed,
    reset_seed,
    root_entropy,
)

# Remote env runners unpickle this module's callback and env by value (it is not importable there).
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])

SEED = 3
ITERATIONS = 3
NUM_ENVS = 8
#: 12 episodes from 8 sub-envs per sample: 8 after the forced resets, then automatic resets.
EPISODES_PER_SAMPLE = 12
#: Spread's episodes all last 100 steps: one sample is 2 rounds of 8 episodes.
RESETS_PER_SAMPLE = 16
STARTS_PER_ENV = ITERATIONS * RESETS_PER_SAMPLE // NUM_ENVS
TINY_QMIX = {
    **TINY_WIDTHS,
    "train_batch_size": 4,
    "replay_buffer_config": {"capacity": 100},
}
RECORD_SUFFIX = ".starts"


# ---------------------------------------------------------------------- recording episode starts
def obs_digest(obs: Any) -> str:
    """Digest of a (nested) observation: equal digests = equal initial observations."""
    parts = [np.ascontiguousarray(np.asarray(x, dtype=np.float64)).tobytes() for x in tree.flatten(obs)]
    return hashlib.sha1(b"".join(parts)).hexdigest()


def start_recorder(out_dir: Path) -> type[RLlibCallback]:
    """A callback class appending ``env_index digest`` per started episode to a file per runner."""

    class RecordEpisodeStarts(RLlibCallback):
        def on_episode_start(self, *, episode: Any, env_runner: Any, env_index: int, **kwargs: Any) -> None:
            first = {aid: sa.get_observations(0) for aid, sa in sorted(episode.agent_episodes.items())}
            # One file per runner process: runners of a restored algorithm write new files.
            with open(out_dir / f"{env_runner.worker_index or 0}-{os.getpid()}{RECORD_SUFFIX}", "a") as f:
                f.write(f"{env_index} {obs_digest(first)}\n")

    return RecordEpisodeStarts


def read_starts(out_dir: Path, files: set[Path] | None = None) -> dict[tuple[int, int], list[str]]:
    """``{(worker_index, env_index): [digest of each episode start, in order]}``."""
    starts: dict[tuple[int, int], list[str]] = defaultdict(list)
    for path in sorted(out_dir.glob(f"*{RECORD_SUFFIX}")):
        if files is not None and path not in files:
            continue
        worker = int(path.name.split("-")[0])
        for line in path.read_text().splitlines():
            env_index, digest = line.split()
            starts[(worker, int(env_index))].append(digest)
    return dict(starts)


def all_digests(starts: Mapping[tuple[int, int], list[str]]) -> list[str]:
    return [d for seq in starts.values() for d in seq]


def assert_same_prefix(a: Mapping[Any, list[str]], b: Mapping[Any, list[str]], n: int) -> None:
    """The first ``n`` episodes of every sub-env agree (a sample still in flight at stop() may
    have recorded a few more in one run than in the other)."""
    assert set(a) == set(b)
    for key in a:
        assert len(a[key]) >= n and len(b[key]) >= n, (key, len(a[key]), len(b[key]))
        assert a[key][:n] == b[key][:n], key


def train_recording(config: Any, out_dir: Path, iterations: int = ITERATIONS) -> dict[tuple[int, int], list[str]]:
    out_dir.mkdir(parents=True, exist_ok=True)
    algo = config.callbacks(start_recorder(out_dir)).build_algo()
    try:
        for _ in range(iterations):
            algo.train()
    finally:
        algo.stop()
    return read_starts(out_dir)


def assert_fresh_and_reproducible(make_config: Any, tmp_path: Path, *, starts_per_env: int) -> None:
    """Seeded twice (same sequences, all distinct) and unseeded (all distinct, no clones)."""
    a = train_recording(make_config(SEED), tmp_path / "a")
    b = train_recording(make_config(SEED), tmp_path / "b")
    unseeded = train_recording(make_config(None), tmp_path / "unseeded")
    for starts in (a, unseeded):
        digests = all_digests(starts)
        assert min(map(len, starts.values())) >= starts_per_env
        assert len(set(digests)) == len(digests), f"{len(set(digests))} distinct of {len(digests)} episodes"
    assert_same_prefix(a, b, starts_per_env)
    assert not set(all_digests(a)) & set(all_digests(unseeded))


# ---------------------------------------------------------------------- a non-MPEv2 contract env
class RandomStartEnv(MultiAgentEnv):
    """Two agents and a target at random positions (from ``reset(seed=...)``), 5 steps long."""

    AGENTS = ("a0", "a1")
    TYPES = ("agent", "target")
    entity_type_names = TYPES
    n_train = {"agent": 2, "target": 1}
    N_ACTIONS = 5
    T_MAX = 5

    def __init__(self, config: Mapping[str, Any] | None = None) -> None:
        super().__init__()
        space = entity_observation_space(3, len(self.TYPES) + 4, n_types=len(self.TYPES), n_actions=self.N_ACTIONS)
        self.possible_agents = list(self.AGENTS)
        self.agents: list[str] = []
        self.observation_spaces = dict.fromkeys(self.AGENTS, space)
        self.action_spaces = dict.fromkeys(self.AGENTS, gym.spaces.Discrete(self.N_ACTIONS))
        self._pos = np.zeros((3, 2), np.float32)
        self._t, self._return = 0, 0.0

    def _obs(self) -> dict[str, dict[str, np.ndarray]]:
        rows = np.zeros((3, len(self.TYPES) + 4), np.float32)
        rows[:2, 0] = rows[2, 1] = 1.0
        rows[:, 2:4] = self._pos
        types, ones = np.array([0, 0, 1], np.int8), np.ones(3, np.int8)
        out = {}
        for k, aid in enumerate(self.AGENTS):
            order = [k, 1 - k, 2]
            out[aid] = {
                Keys.ENTITIES: rows[order],
                Keys.ENTITY_TYPE: types.copy(),
                Keys.ENTITY_MASK: ones.copy(),
                Keys.LAST_ACTION: np.zeros(self.N_ACTIONS, np.float32),
                # The contract's per-row previous actions; this env never reports one.
                Keys.ENTITY_LAST_ACTION: np.full(3, NO_LAST_ACTION, np.int8),
                Keys.STATE: rows.copy(),
                Keys.STATE_MASK: ones.copy(),
                Keys.STATE_LAST_ACTION: np.full(3, NO_LAST_ACTION, np.int8),
            }
        return out

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed, options=options)
        self._pos = self.np_random.uniform(-1.0, 1.0, (3, 2)).astype(np.float32)
        self._t, self._return = 0, 0.0
        self.agents = list(self.AGENTS)
        return self._obs(), {aid: {TEAM_RETURN: 0.0} for aid in self.AGENTS}

    def step(self, action_dict: Mapping[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        self._t += 1
        reward = -float(np.linalg.norm(self._pos[:2] - self._pos[2], axis=1).sum())
        self._return += reward
        done = self._t >= self.T_MAX
        if done:
            self.agents = []
        terms = {**dict.fromkeys(self.AGENTS, False), "__all__": False}
        truncs = {**dict.fromkeys(self.AGENTS, done), "__all__": done}
        infos = {aid: {TEAM_RETURN: self._return} for aid in self.AGENTS}
        return self._obs(), dict.fromkeys(self.AGENTS, reward), terms, truncs, infos


# ---------------------------------------------------------------------- fast: the seed rule
def test_reset_seeds_differ_per_key_and_repeat_per_seed() -> None:
    keys = [
        dict(role=r, worker_index=w, env_index=i, generation=g, origin=o, reset_index=k)
        for r in (0, 1)
        for w in (0, 1, 2)
        for i in (0, 1, 7)
        for g in (0, 1)
        for o in (0, 800)
        for k in range(4)
    ]
    seeds = [reset_seed(entropy=SEED, **k) for k in keys]
    assert len(set(seeds)) == len(seeds)
    assert all(0 <= s < 2**SEED_BITS for s in seeds)
    assert seeds == [reset_seed(entropy=SEED, **k) for k in keys]
    assert seeds != [reset_seed(entropy=SEED + 1, **k) for k in keys]
    assert root_entropy(SEED) == SEED and root_entropy(None) != root_entropy(None)
    for bad in (-1, 1.5, True, "3"):
        with pytest.raises(ValueError, match=r"config\.seed"):
            root_entropy(bad)
    with pytest.raises(ValueError, match=r"config\.seed"):
        QMIXConfig().environment(RandomStartEnv).debugging(seed=-1).validate()
    with pytest.raises(ValueError, match=r"config\.seed"):
        ppo.build_ppo_config("spread", seed=-1)


def test_mpev2_env_standalone_seed_is_its_first_reset() -> None:
    env = mpev2.MPEv2Env({"env": "spread", "seed": SEED})
    first, _ = env.reset()
    second, _ = env.reset()
    again, _ = mpev2.MPEv2Env({"env": "spread"}).reset(seed=SEED)
    assert obs_digest(first) == obs_digest(again) != obs_digest(second)


# ---------------------------------------------------------------------- slow: training runs
def qmix_config(seed: int | None, *, num_env_runners: int, env: Any = "mpev2/spread", **env_runners: Any) -> Any:
    return (
        QMIXConfig()
        .environment(env)
        .env_runners(num_env_runners=num_env_runners, num_envs_per_env_runner=NUM_ENVS, **env_runners)
        .training(num_episodes_per_sample=EPISODES_PER_SAMPLE, **TINY_QMIX)
        .debugging(seed=seed)
    )


@pytest.mark.long
@pytest.mark.slow
def test_qmix_local_runner_episodes_fresh_and_reproducible(ray_session: None, tmp_path: Path) -> None:
    assert qmix_config(SEED, num_env_runners=0).env_runner_cls is FreshEpisodeEnvRunner
    assert_fresh_and_reproducible(
        lambda seed: qmix_config(seed, num_env_runners=0), tmp_path, starts_per_env=STARTS_PER_ENV
    )


@pytest.mark.long
@pytest.mark.slow
def test_qmix_remote_runner_episodes_fresh_and_reproducible(ray_session: None, tmp_path: Path) -> None:
    assert_fresh_and_reproducible(
        lambda seed: qmix_config(seed, num_env_runners=1), tmp_path, starts_per_env=STARTS_PER_ENV
    )


@pytest.mark.slow
def test_qmix_custom_env_episodes_fresh_and_reproducible(ray_session: None, tmp_path: Path) -> None:
    assert_fresh_and_reproducible(
        lambda seed: qmix_config(seed, num_env_runners=0, env=RandomStartEnv),
        tmp_path,
        starts_per_env=STARTS_PER_ENV,
    )


@pytest.mark.long
@pytest.mark.slow
def test_ppo_baseline_sub_envs_fresh_and_reproducible(ray_session: None, tmp_path: Path) -> None:
    def make(seed: int | None) -> Any:
        config = ppo.build_ppo_config(
            "spread", seed=seed, num_envs_per_runner=2, train_batch_size=800, minibatch_size=200, num_epochs=1
        )
        # Two remote runners: RLlib's seeds (seed + worker + sub-env) would overlap between them.
        return config.env_runners(num_env_runners=2)

    assert make(SEED).env_runner_cls is FreshEpisodeEnvRunner
    # 800 steps per iteration over 4 sub-envs: 2 episodes (100 steps) each per iteration.
    assert_fresh_and_reproducible(make, tmp_path, starts_per_env=ITERATIONS * 2)


@pytest.mark.long
@pytest.mark.slow
def test_restored_qmix_does_not_replay_the_original_episodes(ray_session: None, tmp_path: Path) -> None:
    out, checkpoint = tmp_path / "starts", tmp_path / "checkpoint"
    out.mkdir()
    algo = qmix_config(SEED, num_env_runners=1).callbacks(start_recorder(out)).build_algo()
    try:
        algo.train()
        algo.save_to_path(str(checkpoint))
        algo.train()
    finally:
        algo.stop()
    seen = set(out.glob(f"*{RECORD_SUFFIX}"))
    original = read_starts(out)

    def restored_run() -> dict[tuple[int, int], list[str]]:
        restored = Algorithm.from_checkpoint(str(checkpoint))
        try:
            assert restored.env_runner.get_state()[RESET_SEEDS_STATE]["generation"] == 1
            restored.train()
        finally:
            restored.stop()
        new = set(out.glob(f"*{RECORD_SUFFIX}")) - seen
        seen.update(new)
        return read_starts(out, new)

    first, second = restored_run(), restored_run()
    assert len(first) == NUM_ENVS  # the restored remote runner's 8 sub-envs recorded
    assert_same_prefix(first, second, RESETS_PER_SAMPLE // NUM_ENVS)  # same checkpoint, same episodes
    assert not set(all_digests(first)) & set(all_digests(original))
    assert len(set(all_digests(first))) == len(all_digests(first))


# ---------------------------------------------------------------------- random connector pieces
def _dropout_piece(runner: Any) -> Any:
    (piece,) = [c for c in runner._env_to_module.connectors if type(c).__name__ == "EntityDropout"]
    return piece


def _stream(seed: int) -> dict[str, Any]:
    return np.random.default_rng(seed).bit_generator.state


@pytest.mark.slow
def test_flicker_fusion_dropout_has_its_own_stream_per_runner_and_generation(ray_session: None) -> None:
    """EntityDropout is built with config.seed on every runner; the runner restarts it on a stream of its
    own (runner, generation), so two runners never drop alike and a restored run does not replay."""
    config = qmix_config(SEED, num_env_runners=1).flicker_fusion(enabled=True)
    algo = config.build_algo()
    try:
        key = dict(entropy=SEED, role=0, generation=0, origin=0)
        local = algo.env_runner
        assert _dropout_piece(local)._rng.bit_generator.state == _stream(connector_seed(worker_index=0, **key))

        def remote_state(runner: Any) -> dict[str, Any]:
            return _dropout_piece(runner)._rng.bit_generator.state

        (remote,) = algo.env_runner_group.foreach_env_runner(remote_state, local_env_runner=False)
        assert (
            remote == _stream(connector_seed(worker_index=1, **key)) != _dropout_piece(local)._rng.bit_generator.state
        )
        local.start_reset_generation(generation=1, origin=800)
        restored = _stream(connector_seed(worker_index=0, **{**key, "generation": 1, "origin": 800}))
        assert _dropout_piece(local)._rng.bit_generator.state == restored
    finally:
        algo.stop()
    seeds = {
        connector_seed(entropy=SEED, role=r, worker_index=w, generation=g, origin=o)
        for r in (0, 1)
        for w in (0, 1, 2)
        for g in (0, 1)
        for o in (0, 800)
    }
    assert len(seeds) == 24 and all(0 <= s < 2**SEED_BITS for s in seeds)


@pytest.mark.slow
def test_sampled_step_counts_are_rllibs(ray_session: None) -> None:
    """The runner logs its per-step counts once per sample(): the same totals as RLlib's per-step logging."""
    from ray.rllib.env.multi_agent_env_runner import MultiAgentEnvRunner

    config = qmix_config(SEED, num_env_runners=0, env="mpev2/tag")
    algo = config.build_algo()
    try:
        runner = algo.env_runner
        assert runner.env.copy is False  # MPEv2's observations are fresh: no defensive deep copy

        def counts() -> dict[str, Any]:
            runner.sample(num_episodes=NUM_ENVS, explore=True)
            metrics = runner.get_metrics()
            keys = ("num_env_steps_sampled", "num_episodes", "num_agent_steps_sampled", "num_module_steps_sampled")
            return {k: tree.map_structure(lambda s: s.peek() if hasattr(s, "peek") else s, metrics[k]) for k in keys}

        ours = counts()
        runner.start_reset_generation(generation=0, origin=0)  # the same episodes again
        original = FreshEpisodeEnvRunner._increase_sampled_metrics
        FreshEpisodeEnvRunner._increase_sampled_metrics = MultiAgentEnvRunner._increase_sampled_metrics
        try:
            theirs = counts()
        finally:
            FreshEpisodeEnvRunner._increase_sampled_metrics = original
        assert ours == theirs and ours["num_env_steps_sampled"] == NUM_ENVS * 200
        assert min(ours["num_agent_steps_sampled"].values()) < NUM_ENVS * 200  # late entries counted as such
    finally:
        algo.stop()


# ------------------------------------------------------------------ agent order (hash seed)
#: Samples exploring episodes (epsilon 0.5, FlickerFusion on) on a local runner; prints a digest
#: of every agent's actions. Run under two PYTHONHASHSEEDs: RLlib's set-ordered batches gave each
#: agent other random draws in each process (verified: 1 and 2 gave different digests before
#: AgentOrderEpisode).
ORDER_PROBE = """
import hashlib
import numpy as np
from rllib_ff.env_runner import FreshEpisodeEnvRunner
from rllib_ff.experiment import build_config
cfg = build_config("spread", "ff_mlp", seed=3, num_env_runners=0, overrides={"num_envs_per_env_runner": 2})
runner = FreshEpisodeEnvRunner(config=cfg)
runner.module["agent"].epsilon = 0.5
h = hashlib.sha256()
for ep in runner.sample(num_episodes=2, explore=True):
    assert type(ep).__name__ == "AgentOrderEpisode", type(ep)
    for aid in sorted(ep.agent_ids):
        h.update(aid.encode())
        h.update(np.asarray(ep.agent_episodes[aid].get_actions()).tobytes())
print(h.hexdigest())
"""


@pytest.mark.slow
def test_seeded_sampling_does_not_depend_on_the_hash_seed() -> None:
    import subprocess

    digests = set()
    for hash_seed in ("1", "2"):
        env = {**os.environ, "PYTHONHASHSEED": hash_seed, "OMP_NUM_THREADS": "1"}
        done = subprocess.run(
            [sys.executable, "-c", ORDER_PROBE], env=env, capture_output=True, text=True, timeout=300, check=False
        )
        assert done.returncode == 0, done.stderr[-3000:]
        digests.add(done.stdout.strip().splitlines()[-1])
    assert len(digests) == 1, digests


def test_agent_order_episode_sets_are_rllibs_in_env_order() -> None:
    from ray.rllib.env.multi_agent_episode import MultiAgentEpisode

    from rllib_ff.env_runner import AgentOrderEpisode

    ids = [f"agent_{i}" for i in (3, 0, 2, 1)]
    space = gym.spaces.Discrete(2)
    ep = MultiAgentEpisode(
        observation_space=dict.fromkeys(ids, space),
        action_space=dict.fromkeys(ids, space),
        agent_to_module_mapping_fn=lambda aid, episode: "agent",
    )
    ep.__class__ = AgentOrderEpisode
    ep.add_env_reset(observations=dict.fromkeys(ids, 0), infos={})
    acts = dict.fromkeys(ids, 1)
    ep.add_env_step(
        observations=dict.fromkeys(ids[:3], 1),
        actions=acts,
        rewards=dict.fromkeys(ids, 0.0),
        terminateds={ids[1]: True},
    )
    rllib = MultiAgentEpisode
    for name in ("get_agents_to_act", "get_agents_that_stepped"):
        ours, theirs = getattr(ep, name)(), getattr(rllib, name)(ep)
        assert ours == theirs and isinstance(theirs, set)
        assert list(ours) == [a for a in ids[:3] if a in theirs]  # the env's order
    assert ep.agent_ids == rllib.agent_ids.fget(ep) and list(ep.agent_ids) == ids
    assert ep.get_agents_to_act() - {ids[0]} == set(ids[2:3])  # still a Set


def test_agent_order_episode_sets_follow_entering_and_leaving_agents_across_cuts() -> None:
    """The agent sets read from the env-to-agent step map equal RLlib's (gathered observations) at
    every step of real MPEv2 episodes in which agents enter and leave, before and after ``cut``; the
    episodes pass RLlib's full validation after every step, which still catches a bad one."""
    from ray.rllib.env.multi_agent_episode import MultiAgentEpisode

    from rllib_ff.env_runner import AgentOrderEpisode

    domain = mpev2.Domain("enter_leave", {"agent": (2, 3), "target": 3}, intra={"agent": 2}, leave={"agent": 1})
    rng = np.random.default_rng(0)
    rllib = MultiAgentEpisode
    checked = 0
    for seed in range(4):
        env = mpev2.MPEv2Env({"env": "spread", "domain": domain})
        obs, infos = env.reset(seed=seed)
        ep = AgentOrderEpisode()
        ep.add_env_reset(observations=obs, infos=infos)
        seen_absent = False
        while not ep.is_done:
            for name in ("get_agents_to_act", "get_agents_that_stepped"):
                ours, theirs = getattr(ep, name)(), getattr(rllib, name)(ep)
                assert ours == theirs, (name, ep.env_t)
                assert list(ours) == [a for a in ep.agent_episodes if a in theirs]
            seen_absent |= len(ep.get_agents_that_stepped()) < len(ep.agent_episodes)
            checked += 1
            actions = {a: int(rng.integers(5)) for a in ep.get_agents_to_act()}
            obs, rewards, terms, truncs, infos = env.step(actions)
            ep.add_env_step(
                observations=obs, actions=actions, rewards=rewards, infos=infos, terminateds=terms, truncateds=truncs
            )
            ep.validate()  # outside add_env_step, the full check of every agent episode
            if ep.env_t % 30 == 0 and not ep.is_done:
                ep = ep.cut(len_lookback_buffer=1)  # the runner's cut between sample() calls
                assert isinstance(ep, AgentOrderEpisode)
        assert seen_absent  # an agent that had entered was absent (left) at some step
    assert checked > 100
    some = next(iter(ep.agent_episodes.values()))
    some.rewards.append(0.0)  # one reward too many: validate() must still catch it
    with pytest.raises(AssertionError):
        ep.validate()
