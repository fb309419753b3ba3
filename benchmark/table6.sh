#!/usr/bin/env bash
# Table VI: more positional weight at a fixed directional magnitude rho * lambda = 4, generic l_b.
# (0.05, 80) is the same setting as table4.sh: with --skip-done it is not run twice.
source "$(dirname "$0")/common.sh"
parse_args "$@"

for task in $TASKS; do
    for seed in $SEEDS; do
        for rho_lam in 0.05:80 1.0:4 2.0:2; do
            rho="${rho_lam%:*}" lam="${rho_lam#*:}"
            add_stage2_run ablations/sac_fudrl_generic_baseline.py "$task" "$seed" \
                "fudrl_generic_rho${rho}_lam$lam" --rho "$rho" --lam "$lam"
        done
    done
done
run_all
