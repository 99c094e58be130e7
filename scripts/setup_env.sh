#!/usr/bin/env bash
# Creates ./.venv (if missing) and installs rmjax with its test extras, CPU-only.
# Idempotent: a second run only re-checks the install. Used by test.sh, demo.sh and .ci/run.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv with $($PYTHON --version)"
  "$PYTHON" -m venv .venv
fi
stamp=.venv/.rmjax-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  echo "[setup] installing rmjax[dev] (CPU torch==2.13.0 from the local wheel; ~2 min)"
  .venv/bin/python -m pip install --quiet --upgrade pip
  OMP_NUM_THREADS=1 .venv/bin/python -m pip install --quiet -e ".[dev]"
  .venv/bin/python -m pip check
  # Refuse a CUDA torch: the tests and benchmarks assume the CPU build.
  .venv/bin/python - <<'PY'
import torch
assert "+cpu" in torch.__version__ or not torch.version.cuda, f"CUDA torch installed: {torch.__version__}"
PY
  touch "$stamp"
fi
