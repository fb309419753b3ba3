"""Run an experiment of the paper's Section V (benchmark/experiments.py): here, or as one Slurm job array.

    python benchmark/launch.py table3 --dry-run                        # print the 120 commands
    python benchmark/launch.py stage1 --workers 4                      # 4 runs at once on this machine
    python benchmark/launch.py stage1 --slurm --max-running 20         # one job array, at most 20 tasks at once
    python benchmark/launch.py table3 --slurm                          # waits for the queued Stage 1 by itself
    python benchmark/launch.py table3 --skip-done                      # skip finished runs, resume interrupted ones
    python benchmark/launch.py positives                               # Stage 1's pairs short of 50, what to run

Each run is `PYTHON SCRIPT --task T --seed S --exp-name E --total-timesteps BUDGET --output-dir OUTPUT_DIR`, the
row's flags, the Stage-1 / Stage-2 positives flags, the task's texts and --extra. A flag is given only to the
scripts whose Args take it (read from the imported script, inherited fields included); a flag of --extra that no
script of the experiment takes, or that the launcher sets itself, stops the launcher before anything starts.
With --slurm, a run that a job of yours has queued or running already is left out, and a Stage-2 table waits for
every queued or running job that writes one of its positives files.
"""
import dataclasses
import importlib.util
import json
import os
import re
import shlex
import shutil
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
MAX_REQUEUES = 10
# Flags of the runs that the launcher sets itself (finished runs, --skip-done and a requeued task's resume look for
# the run folders and positives files they name), and the launcher's option for each.
OWN_FLAGS = {"--task": "--tasks", "--seed": "--seeds", "--exp-name": "--exp-names (the experiment's rows)",
             "--output-dir": "--output-dir", "--resume": "--skip-done", "--save-positives": "--positives",
             "--out": "--positives", "--preload-positives": "--positives", "--stop-after-successes": "--num-positives",
             "--episodes": "--num-positives", "--num-preload": "--num-positives"}
# sbatch options that the job script sets itself (None) or that have an option of their own here
OWN_SBATCH = {"array": None, "job-name": None, "output": None, "error": None, "open-mode": None, "requeue": None,
              "no-requeue": None, "signal": "--signal-lead", "chdir": None, "ntasks": None, "dependency": None,
              "cpus-per-task": "--cpus", "mem": "--mem", "time": "--time", "partition": "--partition",
              "gpus-per-task": "--gpus-per-task", "gpus": "--gpus-per-task", "mem-per-cpu": "--mem",
              "mem-per-gpu": "--mem", "nodes": None, "ntasks-per-node": None, "account": "--account", "qos": "--qos",
              "constraint": "--constraint"}


@dataclass
class Options:
    experiment: tyro.conf.Positional[str]
    """stage1, stage1-expert, table1 ... table7 (benchmark/experiments.py), or `positives`: the Stage-1 task/seed
    pairs that saved fewer than --num-positives positive episodes, and the command that completes each"""
    dry_run: bool = False
    """print the commands (with --slurm: the job script, the job file and the sbatch call with its dependency) and
    run nothing"""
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
    """folder of the positives files {task}__{seed}.npz: Stage 1 writes them, Tables II-VII preload them (relative
    paths are relative to the repository root)"""
    num_positives: int = PAPER_POSITIVES
    """positive episodes per task and seed: Stage 1 stops after this many, Tables II-VII preload this many"""
    extra: str = ""
    """flags for the scripts, split as a shell splits them ("--vlm random:tiny --goal-text 'open a door'"), put last
    (so they win); each goes to the scripts that take it. Not the flags the launcher sets (--task, --seed,
    --exp-name, --output-dir, --resume, the positives flags): its own options set those"""
    goal_texts: tuple[str, ...] = ()
    """per-task goal texts l_g, TASK=TEXT, for tasks outside the paper (each goes to that task's runs)"""
    baseline_texts: tuple[str, ...] = ()
    """per-task baseline texts l_b, TASK=TEXT"""
    texts_file: Optional[str] = None
    """JSON file of per-task texts, relative to the current folder: {"door-close": {"goal_text": "close a door",
    "baseline_text": "open door"}}"""
    python: str = sys.executable
    """interpreter of the runs, here and on Slurm: the launcher's own (the default shown) unless given. The array task
    that starts a run on Slurm is always the launcher's own"""
    skip_done: bool = False
    """skip runs with a summary.json; resume interrupted ones (checkpoint.pt, no summary.json; the newest)"""
    slurm: bool = False
    """submit one Slurm job array, one array task per run (runs that a job of yours has queued or running are left
    out)"""
    max_running: Optional[int] = None
    """Slurm: at most this many array tasks of the submission run at once (--array=0-N%K)"""
    gpus_per_task: str = "1"
    """Slurm: GPUs per task, N or TYPE:N (a40:1); 0: none. Slurm gives a task whole GPUs: the authors' two runs per
    GPU need the cluster's GPU sharing (--sbatch gres=shard:1 with --gpus-per-task 0, where it has it)"""
    cpus: int = 4
    """Slurm: --cpus-per-task"""
    mem: str = "8G"
    """Slurm: --mem. A run's process measured 3.4 GB (on a CPU, LIV's RN50 tower), plus its 1.2 GB replay buffer
    (LIV's 500k float16 embeddings; on the GPU where there is one) and a checkpoint of about 1.4 GB that passes
    through host memory when written or read: about 6 GB in all"""
    time: str = "12:00:00"
    """Slurm: --time of a task, not of a run: a run that needs longer checkpoints at the limit, requeues and resumes.
    A 500k-step run at 15.3 steps/s (docs/throughput.md: FuRL, RN50, fast rendering, on a CPU) takes 9.1 h, plus a
    third; the authors' GPU runs took 5-7 h. A limit above the partition's stops the submission"""
    partition: Optional[str] = None
    """Slurm: --partition (None: the cluster's default)"""
    account: Optional[str] = None
    """Slurm: --account to charge"""
    qos: Optional[str] = None
    """Slurm: --qos"""
    constraint: Optional[str] = None
    """Slurm: --constraint on the nodes' features (a GPU type some clusters name this way)"""
    sbatch: tyro.conf.UseAppendAction[tuple[str, ...]] = ()
    """Slurm: another sbatch option as KEY=VALUE or KEY, one #SBATCH line each (--sbatch mail-type=END --sbatch
    exclusive). SBATCH_* variables of your environment reach sbatch too, and win over the job script's lines"""
    setup: Optional[str] = None
    """Slurm: a shell line each task runs before its run, in the job's shell ("module load cuda/12.1 && source
    .venv/bin/activate"); its failure ends the task"""
    signal_lead: int = 300
    """Slurm: seconds before the time limit at which the task gets SIGTERM, writes its checkpoint and requeues (at
    most half of --time)"""
    max_requeues: int = MAX_REQUEUES
    """Slurm: a task requeues itself at most this many times (its SLURM_RESTART_COUNT), then ends failed with its
    checkpoint: 10 limits of 12 h cover a run at the slowest speed measured (2.3 steps/s, 60 h) twice"""

@dataclass
class PlannedRun:
    """One run of a table, as the kit submits it: its key, its command and the positives files it writes or reads."""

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
RUN_SUFFIX = re.compile(r"(\d+)(?:_(\d+))?")  # {unix time}, or {unix time}_{n} for the n-th run started that second


def run_dirs(output_dir: str, key: str, since: int = 0) -> list:
    """The run folders OUTPUT_DIR/KEY__{unix time}[_{n}] started at `since` or later, oldest first."""
    found = []
    for path in Path(output_dir).glob(f"{key}__*"):
        match = RUN_SUFFIX.fullmatch(path.name[len(key) + 2:])
        if match and path.is_dir() and int(match[1]) >= since:
            found.append((int(match[1]), int(match[2] or 0), path))
    return [path for *_, path in sorted(found)]


def finished(output_dir: str, run: dict, since: int = 0) -> bool:
    if not run["resumable"]:
        return bool(run["writes"]) and Path(run["writes"]).is_file()
    return any((d / "summary.json").is_file() for d in run_dirs(output_dir, run["key"], since))


def interrupted(output_dir: str, key: str, since: int = 0) -> Optional[Path]:
    """The newest run folder with checkpoint.pt and no summary.json."""
    dirs = [d for d in run_dirs(output_dir, key, since)
            if (d / "checkpoint.pt").is_file() and not (d / "summary.json").is_file()]
    return dirs[-1] if dirs else None


# Slurm's quantities
def slurm_seconds(value: str) -> Optional[int]:
    """Seconds of a Slurm time: MINUTES, MINUTES:SECONDS, HOURS:MINUTES:SECONDS, DAYS-HOURS[:MINUTES[:SECONDS]];
    None for anything else (sinfo's `infinite`)."""
    match = re.fullmatch(r"(?:(\d+)-)?(\d+)(?::(\d+))?(?::(\d+))?", value.strip())
    if not match:
        return None
    days, a, b, c = (int(x) if x is not None else None for x in match.groups())
    if days is not None:
        return days * 86400 + a * 3600 + (b or 0) * 60 + (c or 0)
    if b is None:
        return a * 60
    return a * 60 + b if c is None else a * 3600 + b * 60 + c


def slurm_megabytes(value: str) -> Optional[int]:
    """Megabytes of a Slurm memory size (N, NK, NM, NG, NT; no unit: megabytes); None for anything else."""
    match = re.fullmatch(r"(\d+)([KMGT]?)", value.strip(), re.IGNORECASE)
    if not match:
        return None
    scale = {"K": 1 / 1024, "": 1, "M": 1, "G": 1024, "T": 1024 ** 2}[match[2].upper()]
    return int(int(match[1]) * scale)


def check_slurm_options(opts: Options) -> None:
    """The job script's options, each one line before anything is submitted."""
    limit = slurm_seconds(opts.time)
    if not limit:
        fail(f"--time {opts.time!r}: not a Slurm time limit above 0 (MINUTES, HOURS:MINUTES:SECONDS, "
             "DAYS-HOURS:MINUTES:SECONDS)")
    if slurm_megabytes(opts.mem) is None:
        fail(f"--mem {opts.mem!r}: not a Slurm memory size (8G, 8000M, 8000)")
    if not re.fullmatch(r"(?:[A-Za-z0-9_.-]+:)?\d+", opts.gpus_per_task):
        fail(f"--gpus-per-task {opts.gpus_per_task!r}: not N or TYPE:N (1, a40:1)")
    if opts.signal_lead < 1 or opts.signal_lead > min(limit // 2, 65535):
        fail(f"--signal-lead {opts.signal_lead}: between 1 and half of --time {opts.time} ({limit // 2} s): a task "
             "signalled sooner after its start than the lead before its limit would spend its time stopping, and "
             "requeue again and again")
    if opts.max_requeues < 0:
        fail(f"--max-requeues must be 0 or more, got {opts.max_requeues}")
    for item in opts.sbatch:
        key, _, value = item.lstrip("-").partition("=")
        if not re.fullmatch(r"[a-z][a-z0-9-]*", key) or re.search(r"\s", value):
            fail(f"--sbatch {item!r}: not KEY=VALUE or KEY (an sbatch long option without its dashes, a value "
                 "without spaces)")
        if key in OWN_SBATCH:
            own = OWN_SBATCH[key]
            fail(f"--sbatch {item!r}: " + (f"give it with {own}" if own else "the job script sets it itself"))
    if opts.setup is not None and ("\n" in opts.setup or not opts.setup.strip()):
        fail("--setup takes one shell line")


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


def check_once(name: str, given: tuple, values: list) -> None:
    """Each task and seed at most once: a second one would be the same run again."""
    twice = [v for i, v in enumerate(values) if v in values[:i]]
    if twice:
        fail(f"--{name} {' '.join(map(str, given))}: {twice[0]} is given twice (each run would run twice)")


def flag_name(flag: str) -> str:
    """`--output_dir=x` as `--output-dir`."""
    return "--" + flag.removeprefix("--").split("=", 1)[0].replace("_", "-")


def build_runs(opts: Options) -> list:
    experiment = EXPERIMENTS[opts.experiment]
    for name, value in (("workers", opts.workers), ("budget", opts.budget), ("num-positives", opts.num_positives),
                        ("max-running", opts.max_running or 1), ("cpus", opts.cpus)):
        if value < 1:
            fail(f"--{name} must be a positive integer, got {value}")
    if not opts.seeds or not opts.tasks:
        fail("--seeds and --tasks need at least one value each")
    tasks = check_tasks(opts.tasks)
    check_once("tasks", opts.tasks, tasks)
    check_once("seeds", opts.seeds, list(opts.seeds))
    check_slurm_options(opts)
    try:
        extra = flag_groups(shlex.split(opts.extra))
    except ValueError as e:
        fail(f"--extra {opts.extra!r}: {e}")
    scripts = sorted({row.script for row in experiment.rows})
    for group in extra:
        if not any(takes(s, group[0]) for s in scripts):
            fail(f"--extra {group[0]}: no script of {opts.experiment} takes it ({', '.join(scripts)})")
        if flag_name(group[0]) in OWN_FLAGS:
            fail(f"--extra {group[0]}: the launcher sets it for each run (finished runs, --skip-done and requeues "
                 f"look where it points): give {OWN_FLAGS[flag_name(group[0])]} instead")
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
def make_run(opts, experiment, row, task, seed, texts: dict, extra: list) -> PlannedRun:
    def given(flag, *values):
        return [flag, *map(str, values)] if takes(row.script, flag) else []

    argv = [opts.python, row.script, *given("--task", task), *given("--seed", seed), *given("--exp-name", row.exp_name),
            *given("--total-timesteps", opts.budget), *given("--output-dir", opts.output_dir), *row.flags]
    run = PlannedRun(f"{task}__{row.exp_name}__{seed}", task, seed, argv, takes(row.script, "--resume"))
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


def described(run: PlannedRun) -> str:
    """`push sac seed 0`."""
    task, exp_name, seed = run.key.split("__")
    return f"{task} {exp_name} seed {seed}"


def skip_done(opts: Options, runs: list) -> list:
    """The runs left to do: finished ones skipped, interrupted ones resumed (here; a Slurm task looks again when it
    starts)."""
    left = []
    for run in runs:
        if finished(opts.output_dir, dataclasses.asdict(run)):
            print(f"skip (done): {described(run)}", file=sys.stderr)
            continue
        folder = interrupted(opts.output_dir, run.key) if run.resumable else None
        if folder is not None:
            if opts.slurm:
                print(f"resume: {described(run)} from {folder} (or a newer one when its array task starts)",
                      file=sys.stderr)
            else:
                print(f"resume: {described(run)} from {folder}", file=sys.stderr)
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
             "point --positives at the folder that holds them (`benchmark/launch.py positives`: the pairs Stage 1 "
             "left short, and how to complete them)", status=1)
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
def as_flags(script: str, args: dict) -> list:
    """The flags that start `script` with the arguments `args` (a summary.json's): those that differ from its
    defaults."""
    defaults = {f.name: f.default for f in dataclasses.fields(script_module(script).Args)}
    words = []
    for name in script_fields(script):
        if name not in args or args[name] == defaults.get(name):
            continue
        flag, value = "--" + name.replace("_", "-"), args[name]
        if isinstance(value, bool):
            words.append(flag if value else "--no-" + flag[2:])
        else:
            words += [flag, str(value)]
    return words


def completing_command(opts: Options, run_dir: Path, summary: dict) -> str:
    """The command that completes a short Stage-1 pair: its run continued with twice its budget from the checkpoint
    Stage 1 keeps, or, where none is left, started again with that budget, replacing its positives file."""
    script = EXPERIMENTS["stage1"].rows[0].script
    args = summary.get("args") or {}
    budget = args.get("total_timesteps") or opts.budget
    more = 2 * budget
    if more == script_module(script).Args.total_timesteps:
        more = 3 * budget  # never the script's default, which a resume may read as "not given"
    if (run_dir / "checkpoint.pt").is_file():
        return shlex.join([opts.python, script, "--resume", str(run_dir), "--total-timesteps", str(more)])
    return shlex.join([opts.python, script, *as_flags(script, {**args, "total_timesteps": more, "overwrite": True,
                                                               "resume": None})])


def report_positives(opts: Options) -> None:
    """One line per task/seed pair whose newest finished Stage-1 run saved fewer than --num-positives positive
    episodes (its summary.json's positives_saved) or that has no finished run, then a count and, for each short
    pair, the command that completes it."""
    exp_name = EXPERIMENTS["stage1"].rows[0].exp_name
    wanted, tasks = opts.num_positives, check_tasks(opts.tasks)
    unfinished, commands = 0, []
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
                got = "no positives_saved in its summary.json" if saved is None else f"{saved} of {wanted} saved"
                print(f"  short: {task} seed {seed}: {got} (asked {asked}; {done[-1]}, "
                      f"{positives_file(opts, task, seed)})")
                commands.append(completing_command(opts, done[-1], summary))
    pairs, short = len(tasks) * len(opts.seeds), len(commands)
    print(f"positives: {pairs - short - unfinished} of {pairs} task/seed pairs have {wanted}, {short} short, "
          f"{unfinished} not finished")
    if short:
        print(f"Tables II-VII preload {wanted} per task and seed. To complete the short pairs, run from the "
              f"repository root ({ROOT}) (each continues its run with twice the budget from the checkpoint.pt Stage 1 "
              "keeps; without one, it starts the pair again and replaces its positives file):")
        for command in commands:
            print(f"    {command}")
    if unfinished:
        print("The pairs not finished: `benchmark/launch.py stage1 --skip-done` with the options they were started "
              "with resumes the interrupted ones and starts the others.")


# Slurm
def slurm_script(opts: Options, n: int, job_file: Path) -> str:
    slurm_dir = Path(opts.output_dir).resolve() / "slurm"
    throttle = f"%{opts.max_running}" if opts.max_running else ""
    lines = ["#!/bin/bash", f"#SBATCH --job-name=fudrl-{opts.experiment}", f"#SBATCH --array=0-{n - 1}{throttle}",
             "#SBATCH --ntasks=1", f"#SBATCH --cpus-per-task={opts.cpus}", f"#SBATCH --mem={opts.mem}",
             f"#SBATCH --time={opts.time}"]
    if int(opts.gpus_per_task.rpartition(":")[2]) > 0:
        lines.append(f"#SBATCH --gpus-per-task={opts.gpus_per_task}")
    for option in ("partition", "account", "qos", "constraint"):
        if getattr(opts, option):
            lines.append(f"#SBATCH --{option}={getattr(opts, option)}")
    lines += [f"#SBATCH --{item.lstrip('-')}" for item in opts.sbatch]
    lines += [f"#SBATCH --output={slurm_dir}/%x_%A_%a.out", "#SBATCH --open-mode=append", "#SBATCH --requeue",
              f"#SBATCH --signal=B:TERM@{opts.signal_lead}", f"#SBATCH --chdir={ROOT}",
              "# Each array task runs one run of the job file (launch.py array-task): it passes the time limit's",
              "# SIGTERM on to the run, which writes its checkpoint, then requeues itself; restarted, it resumes.",
              'export OMP_NUM_THREADS="${OMP_NUM_THREADS:-${SLURM_CPUS_PER_TASK:-1}}"']
    if opts.setup:
        failed = 'status=$?; echo "error: the --setup line failed (exit status $status)"; exit 1'
        lines += ["# --setup", f"{{ {opts.setup}", f"}} || {{ {failed}; }}"]
    lines.append(f"exec {shlex.quote(sys.executable)} benchmark/launch.py array-task {shlex.quote(str(job_file))}")
    return "\n".join(lines) + "\n"


def slurm_command(command: list, dry_run: bool) -> Optional[list]:
    """The output lines of a Slurm command; a failure (an unreachable controller, ...) is one error line. None: not
    on PATH, in a dry run (which then does not look at the cluster)."""
    if shutil.which(command[0]) is None:
        if dry_run:
            return None
        fail(f"{command[0]} not found: --slurm needs Slurm's commands (sbatch, squeue, sinfo) on PATH", status=1)
    out = subprocess.run(command, capture_output=True, text=True)
    if out.returncode != 0:
        why = " ".join(out.stderr.split()) or f"exit status {out.returncode}"
        fail(f"{shlex.join(command)} failed: {why}", status=1)
    return out.stdout.splitlines()


def launcher_job(path: Path) -> Optional[dict]:
    """The job file of a job array this launcher submitted; None for anything else (another program's job)."""
    try:
        job = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    runs = job.get("runs") if isinstance(job, dict) else None
    if not isinstance(job, dict) or not isinstance(job.get("output_dir"), str) or not isinstance(runs, list) or \
            not all(isinstance(r, dict) and {"key", "argv", "resumable", "writes", "reads"} <= set(r) for r in runs):
        return None
    return job


@dataclass
class Queued:
    task: str  # JOB_INDEX
    job: str  # the array job's id
    state: str  # squeue's: PENDING, RUNNING, ...
    run: dict  # its run in the job file
    output_dir: Path  # the job's OUTPUT_DIR, resolved


def queued_runs(dry_run: bool) -> Optional[list]:
    """The runs of this user's queued or running array tasks that this launcher submitted, one per task (`squeue
    -r`), found through the job file next to each job script. None: no squeue, in a dry run."""
    lines = slurm_command(["squeue", "--me", "-h", "-r", "-o", "%F|%K|%T|%o"], dry_run)
    if lines is None:
        return None
    found, jobs = [], {}
    for line in lines:
        job_id, index, state, command = (line.split("|", 3) + ["", "", ""])[:4]
        if not command.endswith(".sbatch") or not index.isdigit():
            continue
        path = Path(command).with_suffix(".json")
        if path not in jobs:
            jobs[path] = launcher_job(path)
        job = jobs[path]
        if job is not None and int(index) < len(job["runs"]):
            found.append(Queued(f"{job_id}_{index}", job_id, state, job["runs"][int(index)],
                                (ROOT / job["output_dir"]).resolve()))
    return found


def leave_out_queued(opts: Options, runs: list, queue: list) -> list:
    """The runs that no queued or running task of yours runs already (the same run folder key in the same
    OUTPUT_DIR, or the same positives file written)."""
    output_dir = (ROOT / opts.output_dir).resolve()
    live = {(q.output_dir, q.run["key"]): q for q in queue}
    writing = {str(Path(q.run["writes"]).resolve()): q for q in queue if q.run["writes"]}
    left = []
    for run in runs:
        q = live.get((output_dir, run.key)) or (run.writes and writing.get(str(Path(run.writes).resolve())))
        if q:
            print(f"skip (queued): {described(run)}: job {q.task} is {q.state}", file=sys.stderr)
        else:
            left.append(run)
    return left


def dependencies(runs: list, queue: Optional[list], dry_run: bool) -> set:
    """The jobs a submission waits for: every queued or running job that writes a positives file it reads, whether
    that file is there yet or not (Stage 1 rewrites its file after each success). A file that is missing and that no
    job writes stops the submission."""
    writers = {}
    for q in queue or ():
        if q.run["writes"]:
            writers.setdefault(str(Path(q.run["writes"]).resolve()), set()).add(q.job)
    reads = {str(Path(run.reads).resolve()): run.reads for run in runs if run.reads}
    orphans = sorted(given for path, given in reads.items() if path not in writers and not Path(path).is_file())
    if orphans and queue is not None:
        more = f" and {len(orphans) - 1} more" if len(orphans) > 1 else ""
        message = (f"missing positives file {orphans[0]}{more}, and no queued or running job of yours writes it: "
                   "submit `benchmark/launch.py stage1 --slurm` first (this submission then waits for it), or point "
                   "--positives at the folder that holds them (`benchmark/launch.py positives`: the pairs Stage 1 "
                   "left short)")
        if not dry_run:
            fail(message, status=1)
        print(f"note: {message}; the submission would stop here", file=sys.stderr)
    return {job for path in reads if path in writers for job in writers[path]}


def check_partition(opts: Options, dry_run: bool) -> None:
    """A task over its partition's time limit or largest node's memory pends forever: one error line instead."""
    lines = slurm_command(["sinfo", "-h", "-o", "%P|%l|%m"], dry_run)
    if lines is None:
        return
    limits, default = {}, None
    for line in lines:
        name, limit, memory = (line.split("|") + ["", ""])[:3]
        if name.endswith("*"):
            name = default = name[:-1]
        entry = limits.setdefault(name, [limit, 0])
        if memory.rstrip("+").isdigit():
            entry[1] = max(entry[1], int(memory.rstrip("+")))
    wanted = opts.partition or os.environ.get("SBATCH_PARTITION") or default
    if not wanted:
        return  # no default partition: sbatch says so
    seconds, megabytes, reasons = slurm_seconds(opts.time), slurm_megabytes(opts.mem), []
    for name in wanted.split(","):
        if name not in limits:
            fail(f"--partition {wanted}: no partition {name!r} on this cluster (sinfo lists {', '.join(limits)})",
                 status=1)
        limit, memory = limits[name]
        if slurm_seconds(limit) is not None and seconds > slurm_seconds(limit):
            reasons.append(f"--time {opts.time} is over partition {name}'s limit of {limit}: give --time {limit} or "
                           "less (a longer run checkpoints and requeues at the limit)")
        elif megabytes and memory and megabytes > memory:
            reasons.append(f"--mem {opts.mem} is more than the {memory} MB of partition {name}'s largest node")
        else:
            return
    fail(f"{reasons[0]}; the tasks would pend forever", status=1)


def job_stem(slurm_dir: Path, experiment: str, create: bool) -> Path:
    """SLURM_DIR/{experiment}_{date-time}_{pid}[_{n}]: a name no other submission has (`create`: taken, by
    creating its job file)."""
    stem = f"{experiment}_{time.strftime('%Y%m%d-%H%M%S')}_{os.getpid()}"
    for n in range(1000):
        path = slurm_dir / (stem if n == 0 else f"{stem}_{n}")
        try:
            if create:
                path.with_suffix(".json").touch(exist_ok=False)
            elif path.with_suffix(".json").exists():
                continue
            return path
        except FileExistsError:
            continue
    fail(f"no free job file name {stem}_N.json in {slurm_dir}", status=1)


def submit(opts: Options, runs: list, after: set) -> int:
    slurm_dir = Path(opts.output_dir).resolve() / "slurm"
    if not opts.dry_run:
        slurm_dir.mkdir(parents=True, exist_ok=True)
    stem = job_stem(slurm_dir, opts.experiment, create=not opts.dry_run)
    job_file, script = stem.with_suffix(".json"), stem.with_suffix(".sbatch")
    command = ["sbatch", "--parsable", *([f"--dependency=afterany:{':'.join(sorted(after))}"] if after else []),
               str(script)]
    if opts.dry_run:
        print(slurm_script(opts, len(runs), job_file), end="")
        print(f"# job file {job_file} (the runs' commands; written when submitted)")
        print(f"# {shlex.join(command)}")
        for i, run in enumerate(runs):
            print(f"# array task {i}: {shlex.join(run.argv)}")
        return 0
    job = {"experiment": opts.experiment, "output_dir": opts.output_dir, "submitted_at": int(time.time()),
           "skip_done": opts.skip_done, "after": sorted(after), "num_positives": opts.num_positives,
           "max_requeues": opts.max_requeues, "runs": [dataclasses.asdict(run) for run in runs]}
    job_file.write_text(json.dumps(job, indent=1))
    script.write_text(slurm_script(opts, len(runs), job_file))
    try:
        out = subprocess.run(command, capture_output=True, text=True)
    except FileNotFoundError:
        fail("sbatch not found: --slurm needs Slurm's commands on PATH", status=1)
    if out.returncode != 0:
        fail(f"{shlex.join(command)} failed: {' '.join(out.stderr.split())}", status=1)
    job_id = out.stdout.strip().split(";")[0]
    throttle = f", at most {opts.max_running} at once" if opts.max_running else ""
    waits = f", after job(s) {', '.join(sorted(after))} (Stage 1: its positives files)" if after else ""
    print(f"submitted job {job_id}: {opts.experiment}, {len(runs)} array tasks{throttle}{waits}")
    print(f"job script {script}, logs {slurm_dir}/fudrl-{opts.experiment}_{job_id}_*.out")
    print(f"progress: squeue -j {job_id}   (afterwards: sacct -j {job_id} -X)")
    return 0
# One array task of a submitted job file (the job script's command)
def array_task(job_file: str) -> int:
    index = os.environ.get("SLURM_ARRAY_TASK_ID", "")
    if not index.isdigit():
        fail("array-task runs one task of a job array that `benchmark/launch.py EXPERIMENT --slurm` submitted: "
             "SLURM_ARRAY_TASK_ID is not set (Slurm sets it)")
    job = launcher_job(Path(job_file))
    fields = ("submitted_at", "skip_done", "after", "num_positives")
    if job is None or not all(f in job for f in fields):
        fail(f"array-task {job_file}: not a job file of benchmark/launch.py (missing, unreadable or another format)")
    if int(index) >= len(job["runs"]):
        fail(f"array-task {job_file}: no run {index} (the file holds {len(job['runs'])})")
    index, run = int(index), job["runs"][int(index)]
    restarts = int(os.environ.get("SLURM_RESTART_COUNT") or 0)
    since = 0 if job["skip_done"] else job["submitted_at"]
    if (restarts or job["skip_done"]) and finished(job["output_dir"], run, since):
        print(f"done already: {run['key']} (restart {restarts}): not run again", flush=True)
        return 0
    if run["reads"] and not Path(run["reads"]).is_file():
        after = f" (job {', '.join(job['after'])})" if job["after"] else ""
        print(f"error: {run['reads']} is missing: Stage 1 of {run['task']} seed {run['seed']}{after} came short of "
              f"{job['num_positives']} positive episodes or failed; nothing is trained without them "
              "(`benchmark/launch.py positives` prints the command that completes the pair)", flush=True)
        return 1
    argv = list(run["argv"])
    folder = None
    if run["resumable"] and (restarts or job["skip_done"]):
        folder = interrupted(job["output_dir"], run["key"], since)
        if folder is not None:
            print(f"resume: {run['key']} from {folder} (restart {restarts})", flush=True)
            argv += ["--resume", str(folder)]
    if restarts and folder is None and run["resumable"] and run["writes"] and Path(run["writes"]).is_file():
        # stopped before its first checkpoint, after saving episodes: the file is this task's own, started again
        print(f"{run['writes']}: written by this task's earlier start, which left no checkpoint: replaced",
              flush=True)
        argv.append("--overwrite")
    print(shlex.join(argv), flush=True)

    proc, got_term = None, []

    def on_term(signum, frame):
        got_term.append(signum)
        if proc is not None:
            print(f"SIGTERM: passing it on to the run (pid {proc.pid})", flush=True)
            proc.send_signal(signal.SIGTERM)

    signal.signal(signal.SIGTERM, on_term)  # before the run starts, so that no signal is lost
    try:
        proc = subprocess.Popen(argv)
    except OSError as e:
        fail(f"cannot start the run: {argv[0]}: {e.strerror} (--python names the runs' interpreter)",
             status=127 if isinstance(e, FileNotFoundError) else 126)
    if got_term:
        proc.send_signal(signal.SIGTERM)
    status = proc.wait()
    status = 128 - status if status < 0 else status
    # Preempted (the run wrote its checkpoint and exited with 143 on the SIGTERM): requeue this array task. scancel
    # sends SIGTERM too, but a cancelled job is no longer RUNNING, and it stays cancelled.
    if got_term and status == 143:
        requeue(f"{os.environ.get('SLURM_ARRAY_JOB_ID')}_{index}", restarts, job.get("max_requeues", MAX_REQUEUES))
    return status


def requeue(task: str, restarts: int, cap: int) -> None:
    if restarts >= cap:
        print(f"not requeued: {task} has been requeued {restarts} times (--max-requeues {cap}); its checkpoint "
              "stays: submit the experiment again with --skip-done to resume it", flush=True)
        return
    out = subprocess.run(["squeue", "-h", "-j", task, "-o", "%T"], capture_output=True, text=True)
    state = out.stdout.strip() if out.returncode == 0 else ""
    if out.returncode != 0:
        print(f"squeue -j {task} failed ({' '.join(out.stderr.split())}): requeued as if RUNNING", flush=True)
    if state not in ("", "RUNNING"):
        print(f"not requeued: job {task} is {state}", flush=True)
        return
    print(f"requeue {task}: it resumes from its checkpoint when it starts again", flush=True)
    try:
        done = subprocess.run(["scontrol", "requeue", task], capture_output=True, text=True)
        why = " ".join(done.stderr.split()) or f"exit status {done.returncode}"
    except OSError as e:
        done, why = None, str(e)
    if done is None or done.returncode != 0:
        print(f"error: scontrol requeue {task} failed ({why}): the task ends here; its checkpoint stays: submit "
              "the experiment again with --skip-done to resume it", flush=True)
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
    if opts.texts_file:
        opts.texts_file = os.path.abspath(opts.texts_file)  # relative to where the command was typed
    os.chdir(ROOT)
    if opts.experiment == REPORT:
        report_positives(opts)
        return 0
    if opts.experiment not in EXPERIMENTS:
        fail(f"unknown experiment {opts.experiment!r}: one of {', '.join(EXPERIMENTS)}, or {REPORT}")
    runs = build_runs(opts)
    queue = queued_runs(opts.dry_run) if opts.slurm else None
    if opts.slurm and queue is None:
        print("note: squeue not found: the dry run leaves out no queued run and shows no dependency",
              file=sys.stderr)
    left = leave_out_queued(opts, runs, queue) if queue else runs
    queued = len(left) < len(runs)
    if opts.skip_done:
        left = skip_done(opts, left)
    if not left:
        print("nothing to run: every run is done" + (" or queued" if queued else ""), file=sys.stderr)
        return 0
    if opts.slurm:
        after = dependencies(left, queue, opts.dry_run)
        check_partition(opts, opts.dry_run)
        return submit(opts, left, after)
    if opts.dry_run:
        for run in left:
            print(shlex.join(run.argv))
        return 0
    if shutil.which(opts.python) is None:
        fail(f"--python {opts.python}: not found (the runs' interpreter)", status=1)
    status = run_here(opts, left)
    if EXPERIMENTS[opts.experiment].saves and opts.experiment == "stage1":
        print()
        report_positives(opts)
    return status


def cli() -> int:
    """main, with a closed stdout (`... --dry-run | head`) ending quietly."""
    try:
        status = main()
        sys.stdout.flush()
        return status
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # nothing left to flush at exit
        return 141  # as a process that SIGPIPE ends


if __name__ == "__main__":
    sys.exit(cli())
