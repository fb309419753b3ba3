#!/usr/bin/env bash
# Stage 1 of the Stage-2 protocol (Section V-D): FuRL at rho 0.05 from scratch, stopped after 50 successful
# episodes, saving them to POSITIVES/{task}__{seed}.npz for the preloading runs of Tables II-VII.
source "$(dirname "$0")/common.sh"
parse_args "$@"

for task in $TASKS; do
    for seed in $SEEDS; do
        add_run sac_furl.py "$task" "$seed" furl_stage1_rho0.05 --rho 0.05 \
            --save-positives "$(positives_file "$task" "$seed")" --stop-after-successes 50
    done
done
if ((!DRY_RUN)); then mkdir -p "$POSITIVES"; fi
run_all
