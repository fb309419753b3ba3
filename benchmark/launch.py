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
import ast
import dataclasses
import json
import os
import shlex
import shutil
import subprocess
import sys
import threading
import typing
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Optional

import tyro

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from benchmark import slurm  # noqa: E402
from benchmark.slurm import MAX_REQUEUES  # noqa: E402
from benchmark.experiments import (EXPERIMENTS, PAPER_BUDGET, PAPER_POSITIVES, PAPER_SEEDS,  # noqa: E402
                                   PAPER_TASKS, Experiment)
from benchmark.run_folders import described, fail, finished, interrupted, run_dirs  # noqa: E402
from fudrl_utils.scripts import load_script  # noqa: E402

REPORT = "positives"  # the command that reports Stage 1's positives
TEXT_FIELDS = ("goal_text", "baseline_text")
# Flags of the runs that the launcher sets itself (finished runs, --skip-done and a requeued task's resume look for
# the run folders and positives files they name), and the launcher's option for each.
OWN_FLAGS = {"--task": "--tasks", "--seed": "--seeds", "--exp-name": "--exp-names (the experiment's rows)",
             "--output-dir": "--output-dir", "--resume": "--skip-done", "--save-positives": "--positives",
             "--out": "--positives", "--preload-positives": "--positives", "--stop-after-successes": "--num-positives",
             "--episodes": "--num-positives", "--num-preload": "--num-positives"}

def joined_help(cls):
    """Each field's docstring (the string under it in this file) as its --help text, its lines joined into sentences
    (tyro keeps a docstring's line breaks where the next line is indented)."""
    tree = ast.parse(Path(__file__).read_text())
    (body,) = [node.body for node in tree.body if isinstance(node, ast.ClassDef) and node.name == cls.__name__]
    for field, doc in zip(body, body[1:]):
        if isinstance(field, ast.AnnAssign) and isinstance(doc, ast.Expr) and isinstance(doc.value, ast.Constant):
            name = field.target.id
            # an empty tuple's default reads "(default: )" otherwise; an appended option's stays "(repeatable)"
            empty = isinstance(field.value, ast.Tuple) and not field.value.elts
            hint = "(default: none)" if empty and "UseAppendAction" not in ast.unparse(field.annotation) else None
            cls.__annotations__[name] = Annotated[cls.__annotations__[name], tyro.conf.arg(
                help=" ".join(doc.value.value.split()), help_behavior_hint=hint)]
    return cls


@joined_help
@dataclass
class Options:
    experiment: tyro.conf.Positional[Annotated[str, tyro.conf.arg(metavar="EXPERIMENT")]]
    """stage1, stage1-expert, table1 ... table7 (benchmark/experiments.py), or `positives`: the Stage-1 task/seed
    pairs that saved fewer than --num-positives positive episodes, and the command that completes each"""
    dry_run: bool = False
    """print the commands (with --slurm: the job script, the job file and the sbatch call with its dependency) and
    run nothing"""
    workers: int = 1
    """runs at once on this machine; with more than 1, each run's output goes to OUTPUT_DIR/logs/{run}.log and each
    gets OMP_NUM_THREADS = cores / workers (unless set)"""
    exp_names: tuple[str, ...] = ()
    """only the rows of the experiment with these exp names; every row when none is given"""
    seeds: tuple[int, ...] = PAPER_SEEDS
    """the seeds of each task's runs (the paper's four by default)"""
    tasks: tuple[str, ...] = PAPER_TASKS
    """any MetaWorld v3 task names, short or -v3"""
    budget: int = PAPER_BUDGET
    """env steps per run (--total-timesteps)"""
    output_dir: str = "runs"
    """parent folder of the run folders (a relative path is relative to the current folder, as report.py's --runs)"""
    positives: str = "positives"
    """folder of the positives files {task}__{seed}.npz: Stage 1 writes them, Tables II-VII preload them (a relative
    path is relative to the current folder)"""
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
    """Slurm: --mem, in Slurm's units (8G, 8GB, 8000M). A run's process measured 3.4 GB (on a CPU, LIV's RN50
    tower), plus its replay buffer of 1.2 GB in all (1.0 GB of it LIV's 500k float16 embeddings; on the GPU where
    there is one) and a checkpoint of about 1.4 GB (benchmark/checkpoint_size.py) that passes through host memory
    when written or read: about 6 GB in all"""
    time: str = "12:00:00"
    """Slurm: --time of a task, not of a run: a run that needs longer checkpoints at the limit, requeues and resumes.
    The authors' GPU runs took 5-7 h. On a CPU, at the default rendering the runs use, a 500k-step run takes 18-22
    h (docs/throughput.md: FuRL and FuD-RL with RN50 on a Xeon, 7.9 and 6.3 steps/s), so it requeues at least once.
    A limit above the partition's stops the submission"""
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
    """Slurm: seconds before the time limit at which the task gets its warning (SIGUSR1; Slurm may send it up to 60
    s sooner), passes SIGTERM on to the run, which writes its checkpoint, and requeues itself; at most half of
    --time"""
    max_requeues: int = MAX_REQUEUES
    """Slurm: a task requeues itself at most this many times (its SLURM_RESTART_COUNT, which counts Slurm's own
    requeues too), then ends with its checkpoint: 10 limits of 12 h cover twice a run at the slowest speed in
    docs/throughput.md (2.8 steps/s on a CPU, about 50 h)"""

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


# What a script takes: its Args fields, inherited ones included, less tyro's fixed and suppressed ones.
_SCRIPTS = {}


def script_module(script: str):
    if script not in _SCRIPTS:
        _SCRIPTS[script] = load_script(script, name="fudrl_bench_" + Path(script).stem)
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


# The runs of an experiment
def positives_file(opts: Options, task: str, seed: int) -> str:
    return str(Path(opts.positives) / f"{task}__{seed}.npz")


def check_tasks(tasks: tuple) -> list:
    short = [t.removesuffix("-v3") for t in tasks]
    others = [t for t in short if t not in PAPER_TASKS]
    if others:
        from fudrl_utils import errors, tasks

        try:
            for task in others:
                tasks.resolve_task(task)  # one error line for an unknown name
        except errors.UsageError:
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
                        ("max-running", 1 if opts.max_running is None else opts.max_running), ("cpus", opts.cpus)):
        if value < 1:
            fail(f"--{name} must be a positive integer, got {value}")
    if not opts.seeds or not opts.tasks:
        fail("--seeds and --tasks need at least one value each")
    tasks = check_tasks(opts.tasks)
    check_once("tasks", opts.tasks, tasks)
    check_once("seeds", opts.seeds, list(opts.seeds))
    slurm.check_slurm_options(opts)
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


def skip_done(opts: Options, runs: list) -> list:
    """The runs left to do: finished ones skipped, interrupted ones resumed (here; a Slurm task looks again when it
    starts)."""
    left = []
    for run in runs:
        if finished(opts.output_dir, dataclasses.asdict(run)):
            print(f"skip (done): {described(run.key)}", file=sys.stderr)
            continue
        folder = interrupted(opts.output_dir, run.key) if run.resumable else None
        if folder is not None:
            if opts.slurm:
                print(f"resume: {described(run.key)} from {folder} (or a newer one when its array task starts)",
                      file=sys.stderr)
            else:
                print(f"resume: {described(run.key)} from {folder}", file=sys.stderr)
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
    printing = threading.Lock()

    def one(i: int) -> Optional[str]:
        run, line = runs[i], shlex.join(runs[i].argv)
        try:
            if opts.workers == 1:
                print(f"[{i + 1}/{len(runs)}] {line}", flush=True)
                status = subprocess.call(run.argv, env=env)
            else:
                logs.mkdir(parents=True, exist_ok=True)
                log = logs / f"{run.key}.log"
                with printing:  # one whole line: the workers' threads print at once
                    print(f"[{i + 1}/{len(runs)}] {line}  (log: {log})", flush=True)
                with open(log, "a" if "--resume" in run.argv else "w") as out:  # a resumed run's log goes on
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


def typed_path(path: str) -> str:
    """A folder as typed, relative to where the command was typed (as report.py's --runs), for the launcher, which
    runs every command from the repository root: unchanged where it is absolute or typed at the root (the commands
    then read as typed), else made absolute."""
    if os.path.isabs(path) or Path.cwd().resolve() == ROOT:
        return path
    return os.path.abspath(path)


def main(argv: list = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["array-task"] and len(argv) == 2:
        return slurm.array_task(argv[1])
    argv = join_extra(argv)
    opts = tyro.cli(Options, args=argv, description=__doc__)
    if opts.texts_file:
        opts.texts_file = os.path.abspath(opts.texts_file)  # relative to where the command was typed
    opts.output_dir = typed_path(opts.output_dir)
    opts.positives = typed_path(opts.positives)
    os.chdir(ROOT)
    if opts.experiment == REPORT:
        report_positives(opts)
        return 0
    if opts.experiment not in EXPERIMENTS:
        fail(f"unknown experiment {opts.experiment!r}: one of {', '.join(EXPERIMENTS)}, or {REPORT}")
    runs = build_runs(opts)
    if opts.slurm:
        return slurm.submit_experiment(opts, runs, skip_done)
    left = runs
    if opts.skip_done:
        # a run that a Slurm task of yours has queued or running is that task's, its folder included
        queue = slurm.queued_runs(opts.dry_run, local=True)
        not_queued = slurm.leave_out_queued(opts.output_dir, runs, queue) if queue else runs
        left = skip_done(opts, not_queued)
        if not left:
            print("nothing to run: every run is done" + (" or queued" if len(not_queued) < len(runs) else ""),
                  file=sys.stderr)
            return 0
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
