"""Table of the FlickerFusion evidence run written by ``scripts/ff_evidence.sh``.

    python scripts/ff_evidence_table.py runs/ff_evidence

Reads ``<out>/<env>/<method>/seed<k>/eval.json`` (``scripts/evaluate.py`` output) and prints, per
env, method and domain, the mean +- std over training seeds of each seed's mean greedy team return
(15 episodes each), plus the per-seed means, as markdown. Also writes ``<out>/table.md``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from rllib_ff.experiment import atomic_write_text

DOMAINS = ("in_domain", "ood1", "ood2")


def build_table(out: Path) -> str:
    lines = []
    for env_dir in sorted(p for p in out.iterdir() if p.is_dir()):
        lines += [
            f"### {env_dir.name}",
            "",
            "| method | seeds | " + " | ".join(DOMAINS) + " |",
            "|---|---|---|---|---|",
        ]
        for method_dir in sorted(p for p in env_dir.iterdir() if p.is_dir()):
            per_seed = {d: [] for d in DOMAINS}
            files = sorted(method_dir.glob("seed*/eval.json"))
            for f in files:
                res = json.loads(f.read_text())["results"]
                for d in DOMAINS:
                    per_seed[d].append(res[d]["team_return_mean"])
            cells = []
            for d in DOMAINS:
                v = np.asarray(per_seed[d])
                seeds = ", ".join(f"{x:.1f}" for x in v)
                cells.append(f"{v.mean():.1f} +- {v.std():.1f} ({seeds})" if v.size else "-")
            lines.append(f"| {method_dir.name} | {len(files)} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    out = Path(args[0] if args else "runs/ff_evidence")
    table = build_table(out)
    print(table)
    atomic_write_text(out / "table.md", table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
