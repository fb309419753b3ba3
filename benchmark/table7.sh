#!/usr/bin/env bash
# Table VII: directional heads fed the change delta_s_t only, without s_t (rho 0.05, lambda 30).
# The concatenated column is table3.sh's fudrl_rho0.05_lam80.
source "$(dirname "$0")/common.sh"
parse_args "$@"

for task in $TASKS; do
    for seed in $SEEDS; do
        add_stage2_run ablations/sac_fudrl_dir_only.py "$task" "$seed" fudrl_dironly_rho0.05_lam30 \
            --rho 0.05 --lam 30
    done
done
run_all
