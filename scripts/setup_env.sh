#!/usr/bin/env bash
# Creates ./.venv (if missing) and installs rmjax into it.
#   scripts/setup_env.sh          CPU: rmjax[dev] (tests, CPU torch, Meta-World); used by test.sh,
#                                 demo.sh and .ci/run
#   scripts/setup_env.sh --gpu    NVIDIA GPU hosts: rmjax[cuda12] (jax 0.10.2 + CUDA 12 wheels)
#   scripts/setup_env.sh --tpu    Cloud TPU VMs (run it on every worker): rmjax[tpu] (jax 0.10.2 + libtpu)
# Idempotent: a second run only re-checks the install (per mode; pyproject.toml changes reinstall).
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
mode=cpu
case "${1:-}" in
  "") ;;
  --gpu) mode=gpu ;;
  --tpu) mode=tpu ;;
  *) echo "usage: $0 [--gpu | --tpu]" >&2; exit 2 ;;
esac
declare -A extra=([cpu]=dev [gpu]=cuda12 [tpu]=tpu)
declare -A platform=([cpu]=cpu [gpu]=gpu [tpu]=tpu)
if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv with $($PYTHON --version)"
  "$PYTHON" -m venv .venv
fi
stamp=.venv/.rmjax-installed
[ "$mode" = cpu ] || stamp=$stamp-$mode
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  echo "[setup] installing rmjax[${extra[$mode]}] ($mode)"
  .venv/bin/python -m pip install --quiet --upgrade pip
  OMP_NUM_THREADS=1 .venv/bin/python -m pip install --quiet -e ".[${extra[$mode]}]"
  .venv/bin/python -m pip check
  if [ "$mode" = cpu ]; then
    # Refuse a CUDA torch: the tests and benchmarks assume the CPU build.
    .venv/bin/python - <<'PY'
import torch
assert "+cpu" in torch.__version__ or not torch.version.cuda, f"CUDA torch installed: {torch.__version__}"
PY
  fi
  touch "$stamp"
fi
if [ "$mode" != cpu ]; then
  # Installed is not the same as usable: say which devices JAX sees here.
  .venv/bin/python - "${platform[$mode]}" <<'PY'
import sys
import jax
devices = jax.devices()
print(f"[setup] jax {jax.__version__}: {len(devices)} {devices[0].platform} device(s): {devices[0].device_kind}")
if devices[0].platform != sys.argv[1]:
    print(f"[setup] WARNING: no {sys.argv[1]} device visible on this host (driver, or not an accelerator VM?)")
PY
fi
