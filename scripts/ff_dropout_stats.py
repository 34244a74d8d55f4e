"""FlickerFusion's entity dropout measured on episodes stored by real RLlib env runners (MPEv2 Spread).

    python scripts/ff_dropout_stats.py --episodes 400 --seed 0

Three parts, each checked against its own rule, with a ``PASS`` / ``FAIL`` line per check (exit
status 1 if any fails):

1. ``ff_mlp`` training (the reference per-episode draw, in-domain, FlickerFusion's composition
   weights): one ``MultiAgentEnvRunner`` built from ``build_config("spread", "ff_mlp")`` samples
   ``--episodes`` episodes in ONE ``sample()`` call (its sub-envs reset themselves between episodes
   without re-seeding, so every episode is a new one; separate calls would replay the same
   seeds). From the stored (dropped) observations and the never-dropped ``state_mask``: no
   agent-step without a visible target, none without a visible other agent when one exists, the
   dropped count constant within every composition of an episode and shared by its agents, the
   fraction of episodes in which ``agent_0`` sees the full view at every step (the reference: about
   12%; checked within [8%, 16%]), and the reset compositions against the weights
   ``(c_init+1)*(c_intra+1)`` (agents 1:2:4, targets 1:4:6; within 4 standard errors).
2. ``train_draw="step"`` (the paper-text ablation): per agent-step the dropped targets are uniform
   on ``0..n`` (within 4 standard errors), and the count changes within compositions.
3. ``ff_mlp_noda`` evaluation (``mode="uniform"``, the "without DA" rule) on an evaluation env
   runner built from the evaluation config, in every domain: one count per episode and type at
   every step, within ``0..max(0, n_reset + intra_max - N_train)``, each value of that range seen
   (OOD), nothing dropped in-domain.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections import Counter
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

CAPS = (7, 7)  # Spread: agent, target slot blocks
N_TRAIN = (4, 4)
AGENT_WEIGHTS = (1, 2, 4)  # (c_init+1)*(c_intra+1) for n_reset = 1, 2, 3
TARGET_WEIGHTS = (1, 4, 6)
FULL_VIEW_RANGE = (0.08, 0.16)

failures: list[str] = []


def check(ok: bool, what: str) -> None:
    print(f"  {'PASS' if ok else 'FAIL'}  {what}")
    if not ok:
        failures.append(what)


def counts(mask: np.ndarray) -> np.ndarray:
    """``[T, 2]`` present rows per type block of ``[T, E]`` masks."""
    return np.asarray(mask).reshape(len(mask), len(CAPS), -1).sum(-1)


def agent_views(episode: Any) -> dict[Any, tuple[np.ndarray, np.ndarray]]:
    """agent id -> (present [T, 2] from state_mask, visible [T, 2] from the stored entity_mask)."""
    out = {}
    for aid, sa in episode.agent_episodes.items():
        obs = sa.get_observations(slice(None))
        if isinstance(obs, list):
            obs = {k: np.stack([o[k] for o in obs]) for k in ("entity_mask", "state_mask")}
        out[aid] = (counts(obs["state_mask"]), counts(obs["entity_mask"]))
    return out


def runner_for(config: Any) -> Any:
    from ray.rllib.env.multi_agent_env_runner import MultiAgentEnvRunner

    from rllib_ff.qmix.constants import AGENT_MODULE

    config.validate()
    runner = MultiAgentEnvRunner(config=config)
    runner.module[AGENT_MODULE].epsilon = 1.0  # random actions: only the views matter here
    return runner


def part_reference_draw(n_episodes: int, seed: int) -> None:
    from rllib_ff.experiment import build_config

    cfg = build_config("spread", "ff_mlp", seed=seed, num_env_runners=0)
    cfg.validate()  # FlickerFusion sets the training runners' composition_weights here
    print(
        f"1. ff_mlp training on a real env runner: {cfg.num_envs_per_env_runner} envs, env_config "
        f"{dict(cfg.env_config)}, train_draw={cfg.flicker_fusion_config['train_draw']!r}"
    )
    runner = runner_for(cfg)
    episodes = [ep for ep in runner.sample(num_episodes=n_episodes, explore=True) if ep.is_done]
    n_steps = no_target = no_other = inconsistent = 0
    full_view, n_reset = [], []
    visible_frac = []
    for ep in episodes:
        views = agent_views(ep)
        by_comp: dict[tuple, set] = {}
        for present, visible in views.values():
            n_steps += len(present)
            no_target += int(np.sum(visible[:, 1] == 0))
            no_other += int(np.sum((present[:, 0] >= 2) & (visible[:, 0] < 2)))
            for p, d in zip(map(tuple, present), map(tuple, present - visible)):
                by_comp.setdefault(p, set()).add(d)
            visible_frac.append(visible.sum() / present.sum())
        inconsistent += any(len(v) > 1 for v in by_comp.values())
        present0, visible0 = views["agent_0"]
        full_view.append(bool(np.all(present0 == visible0)))
        n_reset.append(tuple(present0[0]))
    n = len(episodes)
    print(f"  {n} episodes ({len({ep.id_ for ep in episodes})} distinct ids), {n_steps} agent-steps")
    check(no_target == 0, f"agent-steps with zero visible targets: {no_target}")
    check(no_other == 0, f"agent-steps with zero visible other agents while one exists: {no_other}")
    check(inconsistent == 0, f"episodes whose count changes within a composition or between agents: {inconsistent}")
    frac = float(np.mean(full_view))
    se = float(np.sqrt(frac * (1 - frac) / n))
    check(
        FULL_VIEW_RANGE[0] <= frac <= FULL_VIEW_RANGE[1],
        f"episodes in which agent_0 sees the full view every step: {frac:.3f} +- {se:.3f} (reference ~0.12)",
    )
    print(f"  mean visible fraction per agent-episode: {np.mean(visible_frac):.3f} (reference 0.75)")
    for l, (name, weights) in enumerate((("agents", AGENT_WEIGHTS), ("targets", TARGET_WEIGHTS))):
        got = Counter(r[l] for r in n_reset)
        p = np.asarray(weights) / sum(weights)
        z = [(got[k + 1] - n * p[k]) / np.sqrt(n * p[k] * (1 - p[k])) for k in range(3)]
        table = ", ".join(f"n={k + 1}: {got[k + 1]} (expected {n * p[k]:.1f}, z={z[k]:+.2f})" for k in range(3))
        check(all(abs(x) < 4 for x in z), f"reset {name} {table}")


def part_step_draw(n_episodes: int, seed: int) -> None:
    from rllib_ff.experiment import build_config

    cfg = build_config("spread", "ff_mlp", seed=seed + 1, num_env_runners=0).flicker_fusion(train_draw="step")
    print(f"2. train_draw='step' (paper-text ablation) on a real env runner, {n_episodes} episodes")
    runner = runner_for(cfg)
    episodes = [ep for ep in runner.sample(num_episodes=n_episodes, explore=True) if ep.is_done]
    by_n: dict[int, Counter] = {}
    varying = 0
    for ep in episodes:
        comp_counts: dict[tuple, set] = {}
        for present, visible in agent_views(ep).values():
            for p, v in zip(present, visible):
                by_n.setdefault(int(p[1]), Counter())[int(p[1] - v[1])] += 1
                comp_counts.setdefault(tuple(p), set()).add(tuple(p - v))
        varying += any(len(s) > 1 for s in comp_counts.values())
    for n_t in sorted(by_n):
        c = by_n[n_t]
        total = sum(c.values())
        p = 1.0 / (n_t + 1)
        z = [(c[k] - total * p) / np.sqrt(total * p * (1 - p)) for k in range(n_t + 1)]
        shown = ", ".join(f"{k}: {c[k]}" for k in range(n_t + 1))
        check(
            set(c) <= set(range(n_t + 1)) and all(abs(x) < 4 for x in z),
            f"{n_t} targets present: dropped counts {shown} (uniform on 0..{n_t}; max |z| {max(map(abs, z)):.2f})",
        )
    check(varying > len(episodes) // 2, f"episodes whose count changes within a composition: {varying}/{len(episodes)}")


def part_without_da(n_episodes: int, seed: int) -> None:
    import mpev2

    from rllib_ff.experiment import build_config

    print(f"3. ff_mlp_noda evaluation ('without DA') on evaluation env runners, {n_episodes} episodes per domain")
    for domain in mpev2.DOMAINS:
        train_cfg = build_config("spread", "ff_mlp_noda", seed=seed + 2, num_env_runners=0)
        train_cfg.validate()
        cfg = train_cfg.get_evaluation_config_object()
        cfg.environment(env_config={**cfg.env_config, "domain": domain, "evaluation": True})
        intra = mpev2.domains.intra_max("spread", domain)
        runner = runner_for(cfg)
        episodes = [ep for ep in runner.sample(num_episodes=n_episodes, explore=False) if ep.is_done]
        not_constant = out_of_range = 0
        seen: list[set] = [set(), set()]
        bounds: list[set] = [set(), set()]
        for ep in episodes:
            views = agent_views(ep)
            present0 = views["agent_0"][0][0]
            w = {tuple(p - v) for present, visible in views.values() for p, v in zip(present, visible)}
            not_constant += len(w) != 1
            for k in w:
                for l, t in enumerate(("agent", "target")):
                    hi = max(0, int(present0[l]) + intra[t] - N_TRAIN[l])
                    out_of_range += not 0 <= k[l] <= hi
                    seen[l].add(int(k[l]))
                    bounds[l].add(hi)
        check(
            not_constant == 0 and out_of_range == 0,
            f"{domain}: one count per episode and type at every step ({not_constant} episodes not), "
            f"within 0..max(0, n_reset + intra_max - N_train) ({out_of_range} out of range); "
            f"counts seen: agents {sorted(seen[0])}, targets {sorted(seen[1])}",
        )
        if domain == "in_domain":
            check(seen == [{0}, {0}], "in_domain: nothing dropped")
        else:
            check(
                all(seen[l] == set(range(max(bounds[l]) + 1)) for l in range(2)),
                f"{domain}: every count of 0..{[max(b) for b in bounds]} occurs",
            )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=400, help="episodes of part 1 (parts 2 and 3: a fifth, >= 16)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    import rllib_ff  # noqa: F401 - registers the mpev2/<env> ids

    part_reference_draw(args.episodes, args.seed)
    part_step_draw(max(16, args.episodes // 5), args.seed)
    part_without_da(max(16, args.episodes // 5), args.seed)
    print("all checks passed" if not failures else f"{len(failures)} check(s) failed")
    return 0 if not failures else 1


if __name__ == "__main__":
    sys.exit(main())
