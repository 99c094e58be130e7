#!/bin/bash
# --rearm_when_cleared (chosen on seed 4: 18 against 20 false triggers, the same detections and
# completions) tested on seeds 0 and 3 against the default runs there; then the oracle and open
# loop rows on seed 4.
set -e
cd /work/main && source .venv/bin/activate
export OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 MUJOCO_GL=egl
E=/work/exp/pov; O=/work/exp/skills4; N=/work/exp/skills5; name=rm_pov_chain_v3; R=$E/$name
export JAX_COMPILATION_CACHE_DIR=$E/jax_cache_$name
loop=(python -m launch.closed_loop --bundle=$R.bundle --trials=40 --operating_point=$O/$name.acting_cal_pt/operating_point.json --films=0)
"${loop[@]}" --rows=rmjax --seed=0 --rearm_when_cleared --out=$N/$name.cl_seed0_acting_pt_cleared > $N/$name.cl_seed0_acting_pt_cleared.out 2>&1 &
"${loop[@]}" --rows=rmjax --seed=3 --rearm_when_cleared --out=$N/$name.cl_seed3_acting_pt_cleared > $N/$name.cl_seed3_acting_pt_cleared.out 2>&1
wait
"${loop[@]}" --rows=open_loop,oracle --seed=4 --out=$N/$name.cl_seed4_simulator_rows > $N/$name.cl_seed4_simulator_rows.out 2>&1
