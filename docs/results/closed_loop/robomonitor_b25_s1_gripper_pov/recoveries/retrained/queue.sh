#!/bin/bash
# skills v3 in the training data too: the benchmark (and its chain corpus, whose oracle_hold rows
# recover with the new re-grasp and press approach) built again, both stage-1 runs, the seed-1
# monitor retrained on it (run.sh's chain recipe), its per-task points chosen on fresh seed-1
# shadow trials, tested on seeds 0 and 2 (then acting.sh; check.sh: the recipe without the chain
# corpus on the rebuild).
set -e
cd /work/main && source .venv/bin/activate
export OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 MUJOCO_GL=egl
D=/work/data/mw_pov; E=/work/exp/pov; S1=/work/study_runs; O=/work/exp/skills4
RUN=docs/results/closed_loop/robomonitor_b25_s1_gripper_pov/run.sh
t0=$(date +%s)
[ -f $D/chain/1.0.0/dataset_info.json ] || python -m data_pipelines.metaworld.generate --preset paper --cameras corner4,gripperPOV \
  --corpora pretrain,monitor,test,calibration,chain --chain_rows open_loop,oracle_hold --workers 2 --out $D > $O/generate.out 2>&1
echo "DATA_WALL $(( $(date +%s) - t0 ))"
[ -d $S1/stage1_full_pov/export ] || bash $RUN stage1
echo "STAGE1_WALL $(( $(date +%s) - t0 ))"
name=rm_pov_chain_v3; R=$E/$name
export JAX_COMPILATION_CACHE_DIR=$E/jax_cache_$name
if [ ! -d $R.bundle ]; then
  python -m launch.monitor --config=configs/monitor.py:small --workdir=$R --config.init.pretrained_branch=$S1/stage1_full_pov/export \
    --config.loss.pointwise=False --config.data.dataset_dir= \
    "--config.data.mixture=[{'dataset_dir': '$D/monitor/1.0.0'}, {'dataset_dir': '$D/chain/1.0.0', 'label_budget': '50'}]" \
    --config.data.cameras=corner4,gripperPOV --config.data.label_budget=25 --config.seed=1 --config.model.fusion_dropout=0.5 > $R.train.out 2>&1
  echo "TRAIN_WALL $(( $(date +%s) - t0 ))"
  python -m launch.calibrate --checkpoint=$R --conformal_data=$D/calibration/1.0.0 > $R.calibrate.out 2>&1
  python -m launch.export --checkpoint=$R --out=$R.bundle > $R.export.out 2>&1
fi
[ -f $R/eval/report.json ] || python -m launch.evaluate --checkpoint=$R --data=$D/test/1.0.0 --out=$R/eval --method=robomonitor --budget=25 --seed=1 > $R.evaluate.out 2>&1
echo "EVAL_WALL $(( $(date +%s) - t0 ))"
loop=(python -m launch.closed_loop --bundle=$R.bundle --trials=40)
"${loop[@]}" --calibrate --per_task --seed=1 --films=0 --out=$O/$name.shadow_cal_pt > $O/$name.shadow_cal_pt.out 2>&1
echo "SHADOW_WALL $(( $(date +%s) - t0 ))"
"${loop[@]}" --operating_point=$O/$name.shadow_cal_pt/operating_point.json --rows=rmjax --films=1 --film_camera=gripperPOV \
  --out=$O/$name.cl_seed0_pt > $O/$name.cl_seed0_pt.out 2>&1
echo "CL_WALL $(( $(date +%s) - t0 ))"
"${loop[@]}" --operating_point=$O/$name.shadow_cal_pt/operating_point.json --rows=rmjax --films=0 --seed=2 \
  --out=$O/$name.cl_seed2_pt > $O/$name.cl_seed2_pt.out 2>&1
echo "CL2_WALL $(( $(date +%s) - t0 ))"
