#!/usr/bin/env bash
# Create/refresh the project's .venv (idempotent). Re-installs only when pyproject.toml changed.
# torch is pinned to 2.13.0 in pyproject.toml: an open range would pull a multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv with $($PY --version)"
  "$PY" -m venv .venv
fi
stamp=.venv/.rllib_ff-installed
want=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "[setup] installing the project and its test tools into .venv (first run: a few minutes)"
  .venv/bin/python -m pip install -q --upgrade pip 2>&1 | grep -v "is ignored" || true
  .venv/bin/python -m pip install -q -e ".[test]" 2>&1 | grep -v -e "is ignored" -e "^ *$" || true
  .venv/bin/python -c "import mpev2, ray, torch, pettingzoo" # fail loudly if the install did not work
  echo "$want" > "$stamp"
fi
