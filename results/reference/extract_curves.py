"""Test-return curves of one run of the authors' code (pymarl's sacred ``info.json``) as CSV.

    python results/reference/extract_curves.py <run>/results/sacred/<alg>/<id>/info.json --out curve.csv

pymarl logs, at every test (``test_interval`` env steps), ``test_return_mean_<d>`` with its env
steps in ``test_return_mean_<d>_T`` for the domains ``d`` = 0 (in-domain), 1 (OOD1), 2 (OOD2) of
the MPEv2 configs, each the mean over its test episodes (``test_nepisode`` rounded to a multiple
of its parallel envs: 32 on Tag). Writes ``env_steps,in_domain,ood1,ood2`` rows, one per test.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys

DOMAINS = ("in_domain", "ood1", "ood2")


def curves(info: dict) -> list[list[float]]:
    """``[[env_steps, in_domain, ood1, ood2], ...]`` of a pymarl ``info.json`` dict."""
    series = []
    for d in range(len(DOMAINS)):
        steps = info[f"test_return_mean_{d}_T"]
        values = [v["value"] if isinstance(v, dict) else v for v in info[f"test_return_mean_{d}"]]
        series.append(dict(zip(steps, values)))
    common = sorted(set(series[0]).intersection(*series[1:]))
    return [[t, *(float(s[t]) for s in series)] for t in common]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("info", help="the run's results/sacred/<alg>/<id>/info.json")
    p.add_argument("--out", required=True, help="CSV to write (atomically)")
    args = p.parse_args(argv)
    with open(args.info) as f:
        rows = curves(json.load(f))
    tmp = f"{args.out}.tmp"
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["env_steps", *DOMAINS])
        w.writerows(rows)
    os.replace(tmp, args.out)
    print(f"{len(rows)} tests, last at {rows[-1][0] if rows else '-'} env steps -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
