#!/usr/bin/env bash
# The project's test command: set up .venv, lint, run the whole pytest suite.
# pytest's exit code 5 (no tests collected) is a failure here, never a silent success.
set -uo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_venv.sh || exit 1
export OMP_NUM_THREADS=1
.venv/bin/ruff check . || exit 1
.venv/bin/python -m pytest "$@"
rc=$?
if [ "$rc" -eq 5 ]; then
  echo "test.sh: pytest collected no tests (exit 5): treating as failure" >&2
  exit 1
fi
exit "$rc"
