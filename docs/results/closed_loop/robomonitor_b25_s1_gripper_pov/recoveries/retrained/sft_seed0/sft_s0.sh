#!/bin/bash
# The chain recipe on the new skills' chain corpus at a second SFT seed (0): trained, calibrated
# on the held-out runs, exported, evaluated on test; then its per-task points on seed-1 shadow trials.
set -e
R=/work/main/docs/results/closed_loop/robomonitor_b25_s1_gripper_pov/run.sh
SEED=0 HELD_OUT_LOOP=0 bash $R rm_pov_chain_v3_s0 chain
echo "--- per_task"
bash $R rm_pov_chain_v3_s0 per_task
