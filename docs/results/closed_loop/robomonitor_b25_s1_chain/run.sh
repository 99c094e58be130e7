#!/bin/bash
# RoboMonitor b25 s1 (fusion dropout) trained on the benchmark's 25 episodes per task + the chain corpus's 50 per task,
# calibrated (held-out thresholds), exported, evaluated on test, then the closed loop seed 0.
set -e
cd /work/main && source .venv/bin/activate
export OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2
name=${1:-rm_chain}
R=/work/exp/chain/$name
export JAX_COMPILATION_CACHE_DIR=/work/exp/chain/jax_cache_$name
mkdir -p /work/exp/chain   # the workdir is kept: a killed run resumes
MIX="[{'dataset_dir': '/work/data/mw_paper/monitor/1.0.0'}, {'dataset_dir': '/work/data/mw_paper/chain/1.0.0', 'label_budget': '50'}]"
t0=$(date +%s)
python -m launch.monitor --config=configs/monitor.py:small --workdir=$R --config.init.pretrained_branch=/work/study_runs/stage1_full/export \
  --config.loss.pointwise=False --config.data.dataset_dir= "--config.data.mixture=$MIX" --config.data.cameras=corner4,behindGripper \
  --config.data.label_budget=25 --config.seed=1 --config.model.fusion_dropout=0.5 "${@:2}" > $R.train.out 2>&1
echo "TRAIN_WALL $(( $(date +%s) - t0 ))"
python -m launch.calibrate --checkpoint=$R --conformal_data=/work/data/mw_paper/calibration/1.0.0 > $R.calibrate.out 2>&1
echo "CAL_WALL $(( $(date +%s) - t0 ))"
python -m launch.export --checkpoint=$R --out=$R.bundle > $R.export.out 2>&1
python -m launch.evaluate --checkpoint=$R --data=/work/data/mw_paper/test/1.0.0 --out=$R/eval --method=robomonitor --budget=25 --seed=1 > $R.evaluate.out 2>&1
echo "EVAL_WALL $(( $(date +%s) - t0 ))"
MUJOCO_GL=egl python -m launch.closed_loop --bundle=$R.bundle --operating_point=$R/operating_point.json --rows=rmjax --trials=40 --films=1 --out=$R.cl_seed0 > $R.cl_seed0.out 2>&1
echo "CL_WALL $(( $(date +%s) - t0 ))"
