#!/usr/bin/env bash
# Table III and Fig. 4: FuD-RL lambda sweep at rho 0.05, against SAC and FuRL at rho 1.0 (Stage-2 protocol).
# The Fig. 4 FuRL lines at rho 0.05, 0.25, 2.0 come from table2.sh.
source "$(dirname "$0")/common.sh"
parse_args "$@"

for task in $TASKS; do
    for seed in $SEEDS; do
        add_stage2_run sac_baseline.py "$task" "$seed" sac
        add_stage2_run sac_furl.py "$task" "$seed" furl_rho1.0 --rho 1.0
        for lam in 30 80 150; do
            add_stage2_run sac_fudrl.py "$task" "$seed" "fudrl_rho0.05_lam$lam" --rho 0.05 --lam "$lam"
        done
    done
done
run_all
