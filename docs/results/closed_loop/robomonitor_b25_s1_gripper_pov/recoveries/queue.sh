#!/bin/bash
# skills v3 (regrasp backs off first; press approaches over the button when started > 4 cm off):
# rows, then per bundle: per-task points chosen on fresh seed-1 shadow trials, the loop on seed 0
# (and seed 2 for the seed-1 bundle)
set -e
cd /work/main && source .venv/bin/activate
export OMP_NUM_THREADS=1 TF_CPP_MIN_LOG_LEVEL=2 MUJOCO_GL=egl
E=/work/exp/pov; O=/work/exp/skills3
t0=$(date +%s)
python -m launch.closed_loop --rows=open_loop,oracle --trials=40 --films=0 --out=$O/rows_seed0 > $O/rows_seed0.out 2>&1
echo "ROWS0_WALL $(( $(date +%s) - t0 ))"
for name in rm_pov_chain rm_pov_chain_s0 rm_pov_chain_s2; do
  export JAX_COMPILATION_CACHE_DIR=$E/jax_cache_$name
  loop=(python -m launch.closed_loop --bundle=$E/$name.bundle --trials=40)
  "${loop[@]}" --calibrate --per_task --seed=1 --films=0 --out=$O/$name.shadow_cal_pt > $O/$name.shadow_cal_pt.out 2>&1
  echo "$name SHADOW_WALL $(( $(date +%s) - t0 ))"
  "${loop[@]}" --operating_point=$O/$name.shadow_cal_pt/operating_point.json --rows=rmjax --films=1 --film_camera=gripperPOV \
    --out=$O/$name.cl_seed0_pt > $O/$name.cl_seed0_pt.out 2>&1
  echo "$name CL_WALL $(( $(date +%s) - t0 ))"
  if [ $name = rm_pov_chain ]; then
    "${loop[@]}" --operating_point=$O/$name.shadow_cal_pt/operating_point.json --rows=rmjax --films=0 --seed=2 \
      --out=$O/$name.cl_seed2_pt > $O/$name.cl_seed2_pt.out 2>&1
    echo "$name CL2_WALL $(( $(date +%s) - t0 ))"
    python -m launch.closed_loop --rows=open_loop,oracle --trials=40 --films=0 --seed=2 \
      --out=$O/rows_seed2 > $O/rows_seed2.out 2>&1
    echo "ROWS2_WALL $(( $(date +%s) - t0 ))"
  fi
done
