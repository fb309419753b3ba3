#!/usr/bin/env bash
# Stage 1 of the Stage-2 protocol (Section V-D): FuRL at rho 0.05 from scratch, stopped after 50 successful
# episodes, saving them to POSITIVES/{task}__{seed}.npz for the preloading runs of Tables II-VII.
# After the runs (not with --dry-run or --slurm) it lists the task/seed pairs that saved fewer than 50 (their
# summary.json's positives_saved) or did not finish (no summary.json); that report leaves the exit status alone.
source "$(dirname "$0")/common.sh"
parse_args "$@"
EXP_NAME=furl_stage1_rho0.05
WANTED=50  # positive episodes per task and seed: Tables II-VII preload 50 (--num-preload 50)

for task in $TASKS; do
    for seed in $SEEDS; do
        add_run sac_furl.py "$task" "$seed" "$EXP_NAME" --rho 0.05 \
            --save-positives "$(positives_file "$task" "$seed")" --stop-after-successes "$WANTED"
    done
done

# One line per task/seed pair short of WANTED positive episodes, read from the newest run folder with a
# summary.json ("positives_saved", "positives_asked"), then a count.
report_positives() {
    local py
    py="$(command -v python3 || echo "$PYTHON")"
    "$py" - "$OUTPUT_DIR" "$EXP_NAME" "$WANTED" "$TASKS" "$SEEDS" "$POSITIVES" <<'EOF'
import json, sys
from pathlib import Path

output_dir, exp_name, wanted, tasks, seeds, positives = sys.argv[1:]
wanted, pairs = int(wanted), [(t, s) for t in tasks.split() for s in seeds.split()]


def unix_time(run_dir: Path) -> int:
    suffix = run_dir.name.rsplit("__", 1)[-1]
    return int(suffix) if suffix.isdigit() else 0


short = unfinished = 0
print(f"\npositive episodes saved per task/seed (wanted {wanted}; from {output_dir}/*__{exp_name}__*/summary.json):")
for task, seed in pairs:
    done = [p for p in Path(output_dir).glob(f"{task}__{exp_name}__{seed}__*") if (p / "summary.json").is_file()]
    if not done:
        unfinished += 1
        print(f"  not finished: {task} seed {seed} (no summary.json)")
        continue
    run_dir = max(done, key=unix_time)
    summary = json.loads((run_dir / "summary.json").read_text())
    saved, asked = summary.get("positives_saved"), summary.get("positives_asked")
    if saved is None or saved < wanted:
        short += 1
        got = "no positives_saved in its summary.json" if saved is None else f"{saved} of {wanted} saved"
        print(f"  short: {task} seed {seed}: {got} (asked {asked}; {run_dir}, {positives}/{task}__{seed}.npz)")
print(f"positives: {len(pairs) - short - unfinished} of {len(pairs)} task/seed pairs have {wanted}, "
      f"{short} short, {unfinished} not finished")
if short or unfinished:
    print(f"Tables II-VII preload {wanted} per task and seed: run these pairs again (--tasks, --seeds; a larger "
          "--budget for the short ones)")
EOF
}

if ((!DRY_RUN && !SLURM)); then
    mkdir -p "$POSITIVES"
    trap 'report_positives || true' EXIT  # after run_all, also when it exits 1 for a failed run
fi
run_all
