#!/bin/bash
# The second SFT seed's bundle at its acting points, all with --rearm_when_cleared.
# STEP=test: the hold chosen with the seed-1 bundle (32) on seed 0, against its run there with
# --rearm_when_cleared alone (../sft_seed0/seed0_acting_per_task_points_cleared/).
# STEP=choose: the hold chosen for this bundle itself on seed 5, by hold.sh's rule, among 0, 16, 32.
set -e
cd /work/main && source .venv/bin/activate
export OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 MUJOCO_GL=egl
E=/work/exp/pov; N=/work/exp/skills6; name=rm_pov_chain_v3_s0; R=$E/$name
export JAX_COMPILATION_CACHE_DIR=$E/jax_cache_$name
loop=(python -m launch.closed_loop --bundle=$R.bundle --trials=40 --operating_point=$E/$name.acting_cal_pt/operating_point.json
      --films=0 --rows=rmjax --rearm_when_cleared)
case ${STEP:?test or choose} in
  test) "${loop[@]}" --seed=0 --rearm_hold_steps=32 --out=$N/$name.cl_seed0_hold32 > $N/$name.cl_seed0_hold32.out 2>&1 ;;
  choose)
    for hold in 0 16 32; do
      "${loop[@]}" --seed=5 --rearm_hold_steps=$hold --out=$N/$name.cl_seed5_hold$hold > $N/$name.cl_seed5_hold$hold.out 2>&1 &
    done
    wait ;;
esac
