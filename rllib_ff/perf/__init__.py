"""Measuring training throughput: one method's end-to-end and sampling-only rates, its learner's
update times, where each iteration's time goes and the memory held (:mod:`rllib_ff.perf.measure`),
read from the algorithm's own lifetime totals (:mod:`rllib_ff.perf.totals`), with a probe of the
machine's speed and peak-RSS readers (:mod:`rllib_ff.perf.probe`). ``scripts/bench_train.py``
runs and prints it; benchmarks, never unit tests, hold the speed targets.
"""

from rllib_ff.perf.measure import OWN_COMPOSITIONS, Result, bench_method, training_config
from rllib_ff.perf.probe import machine_probe, peak_rss_mib

__all__ = ["OWN_COMPOSITIONS", "Result", "bench_method", "machine_probe", "peak_rss_mib", "training_config"]
