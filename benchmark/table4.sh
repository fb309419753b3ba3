#!/usr/bin/env bash
# Table IV: FuD-RL with the generic baseline text l_b = "robot arm beside table" (rho 0.05, lambda 80).
# The task-specific column is table3.sh's fudrl_rho0.05_lam80.
source "$(dirname "$0")/common.sh"
parse_args "$@"

for task in $TASKS; do
    for seed in $SEEDS; do
        add_stage2_run ablations/sac_fudrl_generic_baseline.py "$task" "$seed" fudrl_generic_rho0.05_lam80 \
            --rho 0.05 --lam 80
    done
done
run_all
