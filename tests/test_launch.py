"""benchmark/launch.py and benchmark/experiments.py: the commands of each experiment against the paper's protocol
(runs per table, flags, exp names), flag routing by what each script takes, per-task texts, --skip-done and resume,
local runs, the Slurm job script, the array task's preemption and requeue (with stand-in squeue / scontrol), the
Stage-2 dependency on a queued Stage 1 (with stand-in squeue / sbatch) and Stage 1's positives report. The same
paths on a real Slurm cluster: tests/test_slurm_cluster.py."""
import importlib.util
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TASKS = ["drawer-open", "door-open", "window-open", "window-close", "push", "button-press-topdown"]
SEEDS = ["0", "1", "2", "3"]
# The paper's Section V: (script, exp name, rho, lam) of each row, worked out from its tables
FURL, FUDRL, SAC = "sac_furl.py", "sac_fudrl.py", "sac_baseline.py"
GENERIC = "ablations/sac_fudrl_generic_baseline.py"
ROWS = {
    "stage1": {(FURL, "furl_stage1_rho0.05", "0.05", None)},
    "table1": {(FURL, "furl_scratch_rho0.05", "0.05", None)},
    "table2": {(FURL, f"furl_rho{rho}", rho, None) for rho in ["0.05", "0.25", "1.0", "2.0", "4.0"]},
    "table3": {(SAC, "sac", None, None), (FURL, "furl_rho1.0", "1.0", None)} | {
        (FUDRL, f"fudrl_rho0.05_lam{lam}", "0.05", lam) for lam in ["30", "80", "150"]},
    "table4": {(GENERIC, "fudrl_generic_rho0.05_lam80", "0.05", "80")},
    "table5": {("ablations/sac_fudrl_no_positional.py", "fudrl_nopos_rho0.05_lam80", "0.05", "80")},
    "table6": {(GENERIC, f"fudrl_generic_rho{rho}_lam{lam}", rho, lam)
               for rho, lam in [("0.05", "80"), ("1.0", "4"), ("2.0", "2")]},
    "table7": {("ablations/sac_fudrl_dir_only.py", "fudrl_dironly_rho0.05_lam30", "0.05", "30")},
}
RUNS = {"stage1": 24, "table1": 24, "table2": 120, "table3": 120, "table4": 24, "table5": 24, "table6": 72,
        "table7": 24}  # 6 tasks x 4 seeds x the rows; 408 runs in the six RAS tables and Table I / Stage 1
STAGE2 = ["table2", "table3", "table4", "table5", "table6", "table7"]


def load_launch():
    spec = importlib.util.spec_from_file_location("launch", ROOT / "benchmark" / "launch.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


launch_module = load_launch()


@pytest.fixture
def launch(monkeypatch, capfd):
    """launch(*args) -> (exit status, stdout, stderr) of the launcher run in this process (it changes to the
    repository root; the test's working directory comes back after)."""
    monkeypatch.chdir("/")

    def call(*args):
        capfd.readouterr()
        try:
            status = launch_module.main([str(a) for a in args])
        except SystemExit as e:
            status = e.code
        out, err = capfd.readouterr()
        return status, out, err

    return call


def parse(line: str) -> dict:
    """A command as {"python": ..., "script": ..., "--flag": value} (a flag given twice keeps the last)."""
    words = shlex.split(line)
    flags = {"python": words[0], "script": words[1]}
    for i, w in enumerate(words[2:], start=2):
        if w.startswith("--"):
            flags[w] = words[i + 1] if i + 1 < len(words) and not words[i + 1].startswith("--") else True
    return flags


@pytest.fixture
def commands(launch):
    def call(name, *args):
        status, out, err = launch(name, "--dry-run", *args)
        assert status == 0, err
        return [parse(line) for line in out.splitlines()]

    return call


@pytest.mark.parametrize("name", RUNS)
def test_runs_of_each_experiment_follow_the_paper(commands, name):
    cmds = commands(name)
    assert len(cmds) == RUNS[name]
    assert {(c["script"], c["--exp-name"], c.get("--rho"), c.get("--lam")) for c in cmds} == ROWS[name]
    assert sorted((c["--task"], c["--seed"], c["--exp-name"]) for c in cmds) == sorted(
        (t, s, row[1]) for t in TASKS for s in SEEDS for row in ROWS[name])
    assert all(c["--total-timesteps"] == "500000" and c["--output-dir"] == "runs" for c in cmds)
    python = ".venv/bin/python" if (ROOT / ".venv" / "bin" / "python").exists() else "python"
    assert all(c["python"] == python for c in cmds)
    for c in cmds:
        if name in STAGE2:  # the Stage-2 protocol: the same task and seed's 50 positive trajectories
            assert c["--preload-positives"] == f"positives/{c['--task']}__{c['--seed']}.npz"
            assert c["--num-preload"] == "50"
        else:
            assert "--preload-positives" not in c and "--num-preload" not in c
        if name == "stage1":  # stops after 50 successes and saves them where the Stage-2 tables look
            assert c["--save-positives"] == f"positives/{c['--task']}__{c['--seed']}.npz"
            assert c["--stop-after-successes"] == "50"
        else:
            assert "--save-positives" not in c


def test_exp_names_are_one_setting_each_and_known_to_the_report(commands):
    spec = importlib.util.spec_from_file_location("report", ROOT / "benchmark" / "report.py")
    report = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(report)
    known = {e for _, _, rows in report.TABLES.values() for e in rows}
    assert {row[1] for rows in ROWS.values() for row in rows} <= known
    by_name = {}
    for rows in ROWS.values():
        for script, exp_name, rho, lam in rows:
            by_name.setdefault(exp_name, set()).add((script, rho, lam))
    assert all(len(s) == 1 for s in by_name.values()), by_name  # table6's (0.05, 80) is table4's setting


def test_expert_positives_instead_of_stage1(commands):
    cmds = commands("stage1-expert", "--positives", "/p", "--num-positives", "3", "--tasks", "push", "--seeds", "0",
                    "--extra", "--vlm random:tiny --render-quality fast")
    # the tool takes no --exp-name, --total-timesteps or --output-dir: it gets none
    assert cmds == [{"python": cmds[0]["python"], "script": "tools/expert_positives.py", "--task": "push",
                     "--seed": "0", "--out": "/p/push__0.npz", "--episodes": "3", "--vlm": "random:tiny",
                     "--render-quality": "fast"}]


def test_options(commands):
    cmds = commands("table3", "--seeds", "1", "--tasks", "push", "door-open-v3", "--output-dir", "/tmp/x",
                    "--positives", "/p", "--python", "py", "--budget", "1000", "--num-positives", "7")
    assert len(cmds) == 2 * 5
    assert {(c["--task"], c["--seed"]) for c in cmds} == {("push", "1"), ("door-open", "1")}
    assert all(c["python"] == "py" and c["--output-dir"] == "/tmp/x" and c["--total-timesteps"] == "1000"
               for c in cmds)
    assert all(c["--preload-positives"] == f"/p/{c['--task']}__1.npz" and c["--num-preload"] == "7" for c in cmds)
    cmds = commands("table3", "--exp-names", "sac", "fudrl_rho0.05_lam80", "--seeds", "2", "--tasks", "push")
    assert [(c["script"], c["--exp-name"]) for c in cmds] == [(SAC, "sac"), (FUDRL, "fudrl_rho0.05_lam80")]


def test_extra_goes_to_the_scripts_that_take_it(launch):
    status, out, err = launch("table3", "--dry-run", "--seeds", "0", "--tasks", "push",
                              "--extra", "--vlm random:tiny --no-cuda --render-quality=fast")
    lines = out.splitlines()
    by_script = {parse(line)["script"]: line for line in lines}
    assert by_script[SAC].endswith("--num-preload 50 --no-cuda")  # no VLM flags for SAC
    for line in lines:
        if parse(line)["script"] != SAC:
            assert line.endswith("--num-preload 50 --vlm random:tiny --no-cuda --render-quality=fast")
    assert "note: --vlm goes to the runs of sac_fudrl.py, sac_furl.py, not to those of sac_baseline.py" in err
    # last, so that it wins over the launcher's own flags
    status, out, _ = launch("table1", "--dry-run", "--seeds", "0", "--tasks", "push", "--extra",
                            "--total-timesteps 2000 --goal-text 'push it'")
    assert out.strip().endswith("--rho 0.05 --total-timesteps 2000 --goal-text 'push it'")


@pytest.mark.parametrize("args, message", [
    (("table3", "--extra", "--vlm-chekpoint m.pt"),
     "error: --extra --vlm-chekpoint: no script of table3 takes it (sac_baseline.py, sac_fudrl.py, sac_furl.py)\n"),
    (("table4", "--extra", "--baseline-text 'open door'"),  # the generic l_b is fixed in that ablation
     "error: --extra --baseline-text: no script of table4 takes it (ablations/sac_fudrl_generic_baseline.py)\n"),
    (("table1", "--extra", "--goal-text 'open"), "error: --extra \"--goal-text 'open\": No closing quotation\n"),
    (("table9",), "error: unknown experiment 'table9': one of stage1, stage1-expert, table1, table2, table3, "
                  "table4, table5, table6, table7, or positives\n"),
    (("table1", "--tasks", "door-opne"), "error: unknown task 'door-opne': not a MetaWorld v3 task (closest: "),
    (("table1", "--workers", "0"), "error: --workers must be a positive integer, got 0\n"),
    (("table3", "--exp-names", "sac", "fudrl"),
     "error: --exp-names fudrl: not a row of table3 (sac, furl_rho1.0, fudrl_rho0.05_lam30, fudrl_rho0.05_lam80, "
     "fudrl_rho0.05_lam150)\n"),
    (("table3", "--tasks", "door-close", "--goal-texts", "door-close=close a door"),
     "error: task 'door-close' has no baseline text l_b for sac_fudrl.py: give it with --baseline-texts "
     "door-close='...' or in --texts-file ({\"door-close\": {\"baseline_text\": \"...\"}})\n"),
    (("table1", "--tasks", "push", "--goal-texts", "puhs=push it"),
     "error: texts are given for 'puhs', which is not in --tasks (push)\n"),
    (("table1", "--goal-texts", "push"), "error: --goal-texts takes TASK=TEXT, not 'push'\n"),
])  # fmt: skip
def test_bad_input_is_one_line_before_anything_starts(launch, tmp_path, args, message):
    status, out, err = launch(*args, "--output-dir", tmp_path, "--python", "echo")
    assert status == 2 and out == ""
    assert err.startswith(message) and err.count("\n") == 1, err
    assert list(tmp_path.iterdir()) == []


def test_per_task_texts(launch, tmp_path):
    texts = tmp_path / "texts.json"
    texts.write_text(json.dumps({"door-close": {"goal_text": "close a door", "baseline_text": "open door"}}))
    status, out, err = launch("table3", "--dry-run", "--tasks", "door-close", "push", "--seeds", "0",
                              "--texts-file", texts, "--goal-texts", "push=shove the puck")
    assert status == 0, err
    cmds = [parse(line) for line in out.splitlines()]
    for c in cmds:
        if c["script"] == SAC:
            assert "--goal-text" not in c and "--baseline-text" not in c
        elif c["--task"] == "door-close":
            assert c["--goal-text"] == "close a door"
            assert c.get("--baseline-text") == ("open door" if c["script"] == FUDRL else None)
        else:  # push: the given goal text, its own baseline text (the script's default)
            assert c["--goal-text"] == "shove the puck" and "--baseline-text" not in c
    # the generic-baseline ablation fixes l_b: only the goal text goes to it
    status, out, _ = launch("table4", "--dry-run", "--tasks", "door-close", "--seeds", "0", "--texts-file", texts)
    assert out.strip().endswith("--num-preload 50 --goal-text 'close a door'")
    texts.write_text(json.dumps({"door-close": {"goal_text": "close a door"}}))  # no l_b for FuD-RL
    status, _, err = launch("table3", "--dry-run", "--tasks", "door-close", "--texts-file", texts)
    assert status == 2 and "task 'door-close' has no baseline text l_b for sac_fudrl.py" in err


def make_dir(root: Path, key: str, unix_time: int, *files) -> Path:
    d = root / f"{key}__{unix_time}"
    d.mkdir(parents=True)
    for f in files:
        (d / f).write_text("x")
    return d


def test_skip_done_skips_finished_runs_and_resumes_interrupted_ones(launch, tmp_path):
    key = "push__furl_scratch_rho0.05__{}"
    make_dir(tmp_path, key.format(0), 1700000000, "checkpoint.pt", "summary.json")  # finished: skipped
    make_dir(tmp_path, key.format(1), 1700000000, "checkpoint.pt")  # interrupted twice: the newer is resumed
    newest = make_dir(tmp_path, key.format(1), 1700000200, "checkpoint.pt")
    make_dir(tmp_path, key.format(1), 1700000300)  # newer, but no checkpoint to resume from
    make_dir(tmp_path, key.format(2), 1700000000)  # no checkpoint, no summary: runs again from scratch
    args = ("table1", "--dry-run", "--tasks", "push", "--output-dir", tmp_path)
    status, out, err = launch(*args, "--skip-done")
    cmds = [parse(line) for line in out.splitlines()]
    assert [c["--seed"] for c in cmds] == ["1", "2", "3"]
    assert out.splitlines()[0].endswith(f"--rho 0.05 --resume {newest}")  # the same command, plus --resume
    assert "--resume" not in cmds[1] and "--resume" not in cmds[2]
    assert f"resume: push furl_scratch_rho0.05 seed 1 from {newest}\n" in err
    assert "skip (done): push furl_scratch_rho0.05 seed 0\n" in err
    status, out, _ = launch(*args)  # without --skip-done: every run, fresh
    assert len(out.splitlines()) == 4 and "--resume" not in out
    for seed in (1, 2, 3):
        make_dir(tmp_path, key.format(seed), 1700000400, "summary.json")
    status, out, err = launch(*args, "--skip-done")
    assert status == 0 and out == "" and err.endswith("nothing to run: every run is done\n")


def test_local_runs_print_each_command_then_run_it(launch, tmp_path):
    status, out, _ = launch("table1", "--python", "echo", "--seeds", "0", "1", "--tasks", "push", "--output-dir",
                            tmp_path)
    lines = out.splitlines()
    assert status == 0
    assert lines[0].startswith("[1/2] echo sac_furl.py --task push --seed 0 ") and lines[1] == lines[0][11:]
    assert lines[-1] == "all 2 runs done"

    status, out, _ = launch("table1", "--python", "echo", "--seeds", "0", "1", "2", "--tasks", "push", "--workers",
                            "2", "--output-dir", tmp_path)
    assert status == 0 and out.count("echo sac_furl.py") == 3
    logs = sorted((tmp_path / "logs").iterdir())
    assert [p.name for p in logs] == [f"push__furl_scratch_rho0.05__{s}.log" for s in range(3)]
    assert logs[2].read_text().startswith("sac_furl.py --task push --seed 2 ")


def test_a_failed_local_run_is_reported_at_the_end_and_the_others_run(launch, tmp_path):
    fake = tmp_path / "fakepython"  # fails for seed 1 only
    fake.write_text(f'#!/bin/bash\n[[ " $* " == *" --seed 1 "* ]] && exit 3\necho "$5" >>{tmp_path}/ran\n')
    fake.chmod(0o755)
    status, out, err = launch("table1", "--python", fake, "--seeds", "0", "1", "2", "--tasks", "push",
                              "--workers", "2", "--output-dir", tmp_path / "runs")
    assert status == 1
    assert sorted((tmp_path / "ran").read_text().split()) == ["0", "2"]
    assert err.splitlines()[-2].startswith(f"failed (3): {fake} sac_furl.py --task push --seed 1 ")
    assert err.splitlines()[-1] == "1 of 3 runs failed"


def test_stage2_runs_here_need_the_positives_files(launch, tmp_path):
    args = ("table2", "--python", "echo", "--tasks", "push", "--seeds", "0", "--positives", tmp_path,
            "--output-dir", tmp_path)
    status, out, err = launch(*args)
    assert status == 1 and out == ""
    assert err == (f"error: missing positives file(s) {tmp_path}/push__0.npz: run `benchmark/launch.py stage1` "
                   "first, or point --positives at the folder that holds them\n")
    (tmp_path / "push__0.npz").write_bytes(b"")
    status, out, _ = launch(*args)
    assert status == 0 and out.count("echo sac_furl.py") == 5


def test_slurm_job_script(launch, tmp_path):
    status, out, _ = launch("table3", "--slurm", "--dry-run", "--partition", "gpu", "--gpus-per-task", "2", "--time",
                            "1:00:00", "--mem", "8G", "--cpus", "3", "--max-running", "10", "--signal-lead", "90",
                            "--output-dir", tmp_path)
    assert out.startswith("#!/bin/bash\n")
    for line in ["--array=0-119%10", "--partition=gpu", "--gpus-per-task=2", "--time=1:00:00", "--mem=8G",
                 "--cpus-per-task=3", "--requeue", "--signal=B:TERM@90", "--open-mode=append",
                 f"--output={tmp_path}/slurm/%x_%A_%a.out"]:
        assert f"#SBATCH {line}\n" in out
    assert out.count("# array task ") == 120 and out.count("sac_fudrl.py --task") == 72
    assert subprocess.run(["bash", "-n"], input=out, text=True).returncode == 0
    status, out, _ = launch("table1", "--slurm", "--dry-run", "--gpus-per-task", "0")
    assert "#SBATCH --gpus-per-task" not in out and "#SBATCH --array=0-23\n" in out
    assert "#SBATCH --signal=B:TERM@300\n" in out  # five minutes before the limit by default


def fake_slurm(tmp_path: Path, squeue_out: str = "", sbatch_id: str = "78") -> dict:
    """PATH with stand-ins: squeue prints `squeue_out`, sbatch and scontrol record their arguments."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(exist_ok=True)
    (bin_dir / "squeue").write_text(f"#!/bin/bash\necho \"$@\" >>{tmp_path}/squeue.args\nprintf '{squeue_out}'\n")
    (bin_dir / "sbatch").write_text(f'#!/bin/bash\necho "$@" >>{tmp_path}/sbatch.args\necho "{sbatch_id};c"\n')
    (bin_dir / "scontrol").write_text(f'#!/bin/bash\necho "$@" >>{tmp_path}/scontrol.args\n')
    for f in bin_dir.iterdir():
        f.chmod(0o755)
    return {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}"}


def test_stage2_submission_waits_for_the_queued_stage1(launch, tmp_path, monkeypatch):
    runs, pos = tmp_path / "runs", tmp_path / "pos"
    common = ("--tasks", "push", "--seeds", "0", "1", "--output-dir", runs, "--positives", pos, "--gpus-per-task", 0)
    monkeypatch.setenv("PATH", fake_slurm(tmp_path, sbatch_id="77")["PATH"])
    status, out, err = launch("stage1", "--slurm", "--max-running", "1", *common)
    assert status == 0, err
    script = next((runs / "slurm").glob("stage1_*.sbatch"))
    assert out.splitlines() == [
        "submitted job 77: stage1, 2 array tasks, at most 1 at once",
        f"job script {script}, logs {runs}/slurm/fudrl-stage1_77_*.out",
        "progress: squeue -j 77   (afterwards: sacct -j 77 -X)"]
    assert (tmp_path / "sbatch.args").read_text() == f"--parsable {script}\n"
    assert "#SBATCH --array=0-1%1\n" in script.read_text()

    # squeue lists the Stage-1 array (its job script names the job file): the Stage-2 table depends on it
    (tmp_path / "sbatch.args").unlink()
    monkeypatch.setenv("PATH", fake_slurm(tmp_path, squeue_out=f"77|{script}\\n5|/elsewhere/job.sh\\n")["PATH"])
    status, out, err = launch("table7", "--slurm", *common)
    assert status == 0, err
    table7 = next((runs / "slurm").glob("table7_*.sbatch"))
    assert (tmp_path / "sbatch.args").read_text() == f"--parsable --dependency=afterany:77 {table7}\n"
    assert out.splitlines()[0] == "submitted job 78: table7, 2 array tasks, after job(s) 77 (Stage 1: its positives files)"

    # the positives there: no dependency; neither there nor queued: an error, nothing submitted
    pos.mkdir(exist_ok=True)
    for seed in (0, 1):
        (pos / f"push__{seed}.npz").write_bytes(b"")
    (tmp_path / "sbatch.args").unlink()
    assert launch("table7", "--slurm", *common)[0] == 0
    assert "--dependency" not in (tmp_path / "sbatch.args").read_text()
    (pos / "push__1.npz").unlink()
    (tmp_path / "sbatch.args").unlink()
    monkeypatch.setenv("PATH", fake_slurm(tmp_path, squeue_out="")["PATH"])
    status, out, err = launch("table7", "--slurm", *common)
    assert status == 1 and not (tmp_path / "sbatch.args").exists()
    assert err.startswith(f"error: missing positives file {pos}/push__1.npz, and no queued or running job of yours "
                          "writes it: submit `benchmark/launch.py stage1 --slurm` first")


def job_file(tmp_path: Path, runs: list, **job) -> Path:
    path = tmp_path / "job.json"
    path.write_text(json.dumps({"experiment": "table1", "output_dir": str(tmp_path / "runs"), "submitted_at": 0,
                                "skip_done": False, "after": [], "num_positives": 50, "runs": runs, **job}))
    return path


def run_entry(argv: list, key: str = "push__furl_scratch_rho0.05__1", **entry) -> dict:
    return {"key": key, "task": "push", "seed": 1, "argv": argv, "resumable": True, "writes": None, "reads": None,
            **entry}


def array_task(job: Path, env: dict, task_id: int = 0, **kwargs):
    env = {**env, "SLURM_ARRAY_TASK_ID": str(task_id), "SLURM_ARRAY_JOB_ID": "123", **kwargs}
    return subprocess.Popen([sys.executable, str(ROOT / "benchmark" / "launch.py"), "array-task", str(job)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


@pytest.mark.parametrize("state, requeued", [("RUNNING", True), ("COMPLETING", False)])
def test_array_task_passes_sigterm_on_and_requeues(tmp_path, state, requeued):
    # a run that, on SIGTERM, "writes its checkpoint" and exits with 143, as the scripts do
    fake = tmp_path / "fakepython"
    fake.write_text(f'#!/bin/bash\ntrap \'echo "run: SIGTERM, checkpoint written"; exit 143\' TERM\n'
                    f'touch {tmp_path}/started\nfor i in $(seq 300); do sleep 0.1; done\necho "run: not stopped"\n')
    fake.chmod(0o755)
    job = job_file(tmp_path, [run_entry(["true"]), run_entry([str(fake), "sac_furl.py", "--seed", "1"])])
    proc = array_task(job, fake_slurm(tmp_path, squeue_out=state), task_id=1)
    end = time.time() + 120
    while not (tmp_path / "started").exists() and time.time() < end:  # its trap set
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)  # what --signal=B:TERM@LEAD sends the batch shell
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 143, out
    assert out.splitlines()[0] == f"{fake} sac_furl.py --seed 1"
    assert "run: SIGTERM, checkpoint written" in out and "not stopped" not in out
    assert (tmp_path / "squeue.args").read_text() == "-h -j 123_1 -o %T\n"
    if requeued:
        assert (tmp_path / "scontrol.args").read_text() == "requeue 123_1\n"
    else:  # scancel: SIGTERM too, but the job is no longer RUNNING
        assert not (tmp_path / "scontrol.args").exists() and f"not requeued: job 123_1 is {state}" in out


def test_array_task_exit_status_without_preemption(tmp_path):
    job = job_file(tmp_path, [run_entry(["bash", "-c", "exit 3"])])
    proc = array_task(job, fake_slurm(tmp_path, squeue_out="RUNNING"))
    proc.communicate(timeout=30)
    assert proc.returncode == 3 and not (tmp_path / "scontrol.args").exists()  # a failed run is not requeued


@pytest.mark.parametrize("restarts, skip_done, resumed", [("", False, False), ("1", False, True), ("", True, True)])
def test_array_task_resumes_its_run_folder_when_restarted(tmp_path, restarts, skip_done, resumed):
    runs = tmp_path / "runs"
    old = make_dir(runs, "push__furl_scratch_rho0.05__1", 1600000000, "checkpoint.pt")  # before the submission
    folder = make_dir(runs, "push__furl_scratch_rho0.05__1", 1700000000, "checkpoint.pt")
    make_dir(runs, "push__furl_scratch_rho0.05__0", 1700000100, "checkpoint.pt")  # another run's
    job = job_file(tmp_path, [run_entry(["echo", "run"])], submitted_at=1650000000, skip_done=skip_done)
    out, _ = array_task(job, os.environ, SLURM_RESTART_COUNT=restarts).communicate(timeout=30)
    if resumed:
        assert out.splitlines() == [f"resume: push__furl_scratch_rho0.05__1 from {folder} (restart {restarts or 0})",
                                    f"echo run --resume {folder}", f"run --resume {folder}"]
    else:
        assert out.splitlines() == ["echo run", "run"]
    assert old.exists()


def test_array_task_of_a_finished_run_is_not_run_again(tmp_path):
    runs = tmp_path / "runs"
    make_dir(runs, "push__furl_scratch_rho0.05__1", 1700000000, "checkpoint.pt", "summary.json")
    job = job_file(tmp_path, [run_entry(["echo", "run"])], submitted_at=1650000000)
    proc = array_task(job, os.environ, SLURM_RESTART_COUNT="2")
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0
    assert out == "done already: push__furl_scratch_rho0.05__1 (restart 2): not run again\n"


def test_array_task_without_its_positives_fails_in_one_line(tmp_path):
    missing = tmp_path / "pos" / "push__1.npz"
    job = job_file(tmp_path, [run_entry(["echo", "run"], reads=str(missing))], after=["77"])
    proc = array_task(job, os.environ)
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 1
    assert out == (f"error: {missing} is missing: Stage 1 of push seed 1 (job 77) came short of 50 positive "
                   "episodes or failed; nothing is trained without them\n")


def stage1_summary(root: Path, task: str, seed: int, unix_time: int, saved, asked=50) -> Path:
    run_dir = make_dir(root, f"{task}__furl_stage1_rho0.05__{seed}", unix_time)
    summary = {"args": {"task": task, "seed": seed}, "positives_asked": asked}
    if saved is not None:
        summary["positives_saved"] = saved
    (run_dir / "summary.json").write_text(json.dumps(summary))
    return run_dir


def test_stage1_reports_pairs_short_of_50_positives(launch, tmp_path):
    runs = tmp_path / "runs"
    stage1_summary(runs, "push", 0, 1700000000, 50)
    stage1_summary(runs, "push", 1, 1700000000, 50)
    short = stage1_summary(runs, "push", 1, 1700000100, 37)  # the newer run of the pair counts
    stage1_summary(runs, "door-open", 0, 1700000000, None)  # a summary without the field
    (runs / "door-open__furl_stage1_rho0.05__1__1700000000").mkdir()  # no summary.json: not finished
    args = ("--tasks", "push", "door-open", "--seeds", "0", "1", "--output-dir", runs, "--positives", tmp_path / "pos")
    expected = [
        f"short: push seed 1: 37 of 50 saved (asked 50; {short}, {tmp_path}/pos/push__1.npz)",
        f"short: door-open seed 0: no positives_saved in its summary.json (asked 50; "
        f"{runs}/door-open__furl_stage1_rho0.05__0__1700000000, {tmp_path}/pos/door-open__0.npz)",
        "not finished: door-open seed 1 (no summary.json)",
    ]
    status, out, _ = launch("positives", *args)
    lines = out.splitlines()
    assert status == 0 and [line.strip() for line in lines if line.startswith("  ")] == expected
    assert "positives: 1 of 4 task/seed pairs have 50, 2 short, 1 not finished" in lines

    status, out, _ = launch("stage1", "--python", "echo", *args)  # after local runs, the same report
    lines = out.splitlines()
    assert status == 0 and lines.index("all 4 runs done") < lines.index("positives: 1 of 4 task/seed pairs have 50, "
                                                                         "2 short, 1 not finished")
    failed = launch("stage1", "--python", "false", *args)  # a failed run: exit 1, with the report
    assert failed[0] == 1 and "positives: 1 of 4 task/seed pairs have 50" in failed[1]
    for extra in (["--dry-run"], ["--slurm", "--dry-run"]):  # no runs, no report
        assert "positives:" not in launch("stage1", *extra, *args)[1]
