#!/bin/bash
# The hold without --rearm_when_cleared: the graph's re-arm (8 steps) falls inside the hold, so
# the alarm re-arms when the hold ends, whether or not it has cleared (a failure still alarmed
# then is one the recovery did not remove). Both SFT seeds' bundles on seed 5, hold 32, to be
# chosen by hold.sh's rule against their holds with --rearm_when_cleared there.
set -e
cd /work/main && source .venv/bin/activate
export OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 MUJOCO_GL=egl
E=/work/exp/pov; O=/work/exp/skills4; N=/work/exp/skills6
for name in rm_pov_chain_v3 rm_pov_chain_v3_s0; do
  point=$O/$name.acting_cal_pt/operating_point.json; [ -f $point ] || point=$E/$name.acting_cal_pt/operating_point.json
  JAX_COMPILATION_CACHE_DIR=$E/jax_cache_$name python -m launch.closed_loop --bundle=$E/$name.bundle --trials=40 \
    --operating_point=$point --films=0 --rows=rmjax --seed=5 --rearm_hold_steps=32 \
    --out=$N/$name.cl_seed5_hold32_rearmed > $N/$name.cl_seed5_hold32_rearmed.out 2>&1 &
done
wait
