#!/usr/bin/env bash
# Table I and Fig. 3: time to first success of FuRL at rho 0.05 from scratch (no preload, full budget).
source "$(dirname "$0")/common.sh"
parse_args "$@"

for task in $TASKS; do
    for seed in $SEEDS; do
        add_run sac_furl.py "$task" "$seed" furl_scratch_rho0.05 --rho 0.05
    done
done
run_all
