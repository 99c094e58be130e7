#!/bin/bash
# The refractory period after a recovery (--rearm_hold_steps), chosen on seed 5 (fresh: seeds 1
# and 2 chose the points, 4 chose --rearm_when_cleared, 0 / 3 / 4 test), all with
# --rearm_when_cleared and the acting-trial points. The rule (fixed before the runs): the fewest
# false triggers among the holds that complete at least as many trials as hold 0 and detect at
# most one failure fewer. Run as `HOLDS="0 8 16" SIMULATOR_ROWS=1 hold.sh` (+ the open-loop and
# oracle rows of seed 5); its choice fell on its largest hold, so the grid went on, on the same
# seed and by the same rule: `HOLDS="24 32" hold.sh`.
set -e
HOLDS=${HOLDS:?the holds to play}
cd /work/main && source .venv/bin/activate
export OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 MUJOCO_GL=egl
E=/work/exp/pov; O=/work/exp/skills4; N=/work/exp/skills6; name=rm_pov_chain_v3; R=$E/$name
export JAX_COMPILATION_CACHE_DIR=$E/jax_cache_$name
loop=(python -m launch.closed_loop --bundle=$R.bundle --trials=40 --operating_point=$O/$name.acting_cal_pt/operating_point.json --films=0 --seed=5)
for hold in $HOLDS; do
  "${loop[@]}" --rows=rmjax --rearm_when_cleared --rearm_hold_steps=$hold --out=$N/$name.cl_seed5_hold$hold > $N/$name.cl_seed5_hold$hold.out 2>&1 &
done
wait
if [ "${SIMULATOR_ROWS:-0}" = 1 ]; then
  "${loop[@]}" --rows=open_loop,oracle --out=$N/$name.cl_seed5_simulator_rows > $N/$name.cl_seed5_simulator_rows.out 2>&1
fi
