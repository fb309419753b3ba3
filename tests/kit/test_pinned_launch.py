"""Behaviours of benchmark/launch.py that mutation testing (`make mutants`, setup.cfg) found unpinned, each worked out
by hand from the launcher's docstrings and benchmark/README.md: the local runs' environment, logs, printed lines and
failures, --skip-done's resume lines, the flags of --extra the launcher keeps for itself, Stage 1's positives report
and the command that completes a short pair, and the command line's exit status. No Slurm cluster and no training:
the runs here are `echo`, `sh -c` and `true`, or a stand-in for subprocess.call."""
import json
import os
import shlex
import stat
import sys
from pathlib import Path

import pytest

from conftest import ROOT, load_script
from test_launch import launch  # noqa: F401 (the fixture: the launcher's main in this process)

launch_module = load_script("benchmark/launch.py")
PlannedRun, Options = launch_module.PlannedRun, launch_module.Options


def run_of(key: str, argv: list, **fields) -> PlannedRun:
    task, _, seed = key.split("__")
    return PlannedRun(key, task, int(seed), list(argv), fields.pop("resumable", False), **fields)


def run_folder(root: Path, key: str, unix_time: int, *files: str) -> Path:
    folder = root / f"{key}__{unix_time}"
    folder.mkdir(parents=True)
    for name in files:
        (folder / name).write_text("x")
    return folder


# Local runs (run_here)
def test_parallel_runs_get_cores_over_workers_threads_each_unless_set(monkeypatch, capfd, tmp_path):
    """--workers N > 1 gives each run OMP_NUM_THREADS = cores // N, at least 1, and says so once; a value set in the
    environment is kept; a single worker leaves the environment alone. By hand: 8 cores / 2 workers = 4; 2 cores /
    3 workers = 0, raised to 1; the user's 3 stays 3. Each run's stdout and stderr both go to its log
    OUTPUT_DIR/logs/{key}.log (here `sh -c` prints its OMP_NUM_THREADS and a line on stderr)."""
    argv = ["sh", "-c", "echo threads=$OMP_NUM_THREADS; echo oops >&2"]
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)

    def local(workers: int, cores, name: str):
        monkeypatch.setattr(launch_module.os, "cpu_count", lambda: cores)
        out_dir = tmp_path / name
        runs = [run_of(f"push__sac__{seed}", argv) for seed in range(workers)]
        capfd.readouterr()
        assert launch_module.run_here(Options("table3", workers=workers, output_dir=str(out_dir)), runs) == 0
        out, _ = capfd.readouterr()
        logs = [(out_dir / "logs" / f"{run.key}.log") for run in runs]
        return out, [log.read_text() if log.exists() else None for log in logs]

    out, logs = local(2, 8, "two")
    assert "OMP_NUM_THREADS=4 for each of 2 parallel runs\n" in out
    assert logs == ["threads=4\noops\n"] * 2
    out, logs = local(3, 2, "three")
    assert "OMP_NUM_THREADS=1 for each of 3 parallel runs\n" in out and logs == ["threads=1\noops\n"] * 3
    out, logs = local(1, 8, "one")  # one worker: the run prints here, with the environment as it is
    assert "threads=\n" in out and "OMP_NUM_THREADS=" not in out and logs == [None]

    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    out, logs = local(2, 8, "set")
    assert "OMP_NUM_THREADS=" not in out and logs == ["threads=3\noops\n"] * 2


def test_parallel_runs_print_their_place_and_log_and_a_resumed_run_appends_to_its_log(launch, capfd, tmp_path):
    """With --workers 2, each run's line is `[i/N] COMMAND  (log: LOG)` with i counted from 1; a run started with
    --resume appends to its log (the interrupted run's lines stay above), a fresh run replaces an old log."""
    out_dir = tmp_path / "runs"
    logs = out_dir / "logs"
    logs.mkdir(parents=True)
    resumed = run_of("push__sac__0", ["echo", "again", "--resume", "runs/push__sac__0__1700000000"], resumable=True)
    fresh = run_of("push__sac__1", ["echo", "fresh"], resumable=True)
    (logs / "push__sac__0.log").write_text("the interrupted run's lines\n")
    (logs / "push__sac__1.log").write_text("an older run's lines\n")
    capfd.readouterr()
    assert launch_module.run_here(Options("table3", workers=2, output_dir=str(out_dir)), [resumed, fresh]) == 0
    out, _ = capfd.readouterr()
    lines = out.splitlines()
    assert lines[-1] == "all 2 runs done"
    assert sorted(line for line in lines if line.startswith("[")) == [
        f"[1/2] echo again --resume runs/push__sac__0__1700000000  (log: {logs / 'push__sac__0.log'})",
        f"[2/2] echo fresh  (log: {logs / 'push__sac__1.log'})"]
    assert (logs / "push__sac__0.log").read_text() == ("the interrupted run's lines\n"
                                                      "again --resume runs/push__sac__0__1700000000\n")
    assert (logs / "push__sac__1.log").read_text() == "fresh\n"


@pytest.mark.parametrize("workers", [1, 2])
def test_each_runs_line_is_written_out_before_the_run_starts(monkeypatch, tmp_path, workers):
    """The launcher's lines (the OMP_NUM_THREADS note, `[i/N] COMMAND`) are flushed before each run starts, so that
    in `launch.py ... > out.txt` (a buffered stdout) a run's own output comes after its command, not before. The
    stand-in for subprocess.call reads what the file holds when the run starts."""
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    path = tmp_path / "out.txt"
    stdout = open(path, "w")  # a file: block-buffered, as a redirected stdout
    seen = {}

    def call(argv, **kwargs):
        seen[shlex.join(argv)] = path.read_text()
        return 0

    monkeypatch.setattr(launch_module.subprocess, "call", call)
    monkeypatch.setattr(sys, "stdout", stdout)
    runs = [run_of(f"push__sac__{seed}", ["echo", f"seed{seed}"]) for seed in range(2)]
    try:
        status = launch_module.run_here(Options("table3", workers=workers, output_dir=str(tmp_path)), runs)
    finally:
        stdout.close()
    assert status == 0 and sorted(seen) == ["echo seed0", "echo seed1"]
    for line, written in seen.items():
        assert f"/2] {line}" in written
        if workers > 1:
            assert f"for each of {workers} parallel runs\n" in written


def test_the_threads_note_is_written_out_before_failures_that_come_before_any_run(monkeypatch, tmp_path):
    """The OMP_NUM_THREADS note is flushed as it is printed: with `> out.txt 2>&1` it comes first even when every
    run fails before its line is printed (an OUTPUT_DIR that is a file: its logs/ cannot be made). The stand-in
    stderr reads what stdout's file holds when the failures are written."""
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(launch_module.os, "cpu_count", lambda: 4)
    path = tmp_path / "out.txt"
    stdout = open(path, "w")  # a file: block-buffered, as a redirected stdout
    seen = []

    class Stderr:
        def write(self, text):
            seen.append(path.read_text())

        def flush(self):
            pass

    not_a_folder = tmp_path / "runs"
    not_a_folder.write_text("")
    monkeypatch.setattr(sys, "stdout", stdout)
    monkeypatch.setattr(sys, "stderr", Stderr())
    runs = [run_of(f"push__sac__{seed}", ["true"]) for seed in range(2)]
    try:
        status = launch_module.run_here(Options("table3", workers=2, output_dir=str(not_a_folder)), runs)
    finally:
        stdout.close()
    assert status == 1 and seen
    assert all(written == "OMP_NUM_THREADS=2 for each of 2 parallel runs\n" for written in seen)


def test_a_run_that_cannot_start_is_reported_with_the_error_that_stopped_it(launch, capfd, tmp_path):
    """A run whose program is missing is a failed run, listed at the end as `failed (ERROR TYPE: message): COMMAND`
    (FileNotFoundError, from starting a program that does not exist), then the count; exit status 1."""
    missing = tmp_path / "nope"
    capfd.readouterr()
    status = launch_module.run_here(Options("table3", output_dir=str(tmp_path)),
                                    [run_of("push__sac__0", [str(missing), "x"])])
    _, err = capfd.readouterr()
    assert status == 1
    failed, count = err.splitlines()[-2:]
    assert failed.startswith("failed (FileNotFoundError: ") and str(missing) in failed[:-len(f"{missing} x")]
    assert failed.endswith(f"): {missing} x") and count == "1 of 1 runs failed"


def test_missing_positives_files_are_named_three_at_most_then_counted(capfd, tmp_path, monkeypatch):
    """Stage-2 runs without their positives files stop before any runs: the message names the first three files
    (sorted, separated by ", ") and says how many more there are. By hand: 3 missing: all three, no count; 4
    missing: three, " and 1 more"."""
    ran = []
    monkeypatch.setattr(launch_module.subprocess, "call", lambda argv, **kw: ran.append(argv) or 0)
    tasks = ["button-press-topdown", "door-open", "drawer-open", "push"]  # sorted, as their files are
    files = [str(tmp_path / f"{task}__0.npz") for task in tasks]
    runs = [run_of(f"{task}__sac__0", ["true"], reads=file) for task, file in zip(tasks, files)]
    opts = Options("table3", output_dir=str(tmp_path), positives=str(tmp_path))
    after = (": run `benchmark/launch.py stage1` first, or point --positives at the folder that holds them "
             "(`benchmark/launch.py positives`: ")

    for n, named in ((3, ", ".join(files[:3])), (4, ", ".join(files[:3]) + " and 1 more")):
        capfd.readouterr()
        with pytest.raises(SystemExit) as stop:
            launch_module.run_here(opts, runs[:n][::-1])  # named in sorted order, whatever the runs' order
        _, err = capfd.readouterr()
        assert stop.value.code == 1 and err.startswith(f"error: missing positives file(s) {named}{after}")
    assert ran == []


def test_stage1_runs_here_make_the_positives_folder_with_its_parents(capfd, tmp_path, monkeypatch):
    """Stage 1 writes POSITIVES/{task}__{seed}.npz: a --positives folder that does not exist yet, parents included,
    is made before the runs start."""
    monkeypatch.setattr(launch_module.subprocess, "call", lambda argv, **kw: 0)
    positives = tmp_path / "new" / "nested" / "positives"
    run = run_of("push__furl_stage1_rho0.05__0", ["true"], resumable=True, writes=str(positives / "push__0.npz"))
    assert launch_module.run_here(Options("stage1", output_dir=str(tmp_path), positives=str(positives)), [run]) == 0
    assert positives.is_dir()


# --skip-done
def test_skip_done_for_slurm_says_where_a_run_would_resume_and_leaves_its_command_alone(capfd, tmp_path):
    """With --slurm, an interrupted run is resumed by its array task, which looks for the newest folder when it
    starts: the launcher says so on stderr (`resume: TASK EXP SEED from FOLDER (or a newer one when its array task
    starts)`) and adds no --resume to the command."""
    key = "push__furl_scratch_rho0.05__1"
    folder = run_folder(tmp_path, key, 1700000000, "checkpoint.pt")
    run = run_of(key, ["py", "sac_furl.py"], resumable=True)
    capfd.readouterr()
    left = launch_module.skip_done(Options("table1", output_dir=str(tmp_path), slurm=True), [run])
    out, err = capfd.readouterr()
    assert left == [run] and run.argv == ["py", "sac_furl.py"]
    assert (out, err) == ("", f"resume: push furl_scratch_rho0.05 seed 1 from {folder} (or a newer one when its "
                              "array task starts)\n")


def test_skip_done_never_resumes_a_script_that_takes_no_resume(capfd, tmp_path):
    """tools/expert_positives.py (stage1-expert) writes no run folders and takes no --resume: a folder of its key
    with a checkpoint.pt in OUTPUT_DIR does not make it a resumed run; its positives file not written yet, it runs
    as it is."""
    key = "push__expert__0"
    run_folder(tmp_path, key, 1700000000, "checkpoint.pt")
    run = run_of(key, ["py", "tools/expert_positives.py"], resumable=False, writes=str(tmp_path / "push__0.npz"))
    capfd.readouterr()
    left = launch_module.skip_done(Options("stage1-expert", output_dir=str(tmp_path)), [run])
    assert left == [run] and run.argv == ["py", "tools/expert_positives.py"]
    assert capfd.readouterr() == ("", "")


# --extra
def test_an_own_flag_in_extra_is_refused_whatever_its_value_holds(launch):
    """--extra "--output-dir=runs/lr=3e-4": the flag is --output-dir (the name ends at the first "="), which the
    launcher sets itself, so the launcher stops; a value holding "=" does not hide it."""
    status, out, err = launch("table1", "--dry-run", "--extra", "--output-dir=runs/lr=3e-4")
    assert (status, out) == (2, "")
    assert err == ("error: --extra --output-dir=runs/lr=3e-4: the launcher sets it for each run (finished runs, "
                   "--skip-done and requeues look where it points): give --output-dir instead\n")


# Stage 1's positives report
def stage1_summary(root: Path, task: str, seed: int, unix_time: int, saved, **args) -> Path:
    run_dir = run_folder(root, f"{task}__furl_stage1_rho0.05__{seed}", unix_time)
    (run_dir / "summary.json").write_text(json.dumps({"args": {"task": task, "seed": seed, **args},
                                                      "positives_asked": 50, "positives_saved": saved}))
    return run_dir


def test_positives_report_counts_every_pair_and_says_how_to_finish_the_others(launch, tmp_path):
    """Four pairs (push, door-open x seeds 0, 1): push 0 and door-open 0 have no run, push 1 saved 12 of 50,
    door-open 1 saved 50. Each pair is looked at (an unfinished seed does not hide the task's next one): by hand,
    1 of 4 have 50, 1 short, 2 not finished. The report opens with what it reads and ends with what to run."""
    runs = tmp_path / "runs"
    short = stage1_summary(runs, "push", 1, 1700000000, 12)
    (short / "checkpoint.pt").write_bytes(b"kept")
    stage1_summary(runs, "door-open", 1, 1700000000, 50)
    status, out, _ = launch("positives", "--tasks", "push", "door-open", "--seeds", 0, 1, "--output-dir", runs,
                            "--positives", tmp_path / "pos")
    lines = out.splitlines()
    assert status == 0
    assert lines[0] == (f"positive episodes saved per task/seed (wanted 50; from "
                        f"{runs}/*__furl_stage1_rho0.05__*/summary.json):")
    assert [line.strip() for line in lines if line.startswith("  ") and not line.startswith("    ")] == [
        "not finished: push seed 0 (no summary.json)",
        f"short: push seed 1: 12 of 50 saved (asked 50; {short}, {tmp_path}/pos/push__1.npz)",
        "not finished: door-open seed 0 (no summary.json)"]
    assert "positives: 1 of 4 task/seed pairs have 50, 1 short, 2 not finished" in lines
    how = [line for line in lines if line.startswith("Tables II-VII preload 50 per task and seed.")]
    assert len(how) == 1 and how[0].endswith(
        "(each continues its run with twice the budget from the checkpoint.pt Stage 1 keeps; without one, it starts "
        "the pair again and replaces its positives file):")
    assert lines[-2].strip() == f"{sys.executable} sac_furl.py --resume {short} --total-timesteps 1000000"
    advice = lines[-1]  # the unfinished pairs: started again, or resumed, by stage1 --skip-done
    assert advice.startswith("The pairs not finished: `benchmark/launch.py stage1 --skip-done` with the options")
    assert advice.endswith("resumes the interrupted ones and starts the others.")


def test_a_short_pair_started_again_drops_the_resume_its_last_run_was_given(launch, tmp_path):
    """A short Stage-1 run that had itself been resumed records `resume` in its summary's args; with its checkpoint
    gone, the completing command starts the pair again (twice its 100k budget: --total-timesteps 200000, and
    --overwrite to replace the positives file), so it must not carry that --resume (a folder with no checkpoint
    left)."""
    runs = tmp_path / "runs"
    earlier = runs / "push__furl_stage1_rho0.05__1__1690000000"
    stage1_summary(runs, "push", 1, 1700000000, 12, total_timesteps=100000, resume=str(earlier),
                   save_positives="positives/push__1.npz", stop_after_successes=50)
    status, out, _ = launch("positives", "--tasks", "push", "--seeds", 1, "--output-dir", runs)
    (command,) = [line.strip() for line in out.splitlines() if line.startswith("    ")]
    words = shlex.split(command)
    assert status == 0 and words[:2] == [sys.executable, "sac_furl.py"]
    assert "--resume" not in words and str(earlier) not in words
    assert words[words.index("--total-timesteps") + 1] == "200000" and words[-1] == "--overwrite"


# The command line
def test_the_command_lines_exit_status_is_the_runs(launch, monkeypatch, tmp_path):
    """cli() returns main's status: a local run that fails (`false`) gives 1."""
    monkeypatch.setattr(sys, "argv", ["launch.py", "table1", "--tasks", "push", "--seeds", "0", "--python", "false",
                                      "--output-dir", str(tmp_path)])
    monkeypatch.chdir(ROOT)
    assert launch_module.cli() == 1


def test_a_closed_stdout_gives_141_and_points_stdout_at_devnull(monkeypatch, tmp_path):
    """`launch.py table1 --dry-run | head -0`: the reader gone, the dry run's lines cannot be written (a broken
    pipe); cli() returns 141 (128 + SIGPIPE's 13, as a process that SIGPIPE ends) and points stdout's descriptor at
    /dev/null, so that nothing is left to fail at exit."""
    read_end, write_end = os.pipe()
    os.close(read_end)
    stdout = open(write_end, "w")
    monkeypatch.setattr(sys, "argv", ["launch.py", "table1", "--dry-run", "--tasks", "push", "--seeds", "0"])
    monkeypatch.setattr(sys, "stdout", stdout)
    monkeypatch.chdir(ROOT)
    try:
        status = launch_module.cli()
        now = os.fstat(write_end)
        assert status == 141
        assert stat.S_ISCHR(now.st_mode) and now.st_rdev == os.stat(os.devnull).st_rdev
    finally:
        stdout.close()


def test_array_task_is_the_two_word_command_array_task_job(launch, monkeypatch):
    """`launch.py array-task JOB` (exactly those two words) is one Slurm array task: outside Slurm it stops on the
    missing SLURM_ARRAY_TASK_ID. Any other two words are an experiment's options (table1 --dry-run: its 24
    commands), and array-task with more words is not an array task (tyro's usage error, not that message)."""
    monkeypatch.delenv("SLURM_ARRAY_TASK_ID", raising=False)
    status, out, err = launch("array-task", "/nowhere/job.json")
    assert status == 2 and err.startswith("error: array-task runs one task of a job array") and (
        "SLURM_ARRAY_TASK_ID is not set" in err)
    status, out, err = launch("table1", "--dry-run")
    assert status == 0 and len(out.splitlines()) == 24
    status, out, err = launch("array-task", "/nowhere/job.json", "extra")
    assert status == 2 and "SLURM_ARRAY_TASK_ID" not in err


def test_the_positives_report_follows_local_stage1_runs_only(launch, tmp_path):
    """After local runs, the Stage-1 positives report (`positives: ...`) follows stage1 only: stage1-expert also
    writes positives files, but with MetaWorld's expert, not in Stage-1 run folders, so no report follows it."""
    args = ("--python", "echo", "--tasks", "push", "--seeds", 0, "--output-dir", tmp_path / "runs", "--positives",
            tmp_path / "pos")
    status, out, _ = launch("stage1-expert", *args)
    assert status == 0 and out.splitlines()[-1] == "all 1 runs done" and "positives:" not in out
    status, out, _ = launch("stage1", *args)
    assert status == 0 and "positives: 0 of 1 task/seed pairs have 50, 0 short, 1 not finished" in out


def test_extra_with_no_value_is_a_usage_error(launch):
    """`launch.py table1 --extra` (nothing after it): tyro's usage error naming --extra (exit status 2), as for any
    option given without its value, and nothing printed on stdout."""
    status, out, err = launch("table1", "--dry-run", "--extra")
    assert (status, out) == (2, "") and "--extra" in err


# The options' checks (build_runs)
def refusal(capfd, call) -> str:
    """The one error line that stops `call()` (status 2, before anything is planned)."""
    capfd.readouterr()
    with pytest.raises(SystemExit) as stop:
        call()
    _, err = capfd.readouterr()
    assert stop.value.code == 2
    return err


@pytest.mark.parametrize("field, flag, value", [("budget", "--budget", 0), ("num_positives", "--num-positives", 0),
                                                ("max_running", "--max-running", -1),
                                                ("max_running", "--max-running", 0), ("cpus", "--cpus", -2)])
def test_a_count_below_one_is_refused_with_the_options_own_name(capfd, field, flag, value):
    """--budget, --num-positives, --max-running and --cpus each take a positive integer: a value below 1 stops the
    launcher with `error: FLAG must be a positive integer, got VALUE`, the flag spelled as it is typed (dashes,
    lower case). --max-running 0 too (unset, it puts no limit)."""
    opts = Options("table1", tasks=("push",), seeds=(0,), **{field: value})
    err = refusal(capfd, lambda: launch_module.build_runs(opts))
    assert err == f"error: {flag} must be a positive integer, got {value}\n"


def test_no_seeds_or_no_tasks_is_refused(capfd):
    """An empty --seeds or an empty --tasks (either one: no runs at all) stops the launcher with one message that
    names both options."""
    for given in ({"seeds": ()}, {"tasks": ()}):
        opts = Options("table1", **{"tasks": ("push",), "seeds": (0,), **given})
        err = refusal(capfd, lambda: launch_module.build_runs(opts))
        assert err == "error: --seeds and --tasks need at least one value each\n"


def test_unknown_exp_names_are_listed_as_typed_then_the_experiments_rows(capfd):
    """--exp-names naming two rows table1 lacks: the message lists both, sorted and separated by a space as they
    would be typed, then table1's only row (furl_scratch_rho0.05, benchmark/experiments.py)."""
    opts = Options("table1", tasks=("push",), seeds=(0,), exp_names=("zeta", "alpha"))
    err = refusal(capfd, lambda: launch_module.build_runs(opts))
    assert err == "error: --exp-names alpha zeta: not a row of table1 (furl_scratch_rho0.05)\n"


def test_extra_that_opens_with_a_value_is_refused_naming_it(capfd):
    """--extra "fast --vlm random:tiny": its first word is not a flag, so it belongs to none; the launcher stops and
    quotes that word."""
    err = refusal(capfd, lambda: launch_module.flag_groups(["fast", "--vlm", "random:tiny"]))
    assert err == "error: --extra must start with a flag, not 'fast'\n"


def test_a_flag_of_extra_that_two_scripts_lack_names_both_in_its_note(capfd):
    """table3 runs sac_baseline.py, sac_furl.py and sac_fudrl.py; only sac_fudrl.py takes --baseline-text (l_b of
    Eq. 1), so the note names it as the one receiving the flag and the two others, sorted and separated by ", ", as
    those that do not take it; only the FuD-RL runs get the flag."""
    opts = Options("table3", tasks=("push",), seeds=(0,), extra="--baseline-text 'a closed drawer'")
    capfd.readouterr()
    runs = launch_module.build_runs(opts)
    _, err = capfd.readouterr()
    assert ("note: --baseline-text goes to the runs of sac_fudrl.py, not to those of sac_baseline.py, sac_furl.py, "
            "which do not take it\n") in err
    given = {run.key.split("__")[1]: "--baseline-text" in run.argv for run in runs}
    assert given == {"sac": False, "furl_rho1.0": False, "fudrl_rho0.05_lam30": True, "fudrl_rho0.05_lam80": True,
                     "fudrl_rho0.05_lam150": True}


def test_each_planned_run_records_its_task_and_seed(capfd):
    """A planned run carries its task and seed besides its key (the Slurm job file records them): table1 on push
    and door-open with seeds 3 and 1 plans 4 runs, by hand (push, 3), (push, 1), (door-open, 3), (door-open, 1),
    each with the same task and seed in its key and its command."""
    opts = Options("table1", tasks=("push", "door-open"), seeds=(3, 1))
    runs = launch_module.build_runs(opts)
    assert [(run.task, run.seed) for run in runs] == [("push", 3), ("push", 1), ("door-open", 3), ("door-open", 1)]
    for run in runs:
        assert run.key == f"{run.task}__furl_scratch_rho0.05__{run.seed}"
        assert run.argv[run.argv.index("--task") + 1] == run.task
        assert run.argv[run.argv.index("--seed") + 1] == str(run.seed)


# The texts of tasks outside the paper (check_texts)
def test_a_task_without_texts_is_named_with_the_missing_text_and_its_option(capfd, tmp_path):
    """door-close is not one of the paper's six tasks, so sac_fudrl.py has no TASK_TEXTS entry for it: without
    texts the first missing one is the goal text l_g (--goal-texts); with the goal text given, the baseline text l_b
    (--baseline-texts)."""
    from benchmark.experiments import Experiment, Row

    fudrl = Experiment("FuD-RL", (Row("sac_fudrl.py", "fudrl"),))
    err = refusal(capfd, lambda: launch_module.check_texts(fudrl, ["door-close"], {}))
    assert err.startswith("error: task 'door-close' has no goal text l_g for sac_fudrl.py: give it with --goal-texts "
                          "door-close='...' or in --texts-file")
    given = {"door-close": {"goal_text": "close a door"}}
    err = refusal(capfd, lambda: launch_module.check_texts(fudrl, ["door-close"], given))
    assert err.startswith("error: task 'door-close' has no baseline text l_b for sac_fudrl.py: give it with "
                          "--baseline-texts door-close='...' or in --texts-file")


def test_a_script_that_takes_only_a_baseline_text_still_needs_one(capfd, tmp_path, monkeypatch):
    """A script with TASK_TEXTS whose Args take baseline_text but no goal_text: the goal text is skipped (it does
    not take it) and the baseline text is still checked, so a task outside its TASK_TEXTS stops the launcher."""
    from benchmark.experiments import Experiment, Row

    monkeypatch.setattr(launch_module, "_SCRIPTS", {})
    script = tmp_path / "baseline_only.py"
    script.write_text("from dataclasses import dataclass\nfrom typing import Optional\n\nTASK_TEXTS = {}\n\n\n"
                      "@dataclass\nclass Args:\n    task: str = 'push'\n    baseline_text: Optional[str] = None\n")
    experiment = Experiment("baseline only", (Row(str(script), "b"),))
    err = refusal(capfd, lambda: launch_module.check_texts(experiment, ["door-close"], {}))
    assert err.startswith(f"error: task 'door-close' has no baseline text l_b for {script}: give it with "
                          "--baseline-texts")


# What a script takes (script_module, script_fields, takes)
ANNOTATED_SCRIPT = '''
from dataclasses import dataclass
from typing import Annotated

import tyro


@dataclass
class Base:
    seed: int = 0


@dataclass
class Args(Base):
    fixed: tyro.conf.Fixed[str] = "x"
    hidden: tyro.conf.Suppress[int] = 0
    fast: Annotated[bool, tyro.conf.arg(help="go fast")] = False
    lr: float = 3e-4
'''


def test_a_scripts_flags_are_its_fields_less_the_fixed_and_suppressed_ones(tmp_path, monkeypatch):
    """Args(Base) with seed (inherited), a Fixed and a Suppressed field, an Annotated bool with its help and a float:
    by hand the script takes seed, fast (as bool, so --no-fast too) and lr, and neither fixed nor hidden; the fields
    after a fixed one still count. A --no-X whose X is not a bool field, or no field at all, is not taken."""
    monkeypatch.setattr(launch_module, "_SCRIPTS", {})
    script = tmp_path / "annotated.py"
    script.write_text(ANNOTATED_SCRIPT)
    assert launch_module.script_fields(str(script)) == {"seed": int, "fast": bool, "lr": float}
    taken = {flag: launch_module.takes(str(script), flag)
             for flag in ("--seed", "--fast", "--no-fast", "--lr=1e-3", "--no-lr", "--fixed", "--hidden",
                          "--no-such-flag", "--so-fast")}
    assert taken == {"--seed": True, "--fast": True, "--no-fast": True, "--lr=1e-3": True, "--no-lr": False,
                     "--fixed": False, "--hidden": False, "--no-such-flag": False, "--so-fast": False}


def test_the_generic_ablation_takes_the_flags_after_its_fixed_baseline_text():
    """ablations/sac_fudrl_generic_baseline.py fixes baseline_text (tyro.conf.Fixed: Tables IV-VI's generic l_b):
    it does not take --baseline-text, and still takes the fields declared after it (--vlm, and --goal-text before
    it)."""
    script = "ablations/sac_fudrl_generic_baseline.py"
    assert not launch_module.takes(script, "--baseline-text")
    assert launch_module.takes(script, "--vlm") and launch_module.takes(script, "--goal-text")


def test_a_script_is_loaded_once_as_a_module_of_its_own(monkeypatch):
    """The launcher imports each script from its file under a name of its own, fudrl_bench_{stem} (never the
    `sac_furl` or `tools.expert_positives` that a program may import), once: a second call gives the same module."""
    monkeypatch.setattr(launch_module, "_SCRIPTS", {})
    furl = launch_module.script_module("sac_furl.py")
    assert furl.__name__ == "fudrl_bench_sac_furl" and Path(furl.__file__) == ROOT / "sac_furl.py"
    assert hasattr(furl.Args, "goal_text") and launch_module.script_module("sac_furl.py") is furl
    expert = launch_module.script_module("tools/expert_positives.py")
    assert expert.__name__ == "fudrl_bench_expert_positives"


# The command line (main)
def test_help_opens_with_the_launchers_own_description(launch):
    """`launch.py --help` describes the launcher first: the module's docstring ("Run an experiment of the paper's
    Section V ..."), then the options; exit status 0."""
    status, out, _ = launch("--help")
    assert status == 0 and "Run an experiment of the paper's Section V" in out and "--skip-done" in out


def test_array_task_reads_the_job_file_it_is_given(launch, monkeypatch, tmp_path):
    """Inside an array task (SLURM_ARRAY_TASK_ID set), `launch.py array-task JOB` reads JOB: a file that is not
    there stops it with a message naming that very path."""
    monkeypatch.setenv("SLURM_ARRAY_TASK_ID", "0")
    job = tmp_path / "missing.json"
    status, _, err = launch("array-task", job)
    assert status == 2 and err.startswith(f"error: array-task {job}: not a job file of benchmark/launch.py")


def test_skip_done_here_without_a_slurm_queue_runs_what_is_not_finished(launch, monkeypatch, tmp_path):
    """A local --skip-done on a machine without squeue (the queue: None) leaves out only the finished runs: table1 on
    push with seeds 0 and 1, seed 0 with a summary.json, prints seed 1's command alone."""
    monkeypatch.setattr(launch_module.slurm, "queued_runs", lambda dry_run, local=False: None)
    runs = tmp_path / "runs"
    run_folder(runs, "push__furl_scratch_rho0.05__0", 1700000000, "summary.json")
    status, out, err = launch("table1", "--skip-done", "--dry-run", "--tasks", "push", "--seeds", 0, 1,
                              "--output-dir", runs)
    assert status == 0 and "skip (done): push furl_scratch_rho0.05 seed 0" in err
    (line,) = out.splitlines()
    assert "--seed 1" in line and "--seed 0" not in line


def test_nothing_left_says_whether_queued_runs_are_among_the_left_out(launch, monkeypatch, tmp_path):
    """--skip-done with every run left out: `nothing to run: every run is done` when all are finished, `... done or
    queued` when a task of yours in the Slurm queue runs one of them (seed 1 here, queued in the same OUTPUT_DIR)."""
    runs = tmp_path / "runs"
    run_folder(runs, "push__furl_scratch_rho0.05__0", 1700000000, "summary.json")
    queued = [launch_module.slurm.Queued("7_1", "7", "PENDING", {"key": "push__furl_scratch_rho0.05__1",
                                                                 "writes": None}, runs.resolve())]
    monkeypatch.setattr(launch_module.slurm, "queued_runs", lambda dry_run, local=False: queued)
    args = ("table1", "--skip-done", "--dry-run", "--tasks", "push", "--output-dir", runs)
    status, out, err = launch(*args, "--seeds", 0, 1)
    assert (status, out) == (0, "") and err.splitlines()[-1] == "nothing to run: every run is done or queued"
    status, out, err = launch(*args, "--seeds", 0)
    assert (status, out) == (0, "") and err.splitlines()[-1] == "nothing to run: every run is done"


def test_help_of_a_freshly_loaded_launcher_gives_each_option_its_docstring_and_its_default(monkeypatch, capfd):
    """The help texts are made when launch.py is loaded (its Options class is decorated then), so this test loads it
    afresh. Each option's help is its docstring with the line breaks joined: --workers "runs at once on this machine;
    with more than 1, ...". An empty tuple reads "(default: none)" (--exp-names, --goal-texts, --baseline-texts),
    an appended option stays "(repeatable)" (--sbatch, not "none"), and a tuple with values shows them (--seeds:
    the paper's 0 1 2 3)."""
    fresh = load_script("benchmark/launch.py")
    monkeypatch.setenv("COLUMNS", "1000")
    with pytest.raises(SystemExit) as stop:
        fresh.main(["--help"])
    assert stop.value.code == 0
    rows = [line.strip("│ ").strip() for line in capfd.readouterr().out.splitlines() if line.startswith("│")]
    entries = {}  # flag: its entry's text (a long flag's help starts on the row after it)
    for row in rows:
        if row.startswith(("-", "EXPERIMENT")):
            flag = row.split()[0].rstrip(",")
            entries[flag] = row
        else:
            entries[flag] += " " + row
    assert "runs at once on this machine; with more than 1, each run's output goes to OUTPUT_DIR/logs/{run}.log" \
        in entries["--workers"]
    for flag in ("--exp-names", "--goal-texts", "--baseline-texts"):
        assert entries[flag].endswith("(default: none)"), entries[flag]
    assert entries["--sbatch"].endswith("(repeatable)") and "none" not in entries["--sbatch"], entries["--sbatch"]
    assert entries["--seeds"].endswith("(default: 0 1 2 3)") and "none" not in entries["--seeds"], entries["--seeds"]


def texts_of(tmp_path, capsys, data=None, goal_texts=(), tasks=("door-open",)) -> tuple:
    """(task_texts' answer or None, its error line) for a --texts-file holding `data` (JSON) and --goal-texts."""
    from types import SimpleNamespace

    path = None
    if data is not None:
        path = tmp_path / "texts.json"
        path.write_text(json.dumps(data))
    opts = SimpleNamespace(texts_file=None if path is None else str(path), goal_texts=goal_texts, baseline_texts=())
    try:
        return launch_module.task_texts(opts, list(tasks)), ""
    except SystemExit:
        return None, capsys.readouterr().err.strip()


@pytest.mark.parametrize("data", [["open the door"], {"door-open": "open the door"}])
def test_a_texts_file_that_is_not_an_object_of_objects_is_refused_naming_the_layout(tmp_path, capsys, data):
    """--texts-file must hold {task: {"goal_text": ...}}: a JSON list, or an object whose entry is a bare string,
    is refused with the one line that shows the layout."""
    texts, err = texts_of(tmp_path, capsys, data)
    assert texts is None and err == (f"error: --texts-file {str(tmp_path / 'texts.json')!r}: not a JSON object of "
                                     '{task: {"goal_text": ...}}')


def test_a_texts_file_entry_with_a_field_that_is_not_a_text_is_refused(tmp_path, capsys):
    """An entry may hold only goal_text and baseline_text: a misspelt "goal_txt" is refused, not dropped."""
    texts, err = texts_of(tmp_path, capsys, {"door-open": {"goal_txt": "open the door"}})
    assert texts is None and err.endswith("door-open's entry takes only the texts ('goal_text', 'baseline_text')")


def test_a_goal_text_may_hold_an_equals_sign(tmp_path, capsys):
    """TASK=TEXT is split at the first "=": `door-open=a=b` gives door-open the goal text "a=b"."""
    texts, err = texts_of(tmp_path, capsys, goal_texts=("door-open=set x=1",))
    assert err == "" and texts == {"door-open": {"goal_text": "set x=1"}}
