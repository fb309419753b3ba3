"""Run an experiment of the paper's Section V (benchmark/experiments.py): here, or as one Slurm job array.

    python benchmark/launch.py table3 --dry-run                        # print the 120 commands
    python benchmark/launch.py stage1 --workers 4                      # 4 runs at once on this machine
    python benchmark/launch.py stage1 --slurm --max-running 20         # one job array, at most 20 tasks at once
    python benchmark/launch.py table3 --slurm                          # waits for the queued Stage 1 by itself
    python benchmark/launch.py table3 --skip-done                      # skip finished runs, resume interrupted ones
    python benchmark/launch.py positives                               # Stage 1's task/seed pairs short of 50

Each run is `PYTHON SCRIPT --task T --seed S --exp-name E --total-timesteps BUDGET --output-dir OUTPUT_DIR`, the
row's flags, the Stage-1 / Stage-2 positives flags, the task's texts and --extra. A flag is given only to the
scripts whose Args take it (read from the imported script, inherited fields included); a flag of --extra that no
script of the experiment takes stops the launcher before anything starts.
"""
import dataclasses
import importlib.util
import json
import os
import shlex
import signal
import subprocess
import sys
import time
import typing
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import tyro

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from benchmark.experiments import (EXPERIMENTS, PAPER_BUDGET, PAPER_POSITIVES, PAPER_SEEDS,  # noqa: E402
                                   PAPER_TASKS, Experiment)

REPORT = "positives"  # the command that reports Stage 1's positives
TEXT_FIELDS = ("goal_text", "baseline_text")


@dataclass
class Options:
    experiment: tyro.conf.Positional[str]
    """stage1, stage1-expert, table1 ... table7 (benchmark/experiments.py), or `positives`: the Stage-1 task/seed
    pairs that saved fewer than --num-positives positive episodes"""
    dry_run: bool = False
    """print the commands (with --slurm: the job script) and run nothing"""
    workers: int = 1
    """runs at once on this machine; with more than 1, each run's output goes to OUTPUT_DIR/logs/{run}.log and each
    gets OMP_NUM_THREADS = cores / workers (unless set)"""
    exp_names: tuple[str, ...] = ()
    """only the rows of the experiment with these exp names (default: every row)"""
    seeds: tuple[int, ...] = PAPER_SEEDS
    tasks: tuple[str, ...] = PAPER_TASKS
    """any MetaWorld v3 task names, short or -v3"""
    budget: int = PAPER_BUDGET
    """env steps per run (--total-timesteps)"""
    output_dir: str = "runs"
    """parent folder of the run folders (relative paths are relative to the repository root)"""
    positives: str = "positives"
    """folder of the positives files {task}__{seed}.npz: Stage 1 writes them, Tables II-VII preload them"""
    num_positives: int = PAPER_POSITIVES
    """positive episodes per task and seed: Stage 1 stops after this many, Tables II-VII preload this many"""
    extra: str = ""
    """flags for the scripts, split as a shell splits them ("--vlm random:tiny --goal-text 'open a door'"), put last
    (so they win); each goes to the scripts that take it"""
    goal_texts: tuple[str, ...] = ()
    """per-task goal texts l_g, TASK=TEXT, for tasks outside the paper (each goes to that task's runs)"""
    baseline_texts: tuple[str, ...] = ()
    """per-task baseline texts l_b, TASK=TEXT"""
    texts_file: Optional[str] = None
    """JSON file of per-task texts: {"door-close": {"goal_text": "close a door", "baseline_text": "open door"}}"""
    python: str = str(Path(".venv/bin/python")) if (ROOT / ".venv/bin/python").exists() else "python"
    """interpreter of the runs"""
    skip_done: bool = False
    """skip runs with a summary.json; resume interrupted ones (checkpoint.pt, no summary.json; the newest)"""
    slurm: bool = False
    """submit one Slurm job array, one array task per run"""
    max_running: Optional[int] = None
    """Slurm: at most this many array tasks of the submission run at once (--array=0-N%K)"""
    gpus_per_task: int = 1
    cpus: int = 4
    """Slurm: --cpus-per-task"""
    mem: str = "32G"
    time: str = "48:00:00"
    partition: Optional[str] = None
    signal_lead: int = 300
    """Slurm: seconds before the time limit at which the task gets SIGTERM, writes its checkpoint and requeues"""


@dataclass
class Run:
    key: str  # {task}__{exp_name}__{seed}: its run folders are OUTPUT_DIR/KEY__{unix time}
    task: str
    seed: int
    argv: list
    resumable: bool  # the script writes run folders and takes --resume
    writes: Optional[str] = None  # the positives file it writes
    reads: Optional[str] = None  # the positives file it preloads


def fail(message: str, status: int = 2):
    print(f"error: {message}", file=sys.stderr, flush=True)
    sys.exit(status)


# What a script takes: its Args fields, inherited ones included, less tyro's fixed and suppressed ones.
_SCRIPTS = {}


def script_module(script: str):
    if script not in _SCRIPTS:
        path = ROOT / script
        spec = importlib.util.spec_from_file_location("fudrl_bench_" + path.stem, path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)  # the runs are under `if __name__ == "__main__"`
        _SCRIPTS[script] = module
    return _SCRIPTS[script]


def script_fields(script: str) -> dict:
    """{field name: its type} of the flags a script takes."""
    args = script_module(script).Args
    hints = typing.get_type_hints(args, include_extras=True)
    fixed = (tyro.conf.Fixed, tyro.conf.Suppress)
    out = {}
    for f in dataclasses.fields(args):
        hint = hints.get(f.name, f.type)
        if typing.get_origin(hint) is typing.Annotated and any(m in fixed for m in typing.get_args(hint)[1:]):
            continue
        out[f.name] = typing.get_args(hint)[0] if typing.get_origin(hint) is typing.Annotated else hint
    return out


def takes(script: str, flag: str) -> bool:
    """Whether a script takes `--flag` (`--no-flag` for a bool field)."""
    fields = script_fields(script)
    name = flag.removeprefix("--").split("=", 1)[0].replace("-", "_")
    if name in fields:
        return True
    return name.startswith("no_") and fields.get(name[3:]) is bool


def flag_groups(words: list) -> list:
    """--extra's words as [flag, values...] groups."""
    groups = []
    for word in words:
        if word.startswith("--"):
            groups.append([word])
        elif groups:
            groups[-1].append(word)
        else:
            fail(f"--extra must start with a flag, not {word!r}")
    return groups


# Texts of tasks outside the paper
def task_texts(opts: Options, tasks: list) -> dict:
    """{task: {field: text}} from --goal-texts, --baseline-texts and --texts-file."""
    texts = {}
    if opts.texts_file:
        try:
            data = json.loads(Path(opts.texts_file).read_text())
        except (OSError, ValueError) as e:
            fail(f"--texts-file {opts.texts_file!r}: {e}")
        if not isinstance(data, dict) or not all(isinstance(v, dict) for v in data.values()):
            fail(f"--texts-file {opts.texts_file!r}: not a JSON object of {{task: {{\"goal_text\": ...}}}}")
        for task, entry in data.items():
            unknown = set(entry) - set(TEXT_FIELDS)
            if unknown or not all(isinstance(v, str) for v in entry.values()):
                fail(f"--texts-file {opts.texts_file!r}: {task}'s entry takes only the texts {TEXT_FIELDS}")
            texts[task.removesuffix("-v3")] = dict(entry)
    for field, given in (("goal_text", opts.goal_texts), ("baseline_text", opts.baseline_texts)):
        for item in given:
            task, sep, text = item.partition("=")
            if not sep or not text.strip():
                fail(f"--{field.replace('_', '-')}s takes TASK=TEXT, not {item!r}")
            texts.setdefault(task.removesuffix("-v3"), {})[field] = text
    for task in texts:
        if task not in tasks:
            fail(f"texts are given for {task!r}, which is not in --tasks ({' '.join(tasks)})")
    return texts


def check_texts(experiment: Experiment, tasks: list, texts: dict) -> None:
    """Each run of a training script that takes a text has one: given, or the script's TASK_TEXTS default. (A
    script without TASK_TEXTS, tools/expert_positives.py, takes the texts optionally.)"""
    for row in experiment.rows:
        defaults = getattr(script_module(row.script), "TASK_TEXTS", None)
        for field in TEXT_FIELDS if defaults is not None else ():
            if field not in script_fields(row.script):
                continue
            index = TEXT_FIELDS.index(field)
            for task in tasks:
                if texts.get(task, {}).get(field) is None and defaults.get(task, (None, None))[index] is None:
                    what = "goal text l_g" if field == "goal_text" else "baseline text l_b"
                    flag = field.replace("_", "-")
                    fail(f"task {task!r} has no {what} for {row.script}: give it with --{flag}s {task}='...' or in "
                         f"--texts-file ({{\"{task}\": {{\"{field}\": \"...\"}}}})")


# Run folders
def run_dirs(output_dir: str, key: str, since: int = 0) -> list:
    """The run folders OUTPUT_DIR/KEY__{unix time} started at `since` or later, oldest first."""
    found = []
    for path in Path(output_dir).glob(f"{key}__*"):
        suffix = path.name.rsplit("__", 1)[-1]
        unix_time = int(suffix) if suffix.isdigit() else 0
        if path.is_dir() and unix_time >= since:
            found.append((unix_time, path))
    return [path for _, path in sorted(found)]


def finished(output_dir: str, run: dict, since: int = 0) -> bool:
    if not run["resumable"]:
        return bool(run["writes"]) and Path(run["writes"]).is_file()
    return any((d / "summary.json").is_file() for d in run_dirs(output_dir, run["key"], since))


def interrupted(output_dir: str, key: str, since: int = 0) -> Optional[Path]:
    """The newest run folder with checkpoint.pt and no summary.json."""
    dirs = [d for d in run_dirs(output_dir, key, since)
            if (d / "checkpoint.pt").is_file() and not (d / "summary.json").is_file()]
    return dirs[-1] if dirs else None


# The runs of an experiment
def positives_file(opts: Options, task: str, seed: int) -> str:
    return str(Path(opts.positives) / f"{task}__{seed}.npz")


def check_tasks(tasks: tuple) -> list:
    short = [t.removesuffix("-v3") for t in tasks]
    others = [t for t in short if t not in PAPER_TASKS]
    if others:
        from fudrl_utils import checks

        try:
            for task in others:
                checks.resolve_task(task)  # one error line for an unknown name
        except checks.UsageError:
            sys.exit(2)
    return short


def build_runs(opts: Options) -> list:
    experiment = EXPERIMENTS[opts.experiment]
    for name, value in (("workers", opts.workers), ("budget", opts.budget), ("num-positives", opts.num_positives),
                        ("max-running", opts.max_running or 1), ("cpus", opts.cpus)):
        if value < 1:
            fail(f"--{name} must be a positive integer, got {value}")
    if not opts.seeds or not opts.tasks:
        fail("--seeds and --tasks need at least one value each")
    tasks = check_tasks(opts.tasks)
    try:
        extra = flag_groups(shlex.split(opts.extra))
    except ValueError as e:
        fail(f"--extra {opts.extra!r}: {e}")
    scripts = sorted({row.script for row in experiment.rows})
    for group in extra:
        if not any(takes(s, group[0]) for s in scripts):
            fail(f"--extra {group[0]}: no script of {opts.experiment} takes it ({', '.join(scripts)})")
        left_out = [s for s in scripts if not takes(s, group[0])]
        if left_out:
            print(f"note: {group[0]} goes to the runs of {', '.join(s for s in scripts if s not in left_out)}, not to "
                  f"those of {', '.join(left_out)}, which do not take it", file=sys.stderr)
    texts = task_texts(opts, tasks)
    check_texts(experiment, tasks, texts)

    rows = [row for row in experiment.rows if not opts.exp_names or row.exp_name in opts.exp_names]
    unknown = sorted(set(opts.exp_names) - {row.exp_name for row in experiment.rows})
    if unknown:
        fail(f"--exp-names {' '.join(unknown)}: not a row of {opts.experiment} "
             f"({', '.join(row.exp_name for row in experiment.rows)})")
    runs = []
    for task in tasks:
        for seed in opts.seeds:
            for row in rows:
                runs.append(make_run(opts, experiment, row, task, seed, texts.get(task, {}), extra))
    return runs


def make_run(opts, experiment, row, task, seed, texts: dict, extra: list) -> Run:
    def given(flag, *values):
        return [flag, *map(str, values)] if takes(row.script, flag) else []

    argv = [opts.python, row.script, *given("--task", task), *given("--seed", seed), *given("--exp-name", row.exp_name),
            *given("--total-timesteps", opts.budget), *given("--output-dir", opts.output_dir), *row.flags]
    run = Run(f"{task}__{row.exp_name}__{seed}", task, seed, argv, takes(row.script, "--resume"))
    if experiment.saves:
        run.writes = positives_file(opts, task, seed)
        argv += [experiment.saves[0], run.writes, experiment.saves[1], str(opts.num_positives)]
    if experiment.preloads:
        run.reads = positives_file(opts, task, seed)
        argv += ["--preload-positives", run.reads, "--num-preload", str(opts.num_positives)]
    for field, text in texts.items():
        argv += given("--" + field.replace("_", "-"), text)
    for group in extra:
        if takes(row.script, group[0]):
            argv += group
    return run


def skip_done(opts: Options, runs: list) -> list:
    """The runs left to do: finished ones skipped, interrupted ones resumed (here; a Slurm task looks again when it
    starts)."""
    left = []
    for run in runs:
        what = f"{run.task} {run.key.split('__')[1]} seed {run.seed}"
        if finished(opts.output_dir, dataclasses.asdict(run)):
            print(f"skip (done): {what}", file=sys.stderr)
            continue
        folder = interrupted(opts.output_dir, run.key) if run.resumable else None
        if folder is not None:
            if opts.slurm:
                print(f"resume: {what} from {folder} (or a newer one when its array task starts)", file=sys.stderr)
            else:
                print(f"resume: {what} from {folder}", file=sys.stderr)
                run.argv += ["--resume", str(folder)]
        left.append(run)
    return left


def missing_positives(runs: list) -> list:
    return sorted({run.reads for run in runs if run.reads and not Path(run.reads).is_file()})


# Here
def run_here(opts: Options, runs: list) -> int:
    missing = missing_positives(runs)
    if missing:
        more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
        fail(f"missing positives file(s) {', '.join(missing[:3])}{more}: run `benchmark/launch.py stage1` first, or "
             "point --positives at the folder that holds them", status=1)
    if any(run.writes for run in runs):
        Path(opts.positives).mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    if opts.workers > 1 and not env.get("OMP_NUM_THREADS"):
        # torch's default of one thread per core in each of N processes oversubscribes the machine
        env["OMP_NUM_THREADS"] = str(max(1, (os.cpu_count() or 1) // opts.workers))
        print(f"OMP_NUM_THREADS={env['OMP_NUM_THREADS']} for each of {opts.workers} parallel runs", flush=True)
    logs = Path(opts.output_dir) / "logs"

    def one(i: int) -> Optional[str]:
        run, line = runs[i], shlex.join(runs[i].argv)
        try:
            if opts.workers == 1:
                print(f"[{i + 1}/{len(runs)}] {line}", flush=True)
                status = subprocess.call(run.argv, env=env)
            else:
                logs.mkdir(parents=True, exist_ok=True)
                log = logs / f"{run.key}.log"
                print(f"[{i + 1}/{len(runs)}] {line}  (log: {log})", flush=True)
                with open(log, "w") as out:
                    status = subprocess.call(run.argv, env=env, stdout=out, stderr=subprocess.STDOUT)
        except OSError as e:
            status = f"{type(e).__name__}: {e}"
        return None if status == 0 else f"failed ({status}): {line}"

    with ThreadPoolExecutor(opts.workers) as pool:
        failures = [f for f in pool.map(one, range(len(runs))) if f]
    for line in failures:
        print(line, file=sys.stderr)
    if failures:
        print(f"{len(failures)} of {len(runs)} runs failed", file=sys.stderr)
        return 1
    print(f"all {len(runs)} runs done")
    return 0


# Stage 1's report
def report_positives(opts: Options) -> None:
    """One line per task/seed pair whose newest finished Stage-1 run saved fewer than --num-positives positive
    episodes (its summary.json's positives_saved) or that has no finished run, then a count."""
    exp_name = EXPERIMENTS["stage1"].rows[0].exp_name
    wanted, tasks = opts.num_positives, check_tasks(opts.tasks)
    short = unfinished = 0
    print(f"positive episodes saved per task/seed (wanted {wanted}; from "
          f"{opts.output_dir}/*__{exp_name}__*/summary.json):")
    for task in tasks:
        for seed in opts.seeds:
            done = [d for d in run_dirs(opts.output_dir, f"{task}__{exp_name}__{seed}")
                    if (d / "summary.json").is_file()]
            if not done:
                unfinished += 1
                print(f"  not finished: {task} seed {seed} (no summary.json)")
                continue
            summary = json.loads((done[-1] / "summary.json").read_text())
            saved, asked = summary.get("positives_saved"), summary.get("positives_asked")
            if saved is None or saved < wanted:
                short += 1
                got = "no positives_saved in its summary.json" if saved is None else f"{saved} of {wanted} saved"
                print(f"  short: {task} seed {seed}: {got} (asked {asked}; {done[-1]}, "
                      f"{positives_file(opts, task, seed)})")
    pairs = len(tasks) * len(opts.seeds)
    print(f"positives: {pairs - short - unfinished} of {pairs} task/seed pairs have {wanted}, {short} short, "
          f"{unfinished} not finished")
    if short or unfinished:
        print(f"Tables II-VII preload {wanted} per task and seed: run these pairs again (--tasks, --seeds; a larger "
              "--budget for the short ones)")


# Slurm
def slurm_script(opts: Options, n: int, job_file: Path) -> str:
    slurm_dir = Path(opts.output_dir).resolve() / "slurm"
    throttle = f"%{opts.max_running}" if opts.max_running else ""
    lines = ["#!/bin/bash", f"#SBATCH --job-name=fudrl-{opts.experiment}", f"#SBATCH --array=0-{n - 1}{throttle}",
             "#SBATCH --ntasks=1", f"#SBATCH --cpus-per-task={opts.cpus}", f"#SBATCH --mem={opts.mem}",
             f"#SBATCH --time={opts.time}"]
    if opts.gpus_per_task > 0:
        lines.append(f"#SBATCH --gpus-per-task={opts.gpus_per_task}")
    if opts.partition:
        lines.append(f"#SBATCH --partition={opts.partition}")
    lines += [f"#SBATCH --output={slurm_dir}/%x_%A_%a.out", "#SBATCH --open-mode=append", "#SBATCH --requeue",
              f"#SBATCH --signal=B:TERM@{opts.signal_lead}", f"#SBATCH --chdir={ROOT}",
              "# Each array task runs one run of the job file (launch.py array-task): it passes the time limit's",
              "# SIGTERM on to the run, which writes its checkpoint, then requeues itself; restarted, it resumes.",
              'export OMP_NUM_THREADS="${OMP_NUM_THREADS:-${SLURM_CPUS_PER_TASK:-1}}"',
              f"exec {shlex.quote(sys.executable)} benchmark/launch.py array-task {shlex.quote(str(job_file))}"]
    return "\n".join(lines) + "\n"


def squeue(*args) -> list:
    out = subprocess.run(["squeue", "-h", *args], capture_output=True, text=True)
    return out.stdout.splitlines() if out.returncode == 0 else []


def queued_writers() -> dict:
    """{positives file: array job id} of this user's queued or running job arrays that write positives files,
    found through the job files next to their job scripts."""
    writers = {}
    for line in squeue("--me", "-o", "%F|%o"):
        job_id, _, command = line.partition("|")
        job_file = Path(command).with_suffix(".json")
        if command.endswith(".sbatch") and job_file.is_file():
            for run in json.loads(job_file.read_text())["runs"]:
                if run["writes"]:
                    writers[str(Path(run["writes"]).resolve())] = job_id
    return writers


def submit(opts: Options, runs: list) -> int:
    after = set()
    missing = missing_positives(runs)
    if missing:
        writers = queued_writers()
        orphans = [f for f in missing if str(Path(f).resolve()) not in writers]
        if orphans:
            fail(f"missing positives file {orphans[0]}{f' and {len(orphans) - 1} more' if len(orphans) > 1 else ''}, "
                 "and no queued or running job of yours writes it: submit `benchmark/launch.py stage1 --slurm` first "
                 "(this submission then waits for it), or point --positives at the folder that holds them", status=1)
        after = {writers[str(Path(f).resolve())] for f in missing}
    slurm_dir = Path(opts.output_dir).resolve() / "slurm"
    slurm_dir.mkdir(parents=True, exist_ok=True)
    stem = slurm_dir / f"{opts.experiment}_{time.strftime('%Y%m%d-%H%M%S')}_{os.getpid()}"
    job_file, script = stem.with_suffix(".json"), stem.with_suffix(".sbatch")
    job = {"experiment": opts.experiment, "output_dir": opts.output_dir, "submitted_at": int(time.time()),
           "skip_done": opts.skip_done, "after": sorted(after), "num_positives": opts.num_positives,
           "runs": [dataclasses.asdict(run) for run in runs]}
    job_file.write_text(json.dumps(job, indent=1))
    script.write_text(slurm_script(opts, len(runs), job_file))
    command = ["sbatch", "--parsable", *([f"--dependency=afterany:{':'.join(sorted(after))}"] if after else []),
               str(script)]
    try:
        out = subprocess.run(command, capture_output=True, text=True)
    except FileNotFoundError:
        fail("sbatch not found: --slurm needs Slurm's commands on PATH", status=1)
    if out.returncode != 0:
        fail(f"{shlex.join(command)} failed: {out.stderr.strip()}", status=1)
    job_id = out.stdout.strip().split(";")[0]
    throttle = f", at most {opts.max_running} at once" if opts.max_running else ""
    waits = f", after job(s) {', '.join(sorted(after))} (Stage 1: its positives files)" if after else ""
    print(f"submitted job {job_id}: {opts.experiment}, {len(runs)} array tasks{throttle}{waits}")
    print(f"job script {script}, logs {slurm_dir}/fudrl-{opts.experiment}_{job_id}_*.out")
    print(f"progress: squeue -j {job_id}   (afterwards: sacct -j {job_id} -X)")
    return 0


# One array task of a submitted job file (the job script's command)
def array_task(job_file: str) -> int:
    job = json.loads(Path(job_file).read_text())
    index = int(os.environ["SLURM_ARRAY_TASK_ID"])
    run = job["runs"][index]
    restarts = int(os.environ.get("SLURM_RESTART_COUNT") or 0)
    since = 0 if job["skip_done"] else job["submitted_at"]
    if (restarts or job["skip_done"]) and finished(job["output_dir"], run, since):
        print(f"done already: {run['key']} (restart {restarts}): not run again", flush=True)
        return 0
    if run["reads"] and not Path(run["reads"]).is_file():
        after = f" (job {', '.join(job['after'])})" if job["after"] else ""
        print(f"error: {run['reads']} is missing: Stage 1 of {run['task']} seed {run['seed']}{after} came short of "
              f"{job['num_positives']} positive episodes or failed; nothing is trained without them", flush=True)
        return 1
    argv = list(run["argv"])
    if run["resumable"] and (restarts or job["skip_done"]):
        folder = interrupted(job["output_dir"], run["key"], since)
        if folder is not None:
            print(f"resume: {run['key']} from {folder} (restart {restarts})", flush=True)
            argv += ["--resume", str(folder)]
    print(shlex.join(argv), flush=True)

    proc = subprocess.Popen(argv)
    got_term = []

    def on_term(signum, frame):
        got_term.append(signum)
        print(f"SIGTERM: passing it on to the run (pid {proc.pid})", flush=True)
        proc.send_signal(signal.SIGTERM)

    signal.signal(signal.SIGTERM, on_term)
    status = proc.wait()
    status = 128 - status if status < 0 else status
    # Preempted (the run wrote its checkpoint and exited with 143 on the SIGTERM): requeue this array task. scancel
    # sends SIGTERM too, but a cancelled job is no longer RUNNING, and it stays cancelled.
    if got_term and status == 143:
        task = f"{os.environ.get('SLURM_ARRAY_JOB_ID')}_{index}"
        state = "".join(squeue("-j", task, "-o", "%T")).strip()
        if state in ("", "RUNNING"):
            print(f"requeue {task}: it resumes from its checkpoint when it starts again", flush=True)
            subprocess.run(["scontrol", "requeue", task])
        else:
            print(f"not requeued: job {task} is {state}", flush=True)
    return status


def join_extra(argv: list) -> list:
    """`--extra "--vlm x"` as `--extra=--vlm x`: tyro would read a value that starts with -- as a flag."""
    out, i = [], 0
    while i < len(argv):
        if argv[i] == "--extra" and i + 1 < len(argv):
            out.append(f"--extra={argv[i + 1]}")
            i += 2
        else:
            out.append(argv[i])
            i += 1
    return out


def main(argv: list = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["array-task"] and len(argv) == 2:
        return array_task(argv[1])
    argv = join_extra(argv)
    opts = tyro.cli(Options, args=argv, description=__doc__)
    os.chdir(ROOT)
    if opts.experiment == REPORT:
        report_positives(opts)
        return 0
    if opts.experiment not in EXPERIMENTS:
        fail(f"unknown experiment {opts.experiment!r}: one of {', '.join(EXPERIMENTS)}, or {REPORT}")
    runs = build_runs(opts)
    if opts.skip_done:
        runs = skip_done(opts, runs)
    if not runs:
        print("nothing to run: every run is done", file=sys.stderr)
        return 0
    if opts.dry_run:
        if opts.slurm:
            print(slurm_script(opts, len(runs), Path(opts.output_dir).resolve() / "slurm" / f"{opts.experiment}.json"),
                  end="")
            for i, run in enumerate(runs):
                print(f"# array task {i}: {shlex.join(run.argv)}")
        else:
            for run in runs:
                print(shlex.join(run.argv))
        return 0
    if opts.slurm:
        return submit(opts, runs)
    status = run_here(opts, runs)
    if EXPERIMENTS[opts.experiment].saves and opts.experiment == "stage1":
        print()
        report_positives(opts)
    return status


if __name__ == "__main__":
    sys.exit(main())
