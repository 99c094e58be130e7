#!/bin/bash
# The retrained bundle's points chosen with its seed-2 acting trials, tested on a fresh seed (3),
# every row, so the oracle's and open loop's completion on the same trials are known.
set -e
cd /work/main && source .venv/bin/activate
export OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 MUJOCO_GL=egl
E=/work/exp/pov; O=/work/exp/skills4; N=/work/exp/skills5; name=rm_pov_chain_v3; R=$E/$name
export JAX_COMPILATION_CACHE_DIR=$E/jax_cache_$name
t0=$(date +%s)
python -m launch.closed_loop --bundle=$R.bundle --trials=40 --seed=3 --operating_point=$O/$name.acting_cal_pt/operating_point.json \
  --rows=open_loop,rmjax,oracle --films=1 --film_camera=gripperPOV --out=$N/$name.cl_seed3_acting_pt > $N/$name.cl_seed3_acting_pt.out 2>&1
echo "CL_SEED3_WALL $(( $(date +%s) - t0 ))"
