"""The benchmark/*.sh scripts: dry runs print one command per (task, seed, setting), with the paper's flags."""
import importlib.util
import os
import shlex
import subprocess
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
