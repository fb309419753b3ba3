#!/usr/bin/env bash
# Table V: FuD-RL without the positional term r_P (rho 0.05, lambda 80). The paper uses the generic l_b
# here; the "with r_P" column is table4.sh's fudrl_generic_rho0.05_lam80.
source "$(dirname "$0")/common.sh"
parse_args "$@"

for task in $TASKS; do
    for seed in $SEEDS; do
        add_stage2_run ablations/sac_fudrl_no_positional.py "$task" "$seed" fudrl_nopos_rho0.05_lam80 \
            --rho 0.05 --lam 80
    done
done
run_all
