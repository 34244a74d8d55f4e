"""Env step rate of MPEv2 Spread against MPE2's ``simple_spread_v3``, measured in the same run.

What is measured
----------------
Env steps per second (one ``ParallelEnv.step`` call = one env step, whatever the number of
agents) with random discrete actions, through each library's PettingZoo *parallel* API:

- ``MPEv2 spread 3v3``: ``mpev2.parallel_env("spread", Domain("bench_3v3", init={"agent": 3,
  "target": 3}))``: exactly 3 agents and 3 targets, nothing enters or leaves; default slot
  capacity (the maximum over spread's domains, so observations carry padding rows, as in a
  real run). This is the numerator of the headline ratio.
- ``MPEv2 spread 3v3 cap=3``: the same with ``max_entities=3`` (no padding rows), for reference.
- ``MPE2 simple_spread_v3 N=3``: ``mpe2.simple_spread_v3.parallel_env(N=3, max_cycles=100)``;
  ``max_cycles=100`` matches MPEv2 Spread's ``t_max = 100``, so both reset equally often.
- ``MPEv2 spread ood1``: ``mpev2.parallel_env("spread", "ood1")`` (5 agents + 5 targets, 1-2
  agents entering mid-episode).
- with ``--all``: every ``(env, domain)`` pair of ``mpev2.ENVS`` x ``mpev2.DOMAINS``.

How
---
Every loop does the same work per step: actions come from a block of random ints pre-generated
with numpy (``Generator.integers(0, 5)``, converted to Python ints), the ``{agent: action}``
dict is built per step from ``env.agents``, and the env is reset (unseeded, continuing its own
generator) whenever ``env.agents`` is empty. Each measurement runs for a fixed wall time
(``--seconds``) after a warm-up (``--warmup``) on the same env object; the clock is read every
16 steps. The configurations are measured round-robin ``--repeats`` times (interleaved, so
that drifts in machine load hit all of them alike) and the median rate is reported. The
headline is ``MPEv2 / MPE2`` on the medians, against the target (>= 5x, stretch 10x).

Nothing in the process environment is changed; the header records the numpy version and
``OPENBLAS_CORETYPE`` (if set), which affect numpy's speed.

Usage: ``.venv/bin/python scripts/bench_env.py [--seconds 5] [--repeats 3] [--all]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any

import numpy as np

TARGET = 5.0
STRETCH = 10.0
N_ACTIONS = 5  # both libraries: discrete [no_action, left, right, down, up]
ACTION_BLOCK = 4096  # pre-generated action rows, cycled
CLOCK_EVERY = 16  # steps between clock reads
MPE2_MAX_CYCLES = 100  # = MPEv2 Spread t_max

MPEV2_3V3 = "MPEv2 spread 3v3"
MPEV2_3V3_CAP3 = "MPEv2 spread 3v3 cap=3"
MPE2_3 = "MPE2 simple_spread_v3 N=3"
MPEV2_OOD1 = "MPEv2 spread ood1"


@dataclass
class Config:
    """One benchmarked env: a label and a factory for a fresh ParallelEnv."""

    label: str
    make: Callable[[], Any]
    rates: list[float] = field(default_factory=list)
    env: Any = None

    @property
    def median(self) -> float:
        return statistics.median(self.rates)


def make_configs(include_all: bool) -> list[Config]:
    import mpev2
    from mpe2 import simple_spread_v3

    dom_3v3 = mpev2.Domain("bench_3v3", init={"agent": 3, "target": 3})
    configs = [
        Config(MPEV2_3V3, lambda: mpev2.parallel_env("spread", dom_3v3)),
        Config(MPE2_3, lambda: simple_spread_v3.parallel_env(N=3, max_cycles=MPE2_MAX_CYCLES)),
        Config(MPEV2_3V3_CAP3, lambda: mpev2.parallel_env("spread", dom_3v3, max_entities=3)),
        Config(MPEV2_OOD1, lambda: mpev2.parallel_env("spread", "ood1")),
    ]
    if include_all:
        for env in mpev2.ENVS:
            for dom in mpev2.DOMAINS:
                label = f"MPEv2 {env} {dom}"
                if label not in {c.label for c in configs}:  # spread ood1 is already in
                    configs.append(Config(label, lambda e=env, d=dom: mpev2.parallel_env(e, d)))
    return configs


def run_steps(env: Any, actions: list[list[int]], seconds: float) -> tuple[int, float]:
    """Step ``env`` with random actions for ``seconds`` of wall time -> (env steps, elapsed)."""
    n_rows = len(actions)
    steps = 0
    row = 0
    perf = time.perf_counter
    start = perf()
    deadline = start + seconds
    while True:
        for _ in range(CLOCK_EVERY):
            if not env.agents:
                env.reset()
            a = actions[row]
            row += 1
            if row == n_rows:
                row = 0
            env.step({agent: a[j] for j, agent in enumerate(env.agents)})
            steps += 1
        now = perf()
        if now >= deadline:
            return steps, now - start


def measure(cfg: Config, seconds: float, warmup: float, seed: int) -> float:
    """One timed window (after a warm-up) on ``cfg``'s env -> env steps per second."""
    env = cfg.env
    n_agents = len(env.possible_agents)
    actions = np.random.default_rng(seed).integers(0, N_ACTIONS, size=(ACTION_BLOCK, n_agents)).tolist()
    if warmup > 0:
        run_steps(env, actions, warmup)
    steps, elapsed = run_steps(env, actions, seconds)
    return steps / elapsed


def header(args: argparse.Namespace) -> list[str]:
    def version(pkg: str) -> str:
        try:
            return metadata.version(pkg)
        except metadata.PackageNotFoundError:
            return "?"

    coretype = os.environ.get("OPENBLAS_CORETYPE")
    return [
        "MPEv2 env step rate benchmark (PettingZoo parallel API, random discrete actions)",
        f"python {platform.python_version()} | numpy {np.__version__} | pettingzoo {version('pettingzoo')} "
        f"| mpe2 {version('mpe2')} | OPENBLAS_CORETYPE={coretype if coretype is not None else '(unset)'}",
        f"machine: {platform.machine()} {platform.processor() or platform.platform()} | cpus {os.cpu_count()}",
        f"timing: {args.repeats} interleaved repeat(s) x {args.seconds:g} s per config after a "
        f"{args.warmup:g} s warm-up; median reported; 1 parallel step = 1 env step",
        f"MPE2: simple_spread_v3.parallel_env(N=3, max_cycles={MPE2_MAX_CYCLES}) (= MPEv2 Spread t_max), "
        "discrete actions",
    ]


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--seconds", type=float, default=5.0, help="timed wall time per config and repeat (default 5)")
    p.add_argument("--repeats", type=int, default=3, help="interleaved repeats; the median is reported (default 3)")
    p.add_argument("--warmup", type=float, default=0.5, help="warm-up seconds before each timed window (default 0.5)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random actions and the first reset (default 0)")
    p.add_argument("--all", action="store_true", help="also measure every (env, domain) pair of MPEv2")
    args = p.parse_args(argv)
    if args.seconds <= 0 or args.repeats < 1 or args.warmup < 0:
        p.error("need --seconds > 0, --repeats >= 1, --warmup >= 0")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    for line in header(args):
        print(line)
    configs = make_configs(args.all)
    for k, cfg in enumerate(configs):
        cfg.env = cfg.make()
        cfg.env.reset(seed=args.seed + k)
    for r in range(args.repeats):
        for k, cfg in enumerate(configs):
            cfg.rates.append(measure(cfg, args.seconds, args.warmup, seed=args.seed + 1000 * r + k))
    print()
    width = max(len(c.label) for c in configs)
    print(f"{'config':<{width}}  {'env steps/s (median)':>20}  per repeat")
    for cfg in configs:
        reps = ", ".join(f"{x:,.0f}" for x in cfg.rates)
        print(f"{cfg.label:<{width}}  {cfg.median:>20,.0f}  [{reps}]")
    by_label = {c.label: c for c in configs}
    ours, theirs = by_label[MPEV2_3V3], by_label[MPE2_3]
    ratio = ours.median / theirs.median
    per_repeat = ", ".join(f"{a / b:.1f}x" for a, b in zip(ours.rates, theirs.rates, strict=True))
    cap3 = by_label[MPEV2_3V3_CAP3].median / theirs.median
    print()
    print(f"MPEv2 / MPE2 = {ratio:.1f}x  ({MPEV2_3V3} vs {MPE2_3}; per repeat: {per_repeat})")
    print(
        f"target >= {TARGET:g}x: {'MET' if ratio >= TARGET else 'NOT MET'}; "
        f"stretch >= {STRETCH:g}x: {'MET' if ratio >= STRETCH else 'NOT MET'}"
    )
    print(f"(reference: with max_entities=3, i.e. no padding rows, MPEv2 / MPE2 = {cap3:.1f}x)")
    print(f"MPEv2 spread ood1 rate: {by_label[MPEV2_OOD1].median:,.0f} env steps/s")
    for cfg in configs:
        cfg.env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
