#!/usr/bin/env bash
# Table II: FuRL (positional reward only) rho sweep under the Stage-2 protocol.
source "$(dirname "$0")/common.sh"
parse_args "$@"

for task in $TASKS; do
    for seed in $SEEDS; do
        for rho in 0.05 0.25 1.0 2.0 4.0; do
            add_stage2_run sac_furl.py "$task" "$seed" "furl_rho$rho" --rho "$rho"
        done
    done
done
run_all
