#!/bin/bash
# The alarm's re-arm after a recovery, chosen on seed 4 (fresh: seeds 1 and 2 chose the points, 0 and 3 test them)
# the acting-trial points with the graph's re-arm (8 steps) and with --rearm_when_cleared.
set -e
cd /work/main && source .venv/bin/activate
export OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 MUJOCO_GL=egl
E=/work/exp/pov; O=/work/exp/skills4; N=/work/exp/skills5; name=rm_pov_chain_v3; R=$E/$name
export JAX_COMPILATION_CACHE_DIR=$E/jax_cache_$name
loop=(python -m launch.closed_loop --bundle=$R.bundle --trials=40 --operating_point=$O/$name.acting_cal_pt/operating_point.json --rows=rmjax --films=0)
"${loop[@]}" --seed=4 --out=$N/$name.cl_seed4_acting_pt > $N/$name.cl_seed4_acting_pt.out 2>&1 &
"${loop[@]}" --seed=4 --rearm_when_cleared --out=$N/$name.cl_seed4_acting_pt_cleared > $N/$name.cl_seed4_acting_pt_cleared.out 2>&1
wait
