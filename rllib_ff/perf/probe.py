"""How fast the machine is and how much memory a process holds, for throughput benchmarks.

:func:`machine_probe` times the same fixed work on every call (the learner's packed-GRU unroll
on synthetic sequences of a Spread learner batch's shape): on a shared machine whose speed drifts,
it says how fast the machine was around a measurement (larger = slower). The RSS readers give a
process's peak resident memory (``ru_maxrss``, a process-lifetime peak); ``torch_threads`` and
``runner_peak_rss_mib`` take an (ignored) env runner argument so that they can be run on one
through ``foreach_env_runner``.
"""

from __future__ import annotations

import resource
import statistics
import time
from typing import Any

#: The machine probe's work: packed sequences (all ``PROBE_STEPS`` long), GRU input and hidden width
#: (a Spread in-domain learner batch: 32 episodes x ~2.6 agents, 100 steps, 32 -> 64), and passes timed.
PROBE_SEQUENCES, PROBE_STEPS, PROBE_INPUT, PROBE_HIDDEN = 83, 100, 32, 64
PROBE_RUNS = 5
#: Seconds waited after ``algo.stop()`` before the second probe: the env runner's process may still
#: be finishing its in-flight sample or exiting (seen: probes up to 2x slower right after the stop).
PROBE_SETTLE_S = 3.0


def mib_from_kib(kib: float) -> float:
    return kib / 1024.0


def machine_probe() -> float:
    """Median ms of :data:`PROBE_RUNS` forward + backward passes of the learner's packed GRU
    (``rllib_ff.modules.packed_gru``) on fixed synthetic inputs (seed 0, one torch thread, after one
    untimed pass): the same work every call, so its time tracks the machine's speed."""
    import torch

    from rllib_ff.modules.packed_gru import packed_gru
    from rllib_ff.qmix.torch.allocator import keep_freed_memory

    keep_freed_memory()  # as in the learner's process: freed blocks stay in the heap
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        gen = torch.Generator().manual_seed(0)
        with torch.random.fork_rng():
            torch.manual_seed(0)
            cell = torch.nn.GRUCell(PROBE_INPUT, PROBE_HIDDEN)
        sizes = [PROBE_SEQUENCES] * PROBE_STEPS
        x = torch.randn(sum(sizes), PROBE_INPUT, generator=gen, requires_grad=True)
        times = []
        for i in range(PROBE_RUNS + 1):
            t0 = time.perf_counter()
            packed_gru(x, sizes, cell).sum().backward()
            if i:
                times.append(1e3 * (time.perf_counter() - t0))
        return statistics.median(times)
    finally:
        torch.set_num_threads(threads)


def peak_rss_mib() -> float:
    """This process's peak RSS in MiB (``ru_maxrss`` is in KiB on Linux)."""
    return mib_from_kib(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def torch_threads(runner: Any = None) -> int:
    """``torch.get_num_threads()`` in the calling process (the driver's learner, or an env runner)."""
    import torch

    return torch.get_num_threads()


def runner_peak_rss_mib(runner: Any) -> float:
    import resource as _resource

    return _resource.getrusage(_resource.RUSAGE_SELF).ru_maxrss / 1024.0
