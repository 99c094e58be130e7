#!/usr/bin/env bash
# Runs the rmjax test suite on a fresh machine: sets up ./.venv, then pytest.
# Extra arguments go to pytest (e.g. ./test.sh tests/test_metrics.py -x).
set -euo pipefail
cd "$(dirname "$0")"
bash scripts/setup_env.sh
export OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 MUJOCO_GL=egl
set +e
.venv/bin/python -m pytest -q "$@"
status=$?
set -e
if [ "$status" -eq 5 ]; then
  echo "test.sh: pytest collected no tests - treating as a failure" >&2
  exit 1
fi
exit "$status"
