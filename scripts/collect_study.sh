#!/usr/bin/env bash
# Copies the small files of the study's finished runs (report.json, predictions.csv,
# operating_point.json, config.json, metrics.jsonl, the detection curve; stage-1 metrics) into
# docs/results/study/, while the study runs or after; merges ROOT/commands.md into DEST's and
# rewrites DEST/table1.md over every run in DEST (runs collected in earlier sessions included),
# and writes DEST/detection_by_failure_type.md (data_pipelines/metaworld/breakdown.py) and
# DEST/phase_accuracy_by_part.md (launch.evaluate --diagnose --noplots) over them.
# Commit them yourself afterwards (git add docs/results/study && git commit -m ...).
#
# Usage: scripts/collect_study.sh [STUDY_ROOT] [DATA] [DEST]
#   defaults: /work/study_runs, /work/data/mw_paper, docs/results/study
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=${1:-/work/study_runs}
DATA=${2:-/work/data/mw_paper}
DEST=${3:-docs/results/study}
PY=${PY:-.venv/bin/python}
OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 "$PY" -m launch.sweep --sweep=configs/study.py --workdir="$ROOT" \
  --var=data="$DATA" --collect="$DEST"
shopt -s nullglob
runs=("$DEST"/*/predictions.csv)
if [ ${#runs[@]} -gt 0 ]; then
  OMP_NUM_THREADS=1 "$PY" -m data_pipelines.metaworld.breakdown "${runs[@]%/predictions.csv}" --preset paper \
    --out "$DEST/detection_by_failure_type.md" > /dev/null
  OMP_NUM_THREADS=1 "$PY" -m launch.evaluate --diagnose --noplots --out="$DEST" "${runs[@]%/predictions.csv}" \
    > /dev/null
fi
