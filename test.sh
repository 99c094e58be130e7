#!/usr/bin/env bash
# Runs the rmjax test suite on a fresh machine: sets up ./.venv, then pytest.
# Extra arguments go to pytest (e.g. ./test.sh tests/test_metrics.py -x). The files are spread
# over one pytest-xdist worker per core (RMJAX_TEST_WORKERS=0: one process, in order); a file
# stays on one worker, so its module fixtures (tiny bundles, generated data sets) are built once.
set -euo pipefail
cd "$(dirname "$0")"
bash scripts/setup_env.sh
export OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 MUJOCO_GL=egl
# Tests touch only 127.0.0.1: the accelerator-extras resolution (it asks the package registry)
# is a separate CI step (.ci/run); RMJAX_NO_REGISTRY=0 ./test.sh tests/test_accelerator_extras.py runs it by hand.
export RMJAX_NO_REGISTRY=${RMJAX_NO_REGISTRY:-1}
set +e
workers=${RMJAX_TEST_WORKERS:-auto}
if [ "$workers" = 0 ]; then
  .venv/bin/python -m pytest -q "$@"
else
  .venv/bin/python -m pytest -q -n "$workers" --dist loadfile "$@"
fi
status=$?
set -e
if [ "$status" -eq 5 ]; then
  echo "test.sh: pytest collected no tests - treating as a failure" >&2
  exit 1
fi
exit "$status"
