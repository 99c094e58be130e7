#!/bin/bash
# After the seed-2 loop (alarms acted on): the per-task points chosen again on the shadow trials
# + those acting trials (run.sh's `acting` step), tested on seed 0.
set -e
cd /work/main && source .venv/bin/activate
export OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 MUJOCO_GL=egl
E=/work/exp/pov; O=/work/exp/skills4; name=rm_pov_chain_v3; R=$E/$name
export JAX_COMPILATION_CACHE_DIR=$E/jax_cache_$name
while pgrep -f "out=$O/$name.cl_seed2_pt" > /dev/null; do sleep 10; done
t0=$(date +%s)
loop=(python -m launch.closed_loop --bundle=$R.bundle --trials=40)
mkdir -p $O/$name.acting_cal_pt && cp -n $O/$name.shadow_cal_pt/trials.jsonl $O/$name.acting_cal_pt/
"${loop[@]}" --calibrate --per_task --seed=1 --films=0 --acting_trials=$O/$name.cl_seed2_pt --out=$O/$name.acting_cal_pt \
  > $O/$name.acting_cal_pt.out 2>&1
echo "ACTING_CAL_WALL $(( $(date +%s) - t0 ))"
"${loop[@]}" --operating_point=$O/$name.acting_cal_pt/operating_point.json --rows=rmjax --films=0 \
  --out=$O/$name.cl_seed0_acting_pt > $O/$name.cl_seed0_acting_pt.out 2>&1
echo "CL_ACTING_WALL $(( $(date +%s) - t0 ))"
