"""Random-action soak test of every MPEv2 env: observations and rewards stay finite and in-space.

For every env of ``mpev2.ENVS`` it runs ``--steps`` env steps (one ``ParallelEnv.step`` = one
step), split across the three domains of ``mpev2.DOMAINS`` (the remainder goes to the first
ones), with uniformly random discrete actions for the agents in ``env.agents`` and a reset
whenever ``env.agents`` is empty. After every reset and every step it checks:

- every observation array, all keys (``mpev2.Keys.ALL``), of every agent is finite (no NaN/inf);
- every reward, and the shared ``team_return`` info, is finite;
- rewards, terminations and truncations are given for exactly the observed agents;
- on every 97th step (and every reset): each observation is in the agent's observation space
  (``space.contains``).

Each ``(env, domain)`` run has its own generator, seeded from ``(--seed, env index, domain
index)``; its first ``reset`` is seeded with an int drawn from it and later resets continue the
env's own generator, so a run (and the first bad step it reports) is reproducible from
``--seed`` alone, whatever ``--steps`` is. Per env it prints steps, wall time, the largest
``|reward|`` and ``|entities|`` value seen and OK/FAIL; on a failure it prints the first bad
step of that env (env, domain, seed, step, episode step, agent, key) and the exit code is 1.

Usage: ``.venv/bin/python scripts/check_finite.py [--steps 100000] [--seed 0]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

CONTAINS_EVERY = 97
N_ACTIONS = 5


@dataclass
class Failure:
    """The first bad step of an ``(env, domain)`` run."""

    env: str
    domain: str
    seed: int
    step: int  # steps taken in this (env, domain) run; 0 = the first reset
    episode: int
    episode_step: int  # steps taken in the episode; 0 = its reset
    agent: str
    key: str
    what: str

    def __str__(self) -> str:
        return (
            f"first bad step: env={self.env} domain={self.domain} seed={self.seed} step={self.step} "
            f"(episode {self.episode}, episode step {self.episode_step}) agent={self.agent} key={self.key}: "
            f"{self.what}"
        )


@dataclass
class Stats:
    steps: int = 0
    max_abs_reward: float = 0.0
    max_abs_entities: float = 0.0


def _bad_value(x: Any) -> str:
    arr = np.asarray(x)
    if arr.dtype.kind not in "fc":
        return ""
    bad = ~np.isfinite(arr)
    if not bad.any():
        return ""
    return f"non-finite value(s) {arr[bad][:4].tolist()} at index {np.argwhere(bad)[0].tolist()}"


def check_obs(env: Any, obs: dict, infos: dict, sample: bool) -> tuple[str, str, str] | None:
    """-> (agent, key, what) of the first problem in a step's observations, or None."""
    from mpev2 import Keys

    for aid, o in obs.items():
        if set(o) != set(Keys.ALL):
            return aid, "<keys>", f"observation keys {sorted(o)} != {sorted(Keys.ALL)}"
        for key in Keys.ALL:
            what = _bad_value(o[key])
            if what:
                return aid, key, what
        if sample:
            space = env.observation_space(aid)
            if not space.contains(o):
                for key in Keys.ALL:
                    sub, val = space[key], o[key]
                    if not sub.contains(val):
                        arr = np.asarray(val)
                        return (
                            aid,
                            key,
                            (
                                f"not in {sub} (dtype {arr.dtype}, shape {arr.shape}, "
                                f"min {arr.min() if arr.size else None}, max {arr.max() if arr.size else None})"
                            ),
                        )
                return aid, "<dict>", f"observation not in {space}"
        team_return = infos[aid]["team_return"]
        if not np.isfinite(team_return):
            return aid, "info.team_return", f"non-finite team_return {team_return!r}"
    return None


def run_domain(env_name: str, domain: str, seed: int, n_steps: int, stats: Stats) -> Failure | None:
    import mpev2

    env = mpev2.parallel_env(env_name, domain)
    rng = np.random.default_rng(seed)
    reset_seed = int(rng.integers(2**31))
    step = episode = episode_step = 0

    def fail(agent: str, key: str, what: str) -> Failure:
        return Failure(env_name, domain, seed, step, episode, episode_step, agent, key, what)

    obs, infos = env.reset(seed=reset_seed)
    bad = check_obs(env, obs, infos, sample=True)
    if bad:
        return fail(*bad)
    entities_key = mpev2.Keys.ENTITIES
    while step < n_steps:
        if not env.agents:
            obs, infos = env.reset()
            episode += 1
            episode_step = 0
            bad = check_obs(env, obs, infos, sample=True)
            if bad:
                return fail(*bad)
        acts = rng.integers(0, N_ACTIONS, size=len(env.agents)).tolist()
        obs, rewards, terms, truncs, infos = env.step(dict(zip(env.agents, acts, strict=True)))
        step += 1
        episode_step += 1
        stats.steps += 1
        ids = set(obs)
        for name, d in (("rewards", rewards), ("terminations", terms), ("truncations", truncs)):
            if set(d) != ids:
                return fail("<all>", name, f"{name} keys {sorted(d)} != observation keys {sorted(ids)}")
        for aid, r in rewards.items():
            if not np.isfinite(r):
                return fail(aid, "reward", f"non-finite reward {r!r}")
            stats.max_abs_reward = max(stats.max_abs_reward, abs(float(r)))
        bad = check_obs(env, obs, infos, sample=step % CONTAINS_EVERY == 0)
        if bad:
            return fail(*bad)
        for o in obs.values():
            stats.max_abs_entities = max(stats.max_abs_entities, float(np.abs(o[entities_key]).max()))
    env.close()
    return None


def split(total: int, parts: int) -> list[int]:
    base, extra = divmod(total, parts)
    return [base + (1 if k < extra else 0) for k in range(parts)]


def domain_seed(seed: int, env_index: int, domain_index: int) -> int:
    """A reproducible per-(env, domain) seed derived from ``--seed``."""
    return int(np.random.SeedSequence([seed, env_index, domain_index]).generate_state(1)[0])


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=100_000, help="env steps per env, split over the 3 domains")
    p.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    p.add_argument("--envs", nargs="+", default=None, help="only these envs (default: all of mpev2.ENVS)")
    args = p.parse_args(argv)
    if args.steps < 1:
        p.error("--steps must be >= 1")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    import mpev2

    args = parse_args(argv)
    envs = list(args.envs) if args.envs else list(mpev2.ENVS)
    unknown = [e for e in envs if e not in mpev2.ENVS]
    if unknown:
        print(f"unknown env(s) {unknown}; allowed: {list(mpev2.ENVS)}", file=sys.stderr)
        return 2
    print(
        f"MPEv2 finiteness check: {args.steps} random-action steps per env over domains "
        f"{list(mpev2.DOMAINS)}, seed {args.seed}; space.contains every {CONTAINS_EVERY}th step"
    )
    print(f"{'env':<10} {'steps':>8} {'wall s':>7} {'max|reward|':>12} {'max|obs entities|':>18}  result")
    failures: list[Failure] = []
    for ei, env_name in enumerate(mpev2.ENVS):
        if env_name not in envs:
            continue
        stats = Stats()
        failure = None
        t0 = time.perf_counter()
        for di, (dom, n) in enumerate(zip(mpev2.DOMAINS, split(args.steps, len(mpev2.DOMAINS)), strict=True)):
            if n == 0:
                continue
            failure = run_domain(env_name, dom, domain_seed(args.seed, ei, di), n, stats)
            if failure:
                break
        wall = time.perf_counter() - t0
        result = "FAIL" if failure else "OK"
        print(
            f"{env_name:<10} {stats.steps:>8} {wall:>7.1f} {stats.max_abs_reward:>12.4g} "
            f"{stats.max_abs_entities:>18.4g}  {result}"
        )
        if failure:
            print(f"  {failure}")
            failures.append(failure)
    if failures:
        print(f"FAIL: {len(failures)} env(s) failed")
        return 1
    print("all envs OK")
    return 0


if __name__ == "__main__":
    sys.exit(main())
