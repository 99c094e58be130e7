#!/bin/bash
# The wrist build without the chain corpus (rm_pov, SFT seed 1) on the rebuilt data and stage 1:
# its test report against the committed offline/test_report_wrist.json (is the rebuild the same?)
set -e
cd /work/main && source .venv/bin/activate
export OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 MUJOCO_GL=egl
D=/work/data/mw_pov; E=/work/exp/pov; S1=/work/study_runs; R=$E/rm_pov
export JAX_COMPILATION_CACHE_DIR=$E/jax_cache_rm_pov
t0=$(date +%s)
python -m launch.monitor --config=configs/monitor.py:small --workdir=$R --config.init.pretrained_branch=$S1/stage1_full_pov/export \
  --config.loss.pointwise=False --config.data.dataset_dir=$D/monitor/1.0.0 --config.data.cameras=corner4,gripperPOV \
  --config.data.label_budget=25 --config.seed=1 --config.model.fusion_dropout=0.5 > $R.train.out 2>&1
echo "TRAIN_WALL $(( $(date +%s) - t0 ))"
python -m launch.calibrate --checkpoint=$R --conformal_data=$D/calibration/1.0.0 > $R.calibrate.out 2>&1
python -m launch.evaluate --checkpoint=$R --data=$D/test/1.0.0 --out=$R/eval --method=robomonitor --budget=25 --seed=1 > $R.evaluate.out 2>&1
echo "CHECK_WALL $(( $(date +%s) - t0 ))"
