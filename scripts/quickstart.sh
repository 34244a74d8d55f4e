#!/usr/bin/env bash
# The main job: set up .venv, train a short in-domain run on MPEv2 Spread, evaluate it zero-shot
# on OOD1 and OOD2, print the table and write a GIF of the trained team. Minutes on 2 CPUs.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_venv.sh
export OMP_NUM_THREADS=1
exec .venv/bin/python scripts/quickstart.py "$@"
