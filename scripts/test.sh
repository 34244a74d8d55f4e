#!/usr/bin/env bash
# The project's test command: set up .venv, lint, run the whole pytest suite.
#   bash scripts/test.sh            everything (what .ci/run runs)
#   bash scripts/test.sh --fast     without the tests marked `long` (minutes each; see tests/conftest.py)
# Any other argument goes to pytest as it is (e.g. `--fast -x tests/test_benchmark.py`).
# pytest's exit code 5 (no tests collected) is a failure here, never a silent success.
set -uo pipefail
cd "$(dirname "$0")/.."
#: The marker expression of --fast: the suite less its minutes-long tests.
FAST_MARKERS="not long"
args=()
for arg in "$@"; do
  if [ "$arg" = "--fast" ]; then
    args=(-m "$FAST_MARKERS" ${args[@]+"${args[@]}"})
  else
    args+=("$arg")
  fi
done
bash scripts/setup_venv.sh || exit 1
export OMP_NUM_THREADS=1
.venv/bin/ruff check . || exit 1
# --durations: the slowest tests are named at the end of every run (the suite's time budget is ~15 min).
.venv/bin/python -m pytest --durations=20 ${args[@]+"${args[@]}"}
rc=$?
if [ "$rc" -eq 5 ]; then
  echo "test.sh: pytest collected no tests (exit 5): treating as failure" >&2
  exit 1
fi
exit "$rc"
