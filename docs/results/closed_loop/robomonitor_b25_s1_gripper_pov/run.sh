#!/bin/bash
# The wrist camera (gripperPOV) shown to the monitor: the benchmark rendered with CAMERAS, both
# stage-1 runs on it, then RoboMonitor b25 s1 (fusion dropout) trained, calibrated on the
# held-out nominal runs, exported, evaluated on test and run in the closed loop (seed 0).
#   run.sh stage1                 # stage1_generic_$TAG + stage1_full_$TAG
#   run.sh NAME                   # the benchmark's 25 episodes per task (the adopted recipe)
#   run.sh NAME chain             # + the chain corpus's 50 per task (its rows: as DATA/chain was built)
#   run.sh NAME shadow [BUDGET]   # NAME's bundle: one alarm point chosen on 160 shadow trials of seed 1
#                                 # (alarms not acted on) for BUDGET false alarms per nominal piece
#                                 # (default 0.1), tested on seed 0
#   run.sh NAME per_task [BUDGET] # the same with one point per task
#   run.sh NAME acting            # the per-task point (0.1) played on seed 2 with its alarms acted on,
#                                 # the per-task points chosen again on the shadow + those trials, tested on seed 0
# TAG=pov: CAMERAS=corner4,gripperPOV (default); TAG=pov3: CAMERAS=corner4,behindGripper,gripperPOV;
# SEED: the SFT seed (default 1); HELD_OUT_LOOP=0: NAME's training ends at its test report (no seed-0
# loop at the held-out point).
# Every step resumes (the workdirs are kept); OUT holds the runs, DATA the corpora (built with
# `generate --preset paper --cameras $CAMERAS --corpora pretrain,monitor,test,calibration,chain
# --chain_rows open_loop,oracle_hold --workers 2 --out $DATA`).
set -e
cd /work/main && source .venv/bin/activate
export OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 MUJOCO_GL=egl
TAG=${TAG:-pov}; CAMERAS=${CAMERAS:-corner4,gripperPOV}; NUM_CAMERAS=$(echo $CAMERAS | tr , '\n' | wc -l)
SEED=${SEED:-1}; DATA=${DATA:-/work/data/mw_$TAG}; OUT=${OUT:-/work/exp/$TAG}; S1=${S1:-/work/study_runs}
t0=$(date +%s)
if [ "$1" = stage1 ]; then
  python -m launch.pretrain --config=configs/pretrain.py:small,objectives=mask --workdir=$S1/stage1_generic_$TAG \
    --config.data.dataset_dir=$DATA/pretrain/1.0.0 --config.data.cameras=$CAMERAS --config.model.state_dim=4 \
    --config.model.num_cameras=$NUM_CAMERAS > $OUT/stage1_generic.out 2>&1
  echo "GENERIC_WALL $(( $(date +%s) - t0 ))"
  python -m launch.pretrain --config=configs/pretrain.py:small,objectives=future+inv+mask --workdir=$S1/stage1_full_$TAG \
    --config.data.dataset_dir=$DATA/pretrain/1.0.0 --config.data.cameras=$CAMERAS --config.model.state_dim=4 \
    --config.model.num_cameras=$NUM_CAMERAS \
    --config.init.vision_tower=$S1/stage1_generic_$TAG/export > $OUT/stage1_full.out 2>&1
  echo "FULL_WALL $(( $(date +%s) - t0 ))"
  exit 0
fi
name=$1; R=$OUT/$name
export JAX_COMPILATION_CACHE_DIR=$OUT/jax_cache_$name
loop=(python -m launch.closed_loop --bundle=$R.bundle --trials=40)
play_seed0() {  # play_seed0 OPERATING_POINT OUT: the rmjax row on seed 0 at that point, filmed from the wrist
  "${loop[@]}" --operating_point=$1 --rows=rmjax --films=1 --film_camera=gripperPOV --out=$2 > $2.out 2>&1
  echo "CL_WALL $(( $(date +%s) - t0 ))"
}
if [ "$2" = shadow ] || [ "$2" = per_task ] || [ "$2" = acting ]; then
  # the shadow trials are played once ($R.shadow_cal); every other choice re-reads them
  [ -f $R.shadow_cal/operating_point.json ] || "${loop[@]}" --calibrate --seed=1 --films=0 --out=$R.shadow_cal > $R.shadow_cal.out 2>&1
  echo "SHADOW_WALL $(( $(date +%s) - t0 ))"
fi
if [ "$2" = shadow ] || [ "$2" = per_task ]; then
  budget=${3:-0.1}; suffix=; per_task=
  if [ "$2" = per_task ]; then suffix=_pt; per_task=--per_task; fi
  if [ "$budget" != 0.1 ]; then suffix=${suffix}_${budget//./}; fi
  if [ -n "$suffix" ]; then  # another choice from the same trials (the pooled 0.1 point is $R.shadow_cal's own)
    mkdir -p $R.shadow_cal$suffix && cp -n $R.shadow_cal/trials.jsonl $R.shadow_cal$suffix/
    "${loop[@]}" --calibrate $per_task --seed=1 --films=0 --target_false_alarms=$budget --out=$R.shadow_cal$suffix \
      > $R.shadow_cal$suffix.out 2>&1
  fi
  play_seed0 $R.shadow_cal$suffix/operating_point.json $R.cl_seed0_shadow$suffix
  exit 0
fi
if [ "$2" = acting ]; then
  [ -f $R.shadow_cal_pt/operating_point.json ] || { echo "run.sh $name per_task first" >&2; exit 1; }
  "${loop[@]}" --operating_point=$R.shadow_cal_pt/operating_point.json --rows=rmjax --films=0 --seed=2 \
    --out=$R.cl_seed2_shadow_pt > $R.cl_seed2_shadow_pt.out 2>&1
  mkdir -p $R.acting_cal_pt && cp -n $R.shadow_cal/trials.jsonl $R.acting_cal_pt/
  "${loop[@]}" --calibrate --per_task --seed=1 --films=0 --acting_trials=$R.cl_seed2_shadow_pt --out=$R.acting_cal_pt \
    > $R.acting_cal_pt.out 2>&1
  play_seed0 $R.acting_cal_pt/operating_point.json $R.cl_seed0_acting_pt
  exit 0
fi
if [ "$2" = chain ]; then
  data=(--config.data.dataset_dir= "--config.data.mixture=[{'dataset_dir': '$DATA/monitor/1.0.0'}, {'dataset_dir': '$DATA/chain/1.0.0', 'label_budget': '50'}]")
else
  data=(--config.data.dataset_dir=$DATA/monitor/1.0.0)
fi
python -m launch.monitor --config=configs/monitor.py:small --workdir=$R --config.init.pretrained_branch=$S1/stage1_full_$TAG/export \
  --config.loss.pointwise=False "${data[@]}" --config.data.cameras=$CAMERAS \
  --config.data.label_budget=25 --config.seed=$SEED --config.model.fusion_dropout=0.5 > $R.train.out 2>&1
echo "TRAIN_WALL $(( $(date +%s) - t0 ))"
python -m launch.calibrate --checkpoint=$R --conformal_data=$DATA/calibration/1.0.0 > $R.calibrate.out 2>&1
echo "CAL_WALL $(( $(date +%s) - t0 ))"
python -m launch.export --checkpoint=$R --out=$R.bundle > $R.export.out 2>&1
python -m launch.evaluate --checkpoint=$R --data=$DATA/test/1.0.0 --out=$R/eval --method=robomonitor --budget=25 --seed=$SEED > $R.evaluate.out 2>&1
echo "EVAL_WALL $(( $(date +%s) - t0 ))"
[ "${HELD_OUT_LOOP:-1}" = 0 ] || play_seed0 $R/operating_point.json $R.cl_seed0
