# Shared options and runner of the benchmark scripts. Each script sources this file, calls
# `parse_args "$@"`, queues its runs with `add_run` / `add_stage2_run` and ends with `run_all`.
# Every command is printed before it runs; the scripts run from the repository root.
#
# Options (environment variable in brackets):
#   --dry-run                print the commands only
#   --workers N    [WORKERS] run N commands at once on this machine (default 1); with N > 1 each run's
#                            console output goes to OUTPUT_DIR/logs/
#   --seeds "0 1"  [SEEDS]   seeds (default "0 1 2 3")
#   --tasks "..."  [TASKS]   tasks (default: the paper's six): any MetaWorld v3 task names, short or -v3
#   --budget N     [BUDGET]  env steps per run (default 500000)
#   --output-dir D [OUTPUT_DIR] parent folder of the run folders (default runs)
#   --positives D  [POSITIVES]  folder of the Stage-1 positives files {task}__{seed}.npz (default positives)
#   --extra "ARGS" [EXTRA]   appended to every command (so it wins over the script's flags),
#                            e.g. "--vlm random:tiny --render-quality fast"; split into words as a shell
#                            splits them (quotes group, nothing is expanded), so texts pass through:
#                            "--goal-text 'close a drawer' --baseline-text 'open drawer'". --goal-text and
#                            --baseline-text go only to the scripts that take them (not sac_baseline.py; no
#                            --baseline-text for sac_furl.py and the generic-baseline ablations)
#   --python PATH  [PYTHON]  interpreter (default .venv/bin/python if it exists, else python)
#   --skip-done              skip runs whose OUTPUT_DIR/{task}__{exp_name}__{seed}__*/summary.json exists, and
#                            resume interrupted ones: a run folder with checkpoint.pt and no summary.json (the
#                            newest, if several) is continued with `--resume THAT_FOLDER`
#   --slurm                  write a Slurm job array (one array task per command) and submit it with sbatch;
#                            with --dry-run, print the job script instead. Each array task gets SIGTERM 5 minutes
#                            before its time limit, passes it on to python (which writes a checkpoint and exits
#                            143), requeues itself and, restarted, resumes its run folder
#   --gpus-per-task N, --cpus N, --mem M, --time T, --partition P   Slurm resources (defaults 1, 4, 32G,
#                            48:00:00, cluster default)
set -euo pipefail

REPO_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$REPO_ROOT"
BENCH_NAME="$(basename "$0" .sh)"

ALL_TASKS="drawer-open door-open window-open window-close push button-press-topdown"
DRY_RUN=0
SKIP_DONE=0
SLURM=0
WORKERS="${WORKERS:-1}"
SEEDS="${SEEDS:-0 1 2 3}"
TASKS="${TASKS:-$ALL_TASKS}"
BUDGET="${BUDGET:-500000}"
OUTPUT_DIR="${OUTPUT_DIR:-runs}"
POSITIVES="${POSITIVES:-positives}"
EXTRA="${EXTRA:-}"
if [[ -x .venv/bin/python ]]; then PYTHON="${PYTHON:-.venv/bin/python}"; else PYTHON="${PYTHON:-python}"; fi
GPUS_PER_TASK=1
CPUS=4
MEM=32G
TIME=48:00:00
PARTITION=""

COMMANDS=()  # one shell-quoted command line per run
RUN_KEYS=()  # {task}__{exp_name}__{seed} of each command
PRELOADS=()  # positives files the runs read

usage() {
    echo "usage: benchmark/$BENCH_NAME.sh [options]"
    sed -n '/^# Options/,/^set -euo/p' "$REPO_ROOT/benchmark/common.sh" | sed '$d; s/^# \{0,1\}//'
    exit "${1:-0}"
}

value() {
    if (($# < 2)); then
        echo "error: $1 needs a value" >&2
        exit 2
    fi
    echo "$2"
}

parse_args() {
    while (($#)); do
        case "$1" in
            --dry-run) DRY_RUN=1 ;;
            --skip-done) SKIP_DONE=1 ;;
            --slurm) SLURM=1 ;;
            --workers) WORKERS="$(value "$@")"; shift ;;
            --seeds) SEEDS="$(value "$@")"; shift ;;
            --tasks) TASKS="$(value "$@")"; shift ;;
            --budget) BUDGET="$(value "$@")"; shift ;;
            --output-dir) OUTPUT_DIR="$(value "$@")"; shift ;;
            --positives) POSITIVES="$(value "$@")"; shift ;;
            --extra) EXTRA="$(value "$@")"; shift ;;
            --python) PYTHON="$(value "$@")"; shift ;;
            --gpus-per-task) GPUS_PER_TASK="$(value "$@")"; shift ;;
            --cpus) CPUS="$(value "$@")"; shift ;;
            --mem) MEM="$(value "$@")"; shift ;;
            --time) TIME="$(value "$@")"; shift ;;
            --partition) PARTITION="$(value "$@")"; shift ;;
            -h|--help) usage ;;
            *) echo "error: unknown option $1 (see --help)" >&2; exit 2 ;;
        esac
        shift
    done
    if ! [[ "$WORKERS" =~ ^[1-9][0-9]*$ ]]; then
        echo "error: --workers must be a positive integer, got '$WORKERS'" >&2
        exit 2
    fi
    split_extra
    check_tasks
}

# EXTRA_ARGS: --extra split into words as a shell splits a command line (xargs's quoting: '...' and "..." group
# words, nothing is expanded or run).
EXTRA_ARGS=()
split_extra() {
    local words
    [[ -n "${EXTRA//[[:space:]]/}" ]] || return 0
    if ! words="$(xargs -n 1 printf '%s\n' <<<"$EXTRA" 2>/dev/null)"; then
        echo "error: --extra has an unmatched quote: $EXTRA" >&2
        exit 2
    fi
    mapfile -t EXTRA_ARGS <<<"$words"
}

# TASKS as short names (the run folders use them); names outside the paper's six are checked against MetaWorld's
# list of v3 tasks, one line for an unknown one.
check_tasks() {
    local task short=() others=()
    for task in $TASKS; do
        short+=("${task%-v3}")
        [[ " $ALL_TASKS " == *" ${task%-v3} "* ]] || others+=("${task%-v3}")
    done
    TASKS="${short[*]}"
    if ((${#others[@]})); then
        MUJOCO_GL="${MUJOCO_GL:-egl}" "$PYTHON" -c 'import sys; from fudrl_utils import checks
for task in sys.argv[1:]: checks.resolve_task(task)' "${others[@]}" >&2 || exit 2
    fi
}

# script_extra SCRIPT: the words of --extra for one script, into the caller's `extra`. A --goal-text or
# --baseline-text goes only to a script whose Args has that field as an optional text (sac_baseline.py has no
# texts; sac_furl.py and the generic-baseline ablations no settable l_b); the first one held back says so.
declare -A HELD_BACK=()
script_extra() {
    local script="$1" i=0 word flag field n
    while ((i < ${#EXTRA_ARGS[@]})); do
        word="${EXTRA_ARGS[i]}"
        flag="${word%%=*}"
        if [[ "$flag" == --goal-text || "$flag" == --baseline-text ]]; then
            field="${flag#--}"
            if ! grep -q "^    ${field//-/_}: Optional\[str\]" "$script"; then
                n=2
                [[ "$word" == *=* ]] && n=1
                if [[ -z "${HELD_BACK[$script$flag]:-}" ]]; then
                    echo "note: $flag is not passed to $script, which does not take it" >&2
                    HELD_BACK[$script$flag]=1
                fi
                i=$((i + n))
                continue
            fi
        fi
        extra+=("$word")
        i=$((i + 1))
    done
}

# The Stage-1 positives file of a task and seed.
positives_file() { echo "$POSITIVES/${1}__${2}.npz"; }

# resume_dir KEY: the run folder OUTPUT_DIR/KEY__{unix time} of an interrupted run (checkpoint.pt, no summary.json),
# the newest if there are several; nothing if there is none. (The Slurm job script carries a copy.)
resume_dir() {
    local dir best="" best_time=-1 time
    for dir in "$OUTPUT_DIR/${1}__"*/; do
        dir="${dir%/}"
        [[ -f "$dir/checkpoint.pt" && ! -f "$dir/summary.json" ]] || continue
        time="${dir##*__}"
        [[ "$time" =~ ^[0-9]+$ ]] || time=0
        if ((time > best_time)); then best="$dir" best_time="$time"; fi
    done
    echo "$best"
}

# add_run SCRIPT TASK SEED EXP_NAME [FLAGS...]: queue one run.
add_run() {
    local script="$1" task="$2" seed="$3" exp_name="$4"
    shift 4
    local key="${task}__${exp_name}__${seed}" resume=""
    if ((SKIP_DONE)); then
        if compgen -G "$OUTPUT_DIR/${key}__*/summary.json" >/dev/null; then
            echo "skip (done): $task $exp_name seed $seed" >&2
            return
        fi
        resume="$(resume_dir "$key")"
    fi
    local extra=()
    script_extra "$script"
    local words=("$PYTHON" "$script" --task "$task" --seed "$seed" --exp-name "$exp_name"
        --total-timesteps "$BUDGET" --output-dir "$OUTPUT_DIR" "$@" "${extra[@]}")
    if [[ -n "$resume" ]]; then
        if ((SLURM)); then  # the array task looks for its checkpoint itself when it starts (slurm_script)
            echo "resume: $task $exp_name seed $seed from $resume (or a newer one when its array task starts)" >&2
        else
            echo "resume: $task $exp_name seed $seed from $resume" >&2
            words+=(--resume "$resume")
        fi
    fi
    local line arg prev=""
    printf -v line '%q ' "${words[@]}"
    COMMANDS+=("${line% }")
    RUN_KEYS+=("$key")
    for arg in "$@"; do
        if [[ "$prev" == --preload-positives ]]; then PRELOADS+=("$arg"); fi
        prev="$arg"
    done
}

# add_stage2_run SCRIPT TASK SEED EXP_NAME [FLAGS...]: add_run with the Stage-2 protocol, i.e. the 50
# positive trajectories of the same task and seed preloaded.
add_stage2_run() {
    add_run "$@" --preload-positives "$(positives_file "$2" "$3")" --num-preload 50
}

# Stage-2 runs need the Stage-1 positives: a local run stops without them, a Slurm submission warns.
check_preloads() {
    local missing=0 f
    ((${#PRELOADS[@]})) || return 0
    while read -r f; do
        [[ -f "$f" ]] || { echo "missing positives file: $f" >&2; missing=1; }
    done < <(printf '%s\n' "${PRELOADS[@]}" | sort -u)
    if ((missing)); then
        echo "run benchmark/stage1.sh first, or point --positives at the folder that holds them" >&2
        ((SLURM)) || exit 1
    fi
}

# The Slurm job array, one array task per command. Slurm sends the batch shell SIGTERM 5 minutes before the time
# limit (--signal=B:TERM@300); the shell passes it on to python, which writes a checkpoint and exits with 143; the
# shell then requeues the task (--requeue). A restarted task (SLURM_RESTART_COUNT > 0), or any task of a
# --skip-done submission, resumes the newest interrupted run folder of its run, looked up when the task starts.
slurm_script() {
    local n=${#COMMANDS[@]} cmd key
    echo "#!/bin/bash"
    echo "#SBATCH --job-name=fudrl-$BENCH_NAME"
    echo "#SBATCH --array=0-$((n - 1))"
    echo "#SBATCH --ntasks=1"
    echo "#SBATCH --cpus-per-task=$CPUS"
    echo "#SBATCH --mem=$MEM"
    echo "#SBATCH --time=$TIME"
    if ((GPUS_PER_TASK > 0)); then echo "#SBATCH --gpus-per-task=$GPUS_PER_TASK"; fi
    if [[ -n "$PARTITION" ]]; then echo "#SBATCH --partition=$PARTITION"; fi
    echo "#SBATCH --output=$OUTPUT_DIR/slurm/%x_%A_%a.out"
    echo "#SBATCH --open-mode=append"
    echo "#SBATCH --requeue"
    echo "#SBATCH --signal=B:TERM@300"
    echo "set -euo pipefail"
    echo "cd $(printf '%q' "$REPO_ROOT")"
    echo 'export OMP_NUM_THREADS="${OMP_NUM_THREADS:-${SLURM_CPUS_PER_TASK:-1}}"  # torch threads = the cores this task got'
    echo "OUTPUT_DIR=$(printf '%q' "$OUTPUT_DIR")"
    echo "RESUME=$SKIP_DONE  # 1 (--skip-done): the first start resumes an interrupted run folder too"
    echo "COMMANDS=("
    for cmd in "${COMMANDS[@]}"; do echo "    ${cmd@Q}"; done
    echo ")"
    echo "KEYS=(  # {task}__{exp_name}__{seed} of each command: its run folders are OUTPUT_DIR/KEY__{unix time}"
    for key in "${RUN_KEYS[@]}"; do echo "    ${key@Q}"; done
    echo ")"
    sed -n '/^# resume_dir KEY/,/^}/p' "$REPO_ROOT/benchmark/common.sh"  # the function below, as written
    cat <<'EOF'

# This array task's command, resumed from its newest interrupted run folder when it was restarted or when
# RESUME is 1.
i="$SLURM_ARRAY_TASK_ID"
eval "cmd=(${COMMANDS[$i]})"
if ((RESUME || ${SLURM_RESTART_COUNT:-0} > 0)); then
    dir="$(resume_dir "${KEYS[$i]}")"
    if [[ -n "$dir" ]]; then
        echo "resume: ${KEYS[$i]} from $dir (restart ${SLURM_RESTART_COUNT:-0})"
        cmd+=(--resume "$dir")
    fi
fi
printf -v line '%q ' "${cmd[@]}"
echo "${line% }"

# python runs in the background, so that this shell can pass Slurm's SIGTERM on to it
pid="" got_term=0 status=0
trap 'got_term=1; echo "SIGTERM: passing it on to python (pid $pid)"; [[ -z "$pid" ]] || kill -TERM "$pid" || true' TERM
"${cmd[@]}" &
pid=$!
wait "$pid" || status=$?
while kill -0 "$pid" 2>/dev/null; do  # the trap ends `wait` early: wait on for python's own exit status
    status=0
    wait "$pid" || status=$?
done

# Preempted (python wrote its checkpoint and exited with 143 on the SIGTERM): requeue this array task. scancel
# sends SIGTERM too, but a cancelled job is no longer RUNNING, and it stays cancelled.
if ((got_term && status == 143)); then
    job="${SLURM_ARRAY_JOB_ID:+${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID}}"
    job="${job:-${SLURM_JOB_ID:-}}"
    state="$(squeue -h -j "$job" -o %T 2>/dev/null || true)"
    if [[ -z "$state" || "$state" == RUNNING ]]; then
        echo "requeue $job: it resumes from its checkpoint when it starts again"
        scontrol requeue "$job"
    else
        echo "not requeued: job $job is $state"
    fi
fi
exit "$status"
EOF
}

run_all() {
    local n=${#COMMANDS[@]} cmd i failed=0
    if ((n == 0)); then
        echo "nothing to run" >&2
        return
    fi
    if ((SLURM)); then
        if ((DRY_RUN)); then
            slurm_script
            return
        fi
        check_preloads
        command -v sbatch >/dev/null || { echo "error: sbatch not found" >&2; exit 1; }
        mkdir -p "$OUTPUT_DIR/slurm"
        local job="$OUTPUT_DIR/slurm/$BENCH_NAME.sbatch"
        slurm_script >"$job"
        echo "wrote $job ($n array tasks)"
        sbatch "$job"
        return
    fi
    if ((DRY_RUN)); then
        printf '%s\n' "${COMMANDS[@]}"
        return
    fi
    check_preloads
    if ((WORKERS == 1)); then
        for ((i = 0; i < n; i++)); do
            cmd="${COMMANDS[$i]}"
            echo "[$((i + 1))/$n] $cmd"
            eval "$cmd" || { echo "failed: $cmd" >&2; failed=1; }
        done
    else
        # Share the cores between the runs: torch's default of one thread per core in each of N processes
        # oversubscribes the machine and slows every run down several times.
        if [[ -z "${OMP_NUM_THREADS:-}" ]]; then
            export OMP_NUM_THREADS=$(( $(nproc) / WORKERS > 0 ? $(nproc) / WORKERS : 1 ))
            echo "OMP_NUM_THREADS=$OMP_NUM_THREADS for each of $WORKERS parallel runs"
        fi
        # xargs keeps WORKERS commands running; each logs to its own file ($0 = log, $1 = command).
        mkdir -p "$OUTPUT_DIR/logs"
        local worker='echo "$1  (log: $0)"; eval "$1" >"$0" 2>&1 || { echo "failed: $1" >&2; exit 1; }'
        for ((i = 0; i < n; i++)); do
            printf '%s\0%s\0' "$OUTPUT_DIR/logs/${RUN_KEYS[$i]}.log" "${COMMANDS[$i]}"
        done | xargs -0 -n 2 -P "$WORKERS" bash -c "$worker" || failed=1
    fi
    if ((failed)); then
        echo "some runs failed" >&2
        exit 1
    fi
    echo "all $n runs done"
}
