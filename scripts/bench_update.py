"""Microbenchmark of QMIX's pieces in ONE process (no Ray actors): the env runner's step, the
episode conversion and one learner update, on real MPEv2 episodes at the project defaults.

1. A local env runner of the config's class (``FreshEpisodeEnvRunner``, as in training; the config's
   envs per runner, the QMIX agent module, epsilon 1) samples ``--episodes`` whole episodes;
   printed: env steps/s inside ``sample``.
2. ``episode_to_arrays`` converts each; printed: the median ms per episode.
3. The learner (``config.build_learner()``) runs ``--updates`` updates on batches of
   ``train_batch_size`` of those episodes (``stack_episodes``); printed: the median ms per update
   and the learner-bound ceiling it implies at ``num_updates_per_iteration`` updates per
   ``episodes_per_sample`` sampled episodes.

``torch.set_num_threads(1)`` (the env runner and the learner each get one core). ``--profile``
prints a ``torch.profiler`` table of one update. ``--compare-reference`` alternates updates of
the learner's packed unroll with its slow step-by-step reference (the learner's public
``reference_unroll`` switch) in the same process and prints both medians, a comparison that
holds on a busy machine. Each time is printed as wall time and as the thread's CPU time
(``time.thread_time``), which other processes on a busy machine inflate far less.

Usage: ``.venv/bin/python scripts/bench_update.py [--env spread] [--method qmix_mlp]
[--set num_updates_per_iteration=8] [--updates 20] [--episodes 32] [--profile]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from collections.abc import Sequence

os.environ.setdefault("OMP_NUM_THREADS", "1")


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="spread")
    p.add_argument("--method", default="qmix_mlp")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    p.add_argument("--updates", type=int, default=20)
    p.add_argument("--episodes", type=int, default=32)
    p.add_argument("--profile", action="store_true")
    p.add_argument("--compare-reference", action="store_true")
    args = p.parse_args(argv)
    from rllib_ff.configs import parse_set_items

    try:
        overrides = parse_set_items(args.set)
    except ValueError as e:
        p.error(str(e))

    import numpy as np
    import torch

    from rllib_ff.experiment import build_config
    from rllib_ff.qmix.constants import AGENT_MODULE
    from rllib_ff.qmix.episodes import episode_to_arrays
    from rllib_ff.qmix.replay import stack_episodes

    torch.set_num_threads(1)
    torch.manual_seed(0)
    cfg = build_config(args.env, args.method, seed=0, overrides=overrides, num_env_runners=0)
    cfg.validate()
    agent_ids = cfg.env_info().agent_ids

    runner = cfg.env_runner_cls(config=cfg)  # the runner training uses (FreshEpisodeEnvRunner)
    runner.module[AGENT_MODULE].epsilon = 1.0
    runner.sample(num_episodes=cfg.num_envs_per_env_runner)  # warm-up
    episodes = []
    steps, inside, inside_cpu = 0, 0.0, 0.0
    while len(episodes) < args.episodes:
        t0, c0 = time.perf_counter(), time.thread_time()
        eps = runner.sample(num_episodes=cfg.num_envs_per_env_runner)
        inside += time.perf_counter() - t0
        inside_cpu += time.thread_time() - c0
        steps += sum(ep.env_steps() for ep in eps)
        episodes += eps
    convert_ms = []
    arrays = []
    for ep in episodes:
        t0 = time.perf_counter()
        arrays.append(episode_to_arrays(ep, agent_ids=agent_ids))
        convert_ms.append(1e3 * (time.perf_counter() - t0))
    runner.stop()
    t_len = statistics.median(len(a["reward"]) for a in arrays)
    print(
        f"{args.env} {args.method}: runner.sample {steps / inside:,.0f} env steps/s "
        f"({1e3 * inside / steps:.3f} ms per env step, CPU time {1e3 * inside_cpu / steps:.3f} ms; "
        f"{cfg.num_envs_per_env_runner} envs); "
        f"episode_to_arrays median {statistics.median(convert_ms):.2f} ms per episode (T={t_len:g})"
    )

    learner = cfg.build_learner()
    rng = np.random.default_rng(0)
    bsz = int(cfg.train_batch_size)

    def batch() -> dict[str, np.ndarray]:
        return stack_episodes([arrays[i] for i in rng.choice(len(arrays), size=bsz, replace=len(arrays) < bsz)])

    # The learner's public switch between its packed unroll and the step-by-step reference.
    variants = {"packed": False}
    if args.compare_reference:
        variants["reference"] = True
    for _ in range(3):
        learner.update_from_arrays(batch())
    per_variant: dict[str, list[float]] = {v: [] for v in variants}
    cpu: dict[str, list[float]] = {v: [] for v in variants}
    for _ in range(args.updates):
        for name, reference in variants.items():  # interleaved: load drift hits both alike
            learner.reference_unroll = reference
            b = batch()
            t0, c0 = time.perf_counter(), time.thread_time()
            learner.update_from_arrays(b)
            per_variant[name].append(1e3 * (time.perf_counter() - t0))
            cpu[name].append(1e3 * (time.thread_time() - c0))
    learner.reference_unroll = False
    if args.compare_reference:
        ref = statistics.median(per_variant["reference"])
        print(
            f"{args.env} {args.method}: reference (step-by-step) update median {ref:.1f} ms "
            f"(CPU time {statistics.median(cpu['reference']):.1f} ms)"
        )
    times = per_variant["packed"]
    upd = statistics.median(times)
    k = int(cfg.num_updates_per_iteration)
    steps_per_iter = cfg.episodes_per_sample * t_len
    print(
        f"{args.env} {args.method}: update median {upd:.1f} ms (CPU time {statistics.median(cpu['packed']):.1f} ms; "
        f"min {min(times):.1f}, {args.updates} updates, "
        f"batch {bsz} episodes); {k} updates per {steps_per_iter:g} env steps -> learner-bound ceiling "
        f"{steps_per_iter / (k * upd / 1e3):,.0f} env steps/s"
    )
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        b = batch()
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            learner.update_from_arrays(b)
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=25))
    return 0


if __name__ == "__main__":
    sys.exit(main())
