#!/usr/bin/env bash
# rmjax end to end on a fresh CPU machine (target: under 20 minutes on 2 cores):
#   1. set up ./.venv (scripts/setup_env.sh)
#   2. generate the demo-sized labelled Meta-World benchmark (pre-training, monitor and test sets)
#   3. stage 1: predictive pre-training of the tiny model
#   4. stage 2: Temporal SFT of the tiny monitor from the stage-1 export
#   5. evaluate on the held-out test set: metrics table, report.json, one timeline PNG per episode
#
# Usage: ./demo.sh            (outputs in runs/demo; DEMO_DIR=... to choose another place)
#        DEMO_FRESH=1 ./demo.sh   (delete DEMO_DIR first and redo every stage)
# Re-running skips every stage that already finished (a stage writes DEMO_DIR/.done_<stage>
# when it succeeds); an interrupted stage is redone (pre-training and SFT resume from their
# checkpoints).
set -euo pipefail
cd "$(dirname "$0")"
DEMO_DIR=${DEMO_DIR:-runs/demo}
export OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 MUJOCO_GL=egl TOKENIZERS_PARALLELISM=false
# JAX's persistent compilation cache: a re-run (or a resumed stage) does not compile again.
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$DEMO_DIR/jax_cache}

if [ "${DEMO_FRESH:-0}" = "1" ]; then
  echo "[demo] DEMO_FRESH=1: removing $DEMO_DIR"
  rm -rf "$DEMO_DIR"
fi
mkdir -p "$DEMO_DIR"
demo_start=$SECONDS

# stage NAME COMMAND...: runs COMMAND unless DEMO_DIR/.done_NAME exists; prints its duration.
stage() {
  local name=$1
  shift
  if [ -f "$DEMO_DIR/.done_$name" ]; then
    echo "[demo] $name: done before ($DEMO_DIR/.done_$name), skipped"
    return
  fi
  echo "[demo] $name: $*"
  local start=$SECONDS
  "$@"
  echo "$((SECONDS - start)) s" > "$DEMO_DIR/.done_$name"
  echo "[demo] $name: finished in $((SECONDS - start)) s"
}

echo "[demo] setup: bash scripts/setup_env.sh"
bash scripts/setup_env.sh   # idempotent: only re-checks an existing .venv
PY=.venv/bin/python

DATA=$DEMO_DIR/data
# Two of the generator's cameras; the tiny configs take two (a list field is set whole).
CAM0=corner4 CAM1=behindGripper
CAMERAS=("--config.data.cameras=$CAM0,$CAM1")
stage data "$PY" -m data_pipelines.metaworld.generate --preset demo --out "$DATA" --cameras "$CAM0,$CAM1"

# Stage 1 on the unlabelled corpus (held-out loss on its validation split).
# Meta-World's robot state is 4-D (hand xyz + gripper opening).
# Step counts: the tiny configs' defaults are sized for tests; the demo trains 1500 + 3000 steps
# (measured on 2 idle cores: 195 + 438 s, 769 s for the whole demo, 951 s before validation
# encoded each distinct frame once; 489 + 932 s with the study
# training beside them; SFT validates every 250 steps, as every 50 it took 2264 s; its test
# figures are in README.md).
stage pretrain "$PY" -m launch.pretrain --config=configs/pretrain.py:tiny,total_steps=1500 \
  --workdir="$DEMO_DIR/pretrain" --config.data.dataset_dir="$DATA/pretrain/1.0.0" "${CAMERAS[@]}" \
  --config.model.state_dim=4

# Stage 2: RoboMonitor = the stage-1 export + Temporal SFT on the labelled monitor set.
stage monitor "$PY" -m launch.monitor --config=configs/monitor.py:tiny,total_steps=3000 \
  --config.eval_every=250 --workdir="$DEMO_DIR/monitor" --config.data.dataset_dir="$DATA/monitor/1.0.0" "${CAMERAS[@]}" \
  --config.init.pretrained_branch="$DEMO_DIR/pretrain/export"

# The alarm a robot acts on: threshold + k-of-n debounce (+ the phase-progress alarm where it
# helps) chosen on the validation split for a false-alarm budget (RUN/operating_point.json; the
# evaluation reports failure detection there).
stage calibrate "$PY" -m launch.calibrate --checkpoint="$DEMO_DIR/monitor"
echo "[demo] operating point ($DEMO_DIR/monitor/operating_point.json):"
"$PY" - "$DEMO_DIR/monitor" <<'PY'
import sys
from rmjax import runs
from rmjax.evaluation import calibration
print(calibration.summary(runs.read_operating_point(sys.argv[1])))
PY
echo

stage evaluate "$PY" -m launch.evaluate --checkpoint="$DEMO_DIR/monitor" --data="$DATA/test/1.0.0" \
  --out="$DEMO_DIR/eval"

echo
echo "[demo] Table I layout for this run ($DEMO_DIR/table1.md):"
"$PY" -m launch.evaluate --table --out="$DEMO_DIR" "$DEMO_DIR/eval" 2>/dev/null
echo "[demo] every metric on the held-out test set ($DEMO_DIR/eval/report.json):"
"$PY" - "$DEMO_DIR/eval" <<'PY'
import sys
from rmjax.evaluation import report
print(report.summary_markdown(report.load_report(sys.argv[1])))
PY
echo "[demo] timelines (one PNG per test episode):"
ls -1 "$DEMO_DIR"/eval/timelines/*.png
echo "[demo] stage times: $(for s in data pretrain monitor calibrate evaluate; do printf '%s=%s ' "$s" "$(cat "$DEMO_DIR/.done_$s")"; done)"
echo "[demo] total $((SECONDS - demo_start)) s this run"
