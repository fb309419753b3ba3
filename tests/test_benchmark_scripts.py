"""The benchmark/*.sh scripts: dry runs print one command per (task, seed, setting), with the paper's flags; resuming
(--skip-done), the Slurm job script (requeue on SIGTERM), the Stage-1 positives report."""
import importlib.util
import json
import os
import shlex
import signal
import subprocess
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TASKS = ["drawer-open", "door-open", "window-open", "window-close", "push", "button-press-topdown"]
SEEDS = ["0", "1", "2", "3"]
SETTINGS = {"stage1": 1, "table1": 1, "table2": 5, "table3": 5, "table4": 1, "table5": 1, "table6": 3, "table7": 1}
OPTION_VARS = ("WORKERS", "SEEDS", "TASKS", "BUDGET", "OUTPUT_DIR", "POSITIVES", "EXTRA", "PYTHON")


def bench(name: str, *args, env: dict = None, check: bool = True) -> subprocess.CompletedProcess:
    clean = {k: v for k, v in os.environ.items() if k not in OPTION_VARS}
    return subprocess.run(["bash", str(ROOT / "benchmark" / f"{name}.sh"), *args], env={**clean, **(env or {})},
                          capture_output=True, text=True, check=check, cwd="/")


def commands(name: str, *args, env: dict = None) -> list:
    """The dry run's commands as {"script": ..., "--flag": value} dicts (a flag given twice keeps the last)."""
    out = []
    for line in bench(name, "--dry-run", *args, env=env).stdout.splitlines():
        words = shlex.split(line)
        flags = {"python": words[0], "script": words[1]}
        for i, w in enumerate(words[2:], start=2):
            if w.startswith("--"):
                flags[w] = words[i + 1] if i + 1 < len(words) and not words[i + 1].startswith("--") else True
        out.append(flags)
    return out


@pytest.mark.parametrize("name", SETTINGS)
def test_one_command_per_task_seed_and_setting(name):
    cmds = commands(name)
    assert len(cmds) == len(TASKS) * len(SEEDS) * SETTINGS[name]
    assert {(c["--task"], c["--seed"]) for c in cmds} == {(t, s) for t in TASKS for s in SEEDS}
    assert len({c["--exp-name"] for c in cmds}) == SETTINGS[name]
    assert all(c["--total-timesteps"] == "500000" and c["--output-dir"] == "runs" for c in cmds)
    python = ".venv/bin/python" if (ROOT / ".venv" / "bin" / "python").exists() else "python"
    assert all(c["python"] == python for c in cmds)
    for c in cmds:
        if name in ("stage1", "table1"):
            assert "--preload-positives" not in c
        else:  # the Stage-2 protocol: the same task and seed's 50 positive trajectories
            assert c["--preload-positives"] == f"positives/{c['--task']}__{c['--seed']}.npz"
            assert c["--num-preload"] == "50"


def settings_of(name: str) -> set:
    """(script, exp name, rho, lam) of every command."""
    return {(c["script"], c["--exp-name"], c.get("--rho"), c.get("--lam")) for c in commands(name)}


def test_settings_of_each_experiment():
    assert settings_of("stage1") == {("sac_furl.py", "furl_stage1_rho0.05", "0.05", None)}
    assert settings_of("table1") == {("sac_furl.py", "furl_scratch_rho0.05", "0.05", None)}
    assert settings_of("table2") == {("sac_furl.py", f"furl_rho{rho}", rho, None)
                                     for rho in ["0.05", "0.25", "1.0", "2.0", "4.0"]}
    assert settings_of("table3") == {("sac_baseline.py", "sac", None, None),
                                     ("sac_furl.py", "furl_rho1.0", "1.0", None)} | {
        ("sac_fudrl.py", f"fudrl_rho0.05_lam{lam}", "0.05", lam) for lam in ["30", "80", "150"]}
    assert settings_of("table4") == {
        ("ablations/sac_fudrl_generic_baseline.py", "fudrl_generic_rho0.05_lam80", "0.05", "80")}
    assert settings_of("table5") == {
        ("ablations/sac_fudrl_no_positional.py", "fudrl_nopos_rho0.05_lam80", "0.05", "80")}
    assert settings_of("table6") == {
        ("ablations/sac_fudrl_generic_baseline.py", f"fudrl_generic_rho{rho}_lam{lam}", rho, lam)
        for rho, lam in [("0.05", "80"), ("1.0", "4"), ("2.0", "2")]}
    assert settings_of("table7") == {
        ("ablations/sac_fudrl_dir_only.py", "fudrl_dironly_rho0.05_lam30", "0.05", "30")}


def test_stage1_saves_50_positive_trajectories():
    for c in commands("stage1", "--positives", "/data/pos"):
        assert c["--save-positives"] == f"/data/pos/{c['--task']}__{c['--seed']}.npz"
        assert c["--stop-after-successes"] == "50"


def test_exp_names_are_settings_and_known_to_the_report():
    spec = importlib.util.spec_from_file_location("report", ROOT / "benchmark" / "report.py")
    report = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(report)
    known = {e for _, _, rows in report.TABLES.values() for e in rows}
    by_name = {}
    for name in SETTINGS:
        for script, exp_name, rho, lam in settings_of(name):
            by_name.setdefault(exp_name, set()).add((script, rho, lam))
    assert all(len(s) == 1 for s in by_name.values()), by_name  # one exp name, one setting
    assert set(by_name) <= known


def test_options_and_environment_variables():
    cmds = commands("table3", "--seeds", "1", "--tasks", "push door-open", "--output-dir", "/tmp/x",
                    "--positives", "/p", "--python", "py", "--budget", "1000")
    assert len(cmds) == 2 * 5
    assert {(c["--task"], c["--seed"]) for c in cmds} == {("push", "1"), ("door-open", "1")}
    assert all(c["python"] == "py" and c["--output-dir"] == "/tmp/x" and c["--total-timesteps"] == "1000"
               for c in cmds)
    assert all(c["--preload-positives"] == f"/p/{c['--task']}__1.npz" for c in cmds)
    assert len(commands("table2", env={"SEEDS": "0 1", "TASKS": "push"})) == 2 * 5

    lines = bench("table1", "--dry-run", "--seeds", "0", "--tasks", "push",
                  "--extra", "--vlm random:tiny --total-timesteps 2000").stdout.splitlines()
    assert len(lines) == 1 and lines[0].endswith("--rho 0.05 --vlm random:tiny --total-timesteps 2000")


def test_slurm_job_array():
    out = bench("table3", "--slurm", "--dry-run", "--partition", "gpu", "--gpus-per-task", "2", "--time", "1:00:00",
                "--mem", "8G", "--cpus", "3").stdout
    assert out.startswith("#!/bin/bash\n")
    for line in ["--array=0-119", "--partition=gpu", "--gpus-per-task=2", "--time=1:00:00", "--mem=8G",
                 "--cpus-per-task=3"]:
        assert f"#SBATCH {line}\n" in out
    assert out.count("sac_fudrl.py --task") == 72 and out.count("sac_baseline.py --task") == 24
    assert subprocess.run(["bash", "-n"], input=out, text=True).returncode == 0
    assert "#SBATCH --gpus-per-task" not in bench("table1", "--slurm", "--dry-run", "--gpus-per-task", "0").stdout


def test_slurm_array_task_runs_its_command(tmp_path):
    job = tmp_path / "job.sh"
    job.write_text(bench("table2", "--slurm", "--dry-run", "--python", "echo").stdout)
    dry = bench("table2", "--dry-run", "--python", "echo").stdout.splitlines()
    out = subprocess.run(["bash", str(job)], env={**os.environ, "SLURM_ARRAY_TASK_ID": "7"}, capture_output=True,
                         text=True, check=True).stdout.splitlines()
    assert out == [dry[7], dry[7][len("echo "):]]  # the command, then what it printed


def test_runs_print_each_command_then_run_it(tmp_path):
    out = bench("table1", "--python", "echo", "--seeds", "0 1", "--tasks", "push", "--output-dir",
                str(tmp_path)).stdout.splitlines()
    assert out[0].startswith("[1/2] echo sac_furl.py --task push --seed 0 ")
    assert out[1] == out[0][len("[1/2] echo "):]
    assert out[-1] == "all 2 runs done"

    out = bench("table1", "--python", "echo", "--seeds", "0 1 2", "--tasks", "push", "--workers", "2",
                "--output-dir", str(tmp_path)).stdout
    assert out.count("echo sac_furl.py") == 3
    logs = sorted((tmp_path / "logs").iterdir())
    assert [p.name for p in logs] == [f"push__furl_scratch_rho0.05__{s}.log" for s in range(3)]
    assert logs[2].read_text().startswith("sac_furl.py --task push --seed 2 ")


def test_skip_done_runs(tmp_path):
    (tmp_path / "push__furl_scratch_rho0.05__0__1700000000").mkdir()
    (tmp_path / "push__furl_scratch_rho0.05__0__1700000000" / "summary.json").write_text("{}")
    (tmp_path / "push__furl_scratch_rho0.05__1__1700000000").mkdir()  # unfinished: runs again
    cmds = commands("table1", "--tasks", "push", "--output-dir", str(tmp_path), "--skip-done")
    assert [c["--seed"] for c in cmds] == ["1", "2", "3"]


def test_stage2_runs_need_the_positives_files(tmp_path):
    result = bench("table2", "--python", "echo", "--tasks", "push", "--seeds", "0", "--positives", str(tmp_path),
                   check=False)
    assert result.returncode == 1
    assert f"missing positives file: {tmp_path}/push__0.npz" in result.stderr and "stage1.sh" in result.stderr
    (tmp_path / "push__0.npz").write_bytes(b"")
    result = bench("table2", "--python", "echo", "--tasks", "push", "--seeds", "0", "--positives", str(tmp_path),
                   "--output-dir", str(tmp_path))
    assert result.stdout.count("echo sac_furl.py") == 5


def test_bad_options_fail():
    assert bench("table3", "--no-such-option", check=False).returncode == 2
    assert bench("table3", "--workers", "0", check=False).returncode == 2
    assert "--seeds needs a value" in bench("table3", "--seeds", check=False).stderr
    assert "--dry-run" in bench("table3", "--help").stdout


def test_skip_done_resumes_interrupted_runs(tmp_path):
    def run_dir(seed, unix_time, *files):
        d = tmp_path / f"push__furl_scratch_rho0.05__{seed}__{unix_time}"
        d.mkdir()
        for f in files:
            (d / f).write_text("x")
        return d

    run_dir(0, 1700000000, "checkpoint.pt", "summary.json")  # finished: skipped
    run_dir(1, 1700000000, "checkpoint.pt")  # interrupted twice: the newer folder is resumed
    newest = run_dir(1, 1700000200, "checkpoint.pt")
    run_dir(1, 1700000300)  # newer, but no checkpoint to resume from
    run_dir(2, 1700000000)  # no checkpoint, no summary: runs again from scratch
    args = ("--tasks", "push", "--output-dir", str(tmp_path))
    result = bench("table1", "--dry-run", "--skip-done", *args)
    cmds = commands("table1", "--skip-done", *args)
    assert [c["--seed"] for c in cmds] == ["1", "2", "3"]
    assert cmds[0]["--resume"] == str(newest)
    assert result.stdout.splitlines()[0].endswith(f"--rho 0.05 --resume {newest}")  # the same command, plus --resume
    assert "--resume" not in cmds[1] and "--resume" not in cmds[2]
    assert f"resume: push furl_scratch_rho0.05 seed 1 from {newest}" in result.stderr
    assert "skip (done): push furl_scratch_rho0.05 seed 0" in result.stderr
    assert all("--resume" not in c for c in commands("table1", *args))  # without --skip-done: fresh runs


def test_slurm_job_script_requeues_and_forwards_sigterm():
    out = bench("table3", "--slurm", "--dry-run").stdout
    for line in ["--requeue", "--signal=B:TERM@300", "--open-mode=append"]:
        assert f"#SBATCH {line}\n" in out
    assert "trap " in out and 'kill -TERM "$pid"' in out and 'scontrol requeue "$job"' in out
    assert "RESUME=0" in out and "RESUME=1" in bench("table3", "--slurm", "--dry-run", "--skip-done").stdout


def job_script(tmp_path, *args) -> Path:
    job = tmp_path / "job.sh"
    job.write_text(bench("table1", "--slurm", "--dry-run", "--tasks", "push", "--output-dir", str(tmp_path / "runs"),
                         *args).stdout)
    return job


def fake_slurm_bin(tmp_path, state: str) -> Path:
    """scontrol that records its arguments, squeue that reports the job in `state`."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "scontrol").write_text(f'#!/bin/bash\necho "$@" >>{tmp_path}/scontrol.args\n')
    (bin_dir / "squeue").write_text(f"#!/bin/bash\necho {state}\n")
    for f in bin_dir.iterdir():
        f.chmod(0o755)
    return bin_dir


@pytest.mark.parametrize("state, requeued", [("RUNNING", True), ("CANCELLED", False)])
def test_slurm_task_passes_sigterm_to_python_and_requeues(tmp_path, state, requeued):
    # a python that, on SIGTERM, "writes its checkpoint" and exits with 143, as the scripts do
    fake = tmp_path / "fakepython"
    fake.write_text(f'#!/bin/bash\ntrap \'echo "python: SIGTERM, checkpoint written"; exit 143\' TERM\n'
                    f'touch {tmp_path}/started\nfor i in $(seq 300); do sleep 0.1; done\necho "python: not stopped"\n')
    fake.chmod(0o755)
    job = job_script(tmp_path, "--python", str(fake), "--seeds", "0 1")
    env = {**os.environ, "PATH": f"{fake_slurm_bin(tmp_path, state)}:{os.environ['PATH']}",
           "SLURM_ARRAY_TASK_ID": "1", "SLURM_ARRAY_JOB_ID": "123", "SLURM_JOB_ID": "125"}
    proc = subprocess.Popen(["bash", str(job)], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    for _ in range(200):
        if (tmp_path / "started").exists():
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)  # what --signal=B:TERM@300 sends the batch shell
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 143, out
    assert "--seed 1 " in out.splitlines()[0]
    assert "python: SIGTERM, checkpoint written" in out and "not stopped" not in out
    args = tmp_path / "scontrol.args"
    if requeued:
        assert args.read_text() == "requeue 123_1\n"
    else:
        assert not args.exists() and "not requeued: job 123_1 is CANCELLED" in out


def test_slurm_task_exit_status_without_preemption(tmp_path):
    fake = tmp_path / "fakepython"
    fake.write_text("#!/bin/bash\nexit 3\n")
    fake.chmod(0o755)
    job = job_script(tmp_path, "--python", str(fake), "--seeds", "0")
    env = {**os.environ, "PATH": f"{fake_slurm_bin(tmp_path, 'RUNNING')}:{os.environ['PATH']}",
           "SLURM_ARRAY_TASK_ID": "0"}
    assert subprocess.run(["bash", str(job)], env=env, capture_output=True).returncode == 3
    assert not (tmp_path / "scontrol.args").exists()  # a failed run is not requeued


@pytest.mark.parametrize("restart_count, skip_done, resumed", [
    ("", False, False), ("1", False, True), ("", True, True)])  # fmt: skip
def test_slurm_task_resumes_its_checkpoint_when_restarted(tmp_path, restart_count, skip_done, resumed):
    runs = tmp_path / "runs"
    interrupted = runs / "push__furl_scratch_rho0.05__1__1700000000"
    interrupted.mkdir(parents=True)
    (interrupted / "checkpoint.pt").write_text("x")
    (runs / "push__furl_scratch_rho0.05__0__1700000000").mkdir()
    (runs / "push__furl_scratch_rho0.05__0__1700000000" / "checkpoint.pt").write_text("x")  # another task's
    job = job_script(tmp_path, "--python", "echo", "--seeds", "0 1", *(["--skip-done"] if skip_done else []))
    env = {**os.environ, "SLURM_ARRAY_TASK_ID": "1", "SLURM_RESTART_COUNT": restart_count}
    out = subprocess.run(["bash", str(job)], env=env, capture_output=True, text=True, check=True).stdout.splitlines()
    if resumed:
        assert out[0].startswith(f"resume: push__furl_scratch_rho0.05__1 from {interrupted}")
        assert out[1].endswith(f"--seed 1 --exp-name furl_scratch_rho0.05 --total-timesteps 500000 --output-dir {runs} "
                               f"--rho 0.05 --resume {interrupted}")
    else:
        assert len(out) == 2 and out[0].endswith("--rho 0.05") and "--resume" not in out[1]


def stage1_summary(root: Path, task: str, seed: int, unix_time: int, saved, asked=50):
    run_dir = root / f"{task}__furl_stage1_rho0.05__{seed}__{unix_time}"
    run_dir.mkdir(parents=True)
    summary = {"args": {"task": task, "seed": seed}, "positives_asked": asked}
    if saved is not None:
        summary["positives_saved"] = saved
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return run_dir


def test_stage1_reports_pairs_short_of_50_positives(tmp_path):
    runs = tmp_path / "runs"
    stage1_summary(runs, "push", 0, 1700000000, 50)
    stage1_summary(runs, "push", 1, 1700000000, 50)
    short = stage1_summary(runs, "push", 1, 1700000100, 37)  # the newer run of the pair counts
    stage1_summary(runs, "door-open", 0, 1700000000, None)  # a summary without the field
    (runs / "door-open__furl_stage1_rho0.05__1__1700000000").mkdir()  # no summary.json: not finished
    args = ("--tasks", "push door-open", "--seeds", "0 1", "--output-dir", str(runs), "--positives",
            str(tmp_path / "pos"))
    result = bench("stage1", "--python", "echo", *args)  # exit 0: check=True
    lines = result.stdout.splitlines()
    assert lines.index("all 4 runs done") < lines.index(next(line for line in lines if line.startswith("positive ")))
    report = [line.strip() for line in lines if line.startswith("  ")]
    assert report == [
        f"short: push seed 1: 37 of 50 saved (asked 50; {short}, {tmp_path}/pos/push__1.npz)",
        f"short: door-open seed 0: no positives_saved in its summary.json (asked 50; "
        f"{runs}/door-open__furl_stage1_rho0.05__0__1700000000, {tmp_path}/pos/door-open__0.npz)",
        "not finished: door-open seed 1 (no summary.json)",
    ]
    assert "positives: 1 of 4 task/seed pairs have 50, 2 short, 1 not finished" in lines

    for extra in (["--dry-run"], ["--slurm", "--dry-run"]):  # no runs, no report
        assert "positives:" not in bench("stage1", *extra, *args).stdout
    failed = bench("stage1", "--python", "false", *args, check=False)  # a failed run: still exit 1, with the report
    assert failed.returncode == 1 and "positives: 1 of 4 task/seed pairs have 50" in failed.stdout
