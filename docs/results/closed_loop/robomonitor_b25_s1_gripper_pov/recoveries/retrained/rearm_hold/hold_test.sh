#!/bin/bash
# The hold chosen on seed 5 (HOLD), tested on seeds 0, 3 and 4 against the runs there with
# --rearm_when_cleared alone (../rearm_when_cleared/: the hold-0 runs of the same code path).
set -e
HOLD=${HOLD:?the hold chosen on seed 5}
cd /work/main && source .venv/bin/activate
export OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 MUJOCO_GL=egl
E=/work/exp/pov; O=/work/exp/skills4; N=/work/exp/skills6; name=rm_pov_chain_v3; R=$E/$name
export JAX_COMPILATION_CACHE_DIR=$E/jax_cache_$name
loop=(python -m launch.closed_loop --bundle=$R.bundle --trials=40 --operating_point=$O/$name.acting_cal_pt/operating_point.json --films=0)
for seed in 0 3 4; do
  "${loop[@]}" --rows=rmjax --seed=$seed --rearm_when_cleared --rearm_hold_steps=$HOLD \
    --out=$N/$name.cl_seed${seed}_hold$HOLD > $N/$name.cl_seed${seed}_hold$HOLD.out 2>&1 &
done
wait
