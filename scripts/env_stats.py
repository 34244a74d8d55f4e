"""Random-policy statistics of every MPEv2 cell: team return and contact counts, mean +- std.

A fingerprint of the dynamics: any change to the physics, the scripted bots, spawning or the
rewards moves these numbers, so the table is kept in ``docs/mpev2.md`` and rerun after such
a change.

What is measured
----------------
For every env of ``--envs``, every domain of ``mpev2.DOMAINS`` and both entry windows
(``train``: entries uniform in ``[0, t_max)``; ``eval``: in ``[10, t_max - 10)``, i.e.
``parallel_env(..., evaluation=True)``), ``--episodes`` full episodes in which every agent of
``env.agents`` takes a uniformly random action in ``{0..4}`` each step. Per episode:

- the team return (the sum over steps of the one team reward);
- a contact count: the number of (entity, entity) pairs of the env's counted types that
  overlap (``d(i, j) = |p_i - p_j| - r_i - r_j < 0``), summed over the episode's steps, on the
  state each step returns (after its physics and its entries). Counted pairs per env:

  - ``tag``, ``repel``, ``hunt``: agent-adversary collisions (Tag's reward pays -2 for each);
  - ``guard``: agent-target contacts (the reward pays -5 for each);
  - ``spread``: agent-target overlaps (an agent sitting on a target; nothing collides there);
  - ``adversary``: adversary-target overlaps (an adversary sitting on a target).

The table gives mean +- std over the episodes (``std``: population standard deviation,
``ddof=0``). Seeds are fixed: episode ``k`` of every cell is reset with seed ``--seed + k``
(exactly ``env.reset(seed=--seed + k)``) and its actions come from
``numpy.random.default_rng([--seed + k, 1])``, so the table is reproducible from ``--seed``.

Usage: ``.venv/bin/python scripts/env_stats.py [--episodes 200] [--seed 0] [--envs tag hunt]
[--out docs/table.md]``. The markdown table goes to stdout, and to ``--out`` if given.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

N_ACTIONS = 5
ACTION_STREAM = 1  # second word of the action generator's seed: distinct from the env's stream
WINDOWS = {"train": False, "eval": True}  # window label -> parallel_env(evaluation=...)

#: env -> (label of the counted pairs, the two entity types whose overlaps are counted).
COUNTED: dict[str, tuple[str, tuple[str, str]]] = {
    "spread": ("agent-target overlaps", ("agent", "target")),
    "tag": ("agent-adversary collisions", ("agent", "adversary")),
    "adversary": ("adversary-target overlaps", ("adversary", "target")),
    "guard": ("agent-target contacts", ("agent", "target")),
    "repel": ("agent-adversary collisions", ("agent", "adversary")),
    "hunt": ("agent-adversary collisions", ("agent", "adversary")),
}


@dataclass(frozen=True)
class Cell:
    """The statistics of one (env, domain, window) cell."""

    env: str
    domain: str
    window: str
    returns: np.ndarray
    contacts: np.ndarray

    def row(self) -> str:
        label = COUNTED[self.env][0]
        return f"| {self.env} | {self.domain} | {self.window} | {_pm(self.returns)} | {_pm(self.contacts)} | {label} |"


def _pm(x: np.ndarray) -> str:
    return f"{x.mean():.1f} +- {x.std():.1f}"


def run_cell(env_name: str, domain: str, window: str, *, episodes: int, seed: int) -> Cell:
    """``episodes`` random-policy episodes of one cell -> per-episode returns and contact counts."""
    import mpev2

    env = mpev2.parallel_env(env_name, domain, evaluation=WINDOWS[window])
    world = env.sim.world
    type_a, type_b = (world.type_names.index(t) for t in COUNTED[env_name][1])
    returns = np.zeros(episodes)
    contacts = np.zeros(episodes)
    for k in range(episodes):
        env.reset(seed=seed + k)
        rng = np.random.default_rng([seed + k, ACTION_STREAM])
        info: dict = {}
        n = 0
        while env.agents:
            acts = rng.integers(0, N_ACTIONS, size=len(env.agents)).tolist()
            _, _, _, _, infos = env.step(dict(zip(env.agents, acts, strict=True)))
            info = next(iter(infos.values()))
            n += int((world.distance(world.slots(type_a), world.slots(type_b)) < 0).sum())
        returns[k] = info[mpev2.pettingzoo_env.TEAM_RETURN]
        contacts[k] = n
    env.close()
    return Cell(env_name, domain, window, returns, contacts)


def table(cells: Sequence[Cell], *, episodes: int, seed: int) -> list[str]:
    """The markdown table (with a one-line caption) of ``cells``."""
    return [
        f"Uniform-random policy, {episodes} episodes per cell, episode k reset with seed {seed} + k; "
        "mean +- std (ddof=0) per episode.",
        "",
        "| env | domain | window | team return | contacts per episode | counted |",
        "|---|---|---|---|---|---|",
        *(c.row() for c in cells),
    ]


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    import mpev2

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=200, help="episodes per (env, domain, window) cell (default 200)")
    p.add_argument("--seed", type=int, default=0, help="episode k is reset with seed SEED + k (default 0)")
    p.add_argument("--envs", nargs="+", default=list(mpev2.ENVS), help="envs to run (default: all of mpev2.ENVS)")
    p.add_argument("--out", default=None, help="also write the markdown table to this file")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error(f"--episodes must be >= 1, got {args.episodes}")
    if args.seed < 0:
        p.error(f"--seed must be >= 0 (numpy seeds are non-negative), got {args.seed}")
    unknown = [e for e in args.envs if e not in mpev2.ENVS]
    if unknown:
        p.error(f"unknown env(s) {unknown}; allowed: {list(mpev2.ENVS)}")
    if args.out is not None and Path(args.out).is_dir():
        p.error(f"--out must be a file path, got the directory {args.out!r}")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    import mpev2

    args = parse_args(argv)
    envs = [e for e in mpev2.ENVS if e in args.envs]  # the registry's order, each env once
    cells = []
    t0 = time.perf_counter()
    for env_name in envs:
        for domain in mpev2.DOMAINS:
            for window in WINDOWS:
                cells.append(run_cell(env_name, domain, window, episodes=args.episodes, seed=args.seed))
    lines = table(cells, episodes=args.episodes, seed=args.seed)
    print("\n".join(lines))
    print(f"\n({len(cells)} cells in {time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    if args.out is not None:
        from mpev2.fileio import atomic_file

        with atomic_file(Path(args.out), suffix=".md") as tmp:
            Path(tmp).write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
