"""fudrl_utils.run_folder, pinned by hand: the commit and dirty flag of a small git repository each test makes (the
expected hash from the test's own `git rev-parse HEAD`), the package versions (from importlib.metadata), start.json and
summary.json (their fields against the values passed in), the run folder's name, and the start block's lines."""
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from datetime import datetime
from importlib import metadata
from pathlib import Path
from typing import Optional

import pytest
import torch

from fudrl_utils import PROJECT_VERSION, errors, hardware, records, run_folder
from fudrl_utils.metrics import PAPER_RAS_BUDGETS

# ---------------------------------------------------------------------------------------------------------------
# git_state on a repository the test makes


@pytest.fixture
def git_env(tmp_path, monkeypatch):
    """git as a fresh user: no global or system config, no repository above tmp_path, no GIT_DIR from outside; the
    process's own folder is a plain folder (not the repository under test)."""
    monkeypatch.setenv("GIT_CONFIG_GLOBAL", os.devnull)
    monkeypatch.setenv("GIT_CONFIG_NOSYSTEM", "1")
    monkeypatch.setenv("GIT_CEILING_DIRECTORIES", str(tmp_path))
    for name in ("GIT_DIR", "GIT_WORK_TREE", "GIT_INDEX_FILE", "GIT_OBJECT_DIRECTORY"):
        monkeypatch.delenv(name, raising=False)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    return tmp_path


def git(repo: Path, *cmd) -> str:
    return subprocess.run(["git", "-c", "user.name=T", "-c", "user.email=t@example.com", "-c", "commit.gpgsign=false",
                           *cmd], cwd=repo, capture_output=True, text=True, check=True).stdout.strip()


def make_repo(root: Path) -> Path:
    """A repository laid out like the project's checkout: fudrl_utils/run_folder.py one level below its top, a
    tracked README.md, one commit."""
    repo = root / "repo"
    (repo / "fudrl_utils").mkdir(parents=True)
    (repo / "README.md").write_text("first\n")
    (repo / "fudrl_utils" / "run_folder.py").write_text("# stand-in\n")
    git(repo, "init", "-q")
    git(repo, "add", "README.md", "fudrl_utils/run_folder.py")
    git(repo, "commit", "-q", "-m", "first")
    return repo


def state_of(repo_or_folder: Path, monkeypatch) -> dict:
    """git_state as if run_folder.py sat in `repo_or_folder`/fudrl_utils (it looks at the checkout it lives in)."""
    monkeypatch.setattr(run_folder, "__file__", str(repo_or_folder / "fudrl_utils" / "run_folder.py"))
    return run_folder.git_state()


def test_git_state_of_a_clean_checkout_is_its_head_and_not_dirty_untracked_files_aside(git_env, monkeypatch):
    """The checkout's HEAD (the test's own `git rev-parse HEAD`, 40 hex digits) and git_dirty False: an untracked
    file (a run folder, a log) is no change to the code. git runs in the checkout, not in the process's folder (the
    test's cwd is a plain folder elsewhere), and not in the folder above the checkout."""
    repo = make_repo(git_env)
    (repo / "runs").mkdir()
    (repo / "runs" / "log.txt").write_text("untracked\n")
    head = git(repo, "rev-parse", "HEAD")
    assert len(head) == 40 and int(head, 16) >= 0
    assert state_of(repo, monkeypatch) == {"git_commit": head, "git_dirty": False}


def test_git_state_says_dirty_when_a_tracked_file_changed_or_a_change_is_staged(git_env, monkeypatch):
    """A tracked file edited and not committed: git_dirty True, the commit still HEAD's. A new file added to the
    index (staged, not committed) is a change too."""
    repo = make_repo(git_env)
    head = git(repo, "rev-parse", "HEAD")
    (repo / "README.md").write_text("changed\n")
    assert state_of(repo, monkeypatch) == {"git_commit": head, "git_dirty": True}
    git(repo, "checkout", "--", "README.md")
    assert state_of(repo, monkeypatch) == {"git_commit": head, "git_dirty": False}  # back as committed
    (repo / "new.py").write_text("x = 1\n")
    git(repo, "add", "new.py")
    assert state_of(repo, monkeypatch) == {"git_commit": head, "git_dirty": True}
    git(repo, "commit", "-q", "-m", "second")
    second = git(repo, "rev-parse", "HEAD")
    assert second != head
    assert state_of(repo, monkeypatch) == {"git_commit": second, "git_dirty": False}  # the new HEAD, clean


def test_git_state_outside_a_repository_is_none_none(git_env, monkeypatch):
    """A copy of the code that is no git checkout (an unpacked archive): both fields None, the dirty flag not a
    False that would claim a clean tree."""
    plain = git_env / "plain"
    (plain / "fudrl_utils").mkdir(parents=True)
    assert state_of(plain, monkeypatch) == {"git_commit": None, "git_dirty": None}


def test_git_state_of_a_repository_without_a_commit_is_none_none(git_env, monkeypatch):
    """`git init` and nothing committed: there is no HEAD to record, so None, None as outside git (git rev-parse
    HEAD fails there and prints its argument, "HEAD", back)."""
    repo = git_env / "repo"
    (repo / "fudrl_utils").mkdir(parents=True)
    git(repo, "init", "-q")
    assert state_of(repo, monkeypatch) == {"git_commit": None, "git_dirty": None}


def test_git_state_without_git_on_the_path_is_none_none(git_env, monkeypatch):
    """No git program at all (PATH holds only an empty folder): no error, the same two keys, both None."""
    repo = make_repo(git_env)
    empty = git_env / "no-programs"
    empty.mkdir()
    monkeypatch.setenv("PATH", str(empty))
    assert state_of(repo, monkeypatch) == {"git_commit": None, "git_dirty": None}


def test_git_state_bounds_its_wait_for_git(git_env, monkeypatch):
    """Each git call has a finite timeout (a hung git, e.g. on a stale network mount or a lock, must not hang the
    run's start): every subprocess.run that git_state makes is given a timeout of some seconds, not None."""
    repo = make_repo(git_env)
    seen = []
    real_run = subprocess.run

    def spy(*args, **kwargs):
        seen.append(kwargs.get("timeout"))
        return real_run(*args, **kwargs)

    monkeypatch.setattr(subprocess, "run", spy)
    assert state_of(repo, monkeypatch)["git_dirty"] is False
    assert len(seen) == 2  # rev-parse, then status
    assert all(t is not None and 0 < t <= 60 for t in seen)


# ---------------------------------------------------------------------------------------------------------------
# package_versions


def test_package_versions_are_the_installed_ones(monkeypatch):
    """The keys python, project, the five packages by their distribution names, torch and cuda; each version as
    importlib.metadata gives it, python's from sys.version_info, torch's and its CUDA build's from torch (the
    CUDA version set here to 12.8 so that a CPU build's None cannot hide it)."""
    monkeypatch.setattr(torch.version, "cuda", "12.8")
    expected = {"python": "{}.{}.{}".format(*sys.version_info[:3]), "project": PROJECT_VERSION}
    for pkg in ("metaworld", "mujoco", "gymnasium", "open_clip_torch", "numpy"):
        expected[pkg] = metadata.version(pkg)
    expected.update(torch=torch.__version__, cuda="12.8")
    assert all(isinstance(expected[pkg], str) for pkg in ("metaworld", "mujoco", "numpy"))  # installed here
    assert run_folder.package_versions() == expected


def test_package_versions_a_missing_package_is_none(monkeypatch):
    """A package not installed is recorded as None (JSON null), not an empty string, and the others keep their
    versions."""
    real_version = metadata.version

    def version(name):
        if name == "open_clip_torch":
            raise metadata.PackageNotFoundError(name)
        return real_version(name)

    monkeypatch.setattr(metadata, "version", version)
    got = run_folder.package_versions()
    assert got["open_clip_torch"] is None
    assert got["numpy"] == real_version("numpy")


# ---------------------------------------------------------------------------------------------------------------
# start.json and summary.json


@dataclass
class Args:
    task: str = "no-such-paper-task"
    exp_name: str = "pin"
    seed: int = 3
    output_dir: str = "runs"
    resume: Optional[str] = None
    cuda: bool = True
    total_timesteps: int = 1500
    ras_window: int = 2


FIXED = {"git_commit": "c" * 40, "git_dirty": True}


def test_start_json_records_the_start_time_with_its_utc_offset_laid_out_for_reading(tmp_path, monkeypatch):
    """start.json's "started": an ISO 8601 local time to the second with its UTC offset (e.g.
    2025-01-31T14:05:09+0100), between the clock read before and after the call; the file is the record with one
    field a line, two-space indentation (what json.dumps(record, indent=2) gives for its own content)."""
    monkeypatch.setattr(run_folder, "git_state", lambda: dict(FIXED))
    before = datetime.now().astimezone().replace(microsecond=0)
    start = run_folder.write_start(tmp_path, Args())
    after = datetime.now().astimezone()
    started = datetime.strptime(start["started"], "%Y-%m-%dT%H:%M:%S%z")
    assert before <= started <= after
    assert started.utcoffset() == before.utcoffset()
    assert start["started"][10] == "T" and start["started"][-5] in "+-"  # ...T...+HHMM
    text = (tmp_path / "start.json").read_text()
    assert json.loads(text) == start == {**FIXED, "started": start["started"], "args": {
        "task": "no-such-paper-task", "exp_name": "pin", "seed": 3, "output_dir": "runs", "resume": None,
        "cuda": True, "total_timesteps": 1500, "ras_window": 2}}
    lines = text.splitlines()
    assert lines[0] == "{" and lines[1] == f'  "git_commit": "{"c" * 40}",' and lines[-1] == "}"
    assert text == json.dumps(json.loads(text), indent=2)


def summary_of(tmp_path, monkeypatch, task: str, wall_time: float) -> dict:
    monkeypatch.setattr(run_folder, "git_state", lambda: dict(FIXED))
    run_folder.write_start(tmp_path, Args(task=task))
    log = records.EpisodeLog(tmp_path / "episodes.csv", ["global_step", "episode", "success"])
    for e, success in enumerate([0, 1, 0]):
        log.write({"global_step": 500 * (e + 1), "episode": e + 1, "success": success})
    try:
        return run_folder.write_summary(tmp_path, Args(task=task), log, 7.5, wall_time, {"note": "n"})
    finally:
        log.close()


def test_summary_of_a_task_without_a_paper_budget(tmp_path, monkeypatch):
    """A task the paper gives no budget for: paper_budget and ras_at_paper_budget None (no KeyError). ras_window is
    the run's (2); wall_time_s is rounded to a tenth of a second (12.36 s -> 12.4); the start record's commit and
    flag, and no git_at_end when the tree did not change."""
    assert "no-such-paper-task" not in PAPER_RAS_BUDGETS
    summary = summary_of(tmp_path, monkeypatch, "no-such-paper-task", 12.36)
    assert (summary["paper_budget"], summary["ras_at_paper_budget"]) == (None, None)
    assert summary["ras_window"] == 2
    assert summary["wall_time_s"] == 12.4
    # budget 1500: the episode ending at 1500 (the third); RAS over episodes 2-3 = (1 + 0) / 2
    assert (summary["episodes"], summary["ras_at_budget"], summary["ttfs"], summary["sps"]) == (3, 0.5, 2, 7.5)
    assert (summary["git_commit"], summary["git_dirty"], summary["note"]) == ("c" * 40, True, "n")
    assert "git_at_end" not in summary
    assert json.loads((tmp_path / "summary.json").read_text()) == summary


def test_summary_json_is_laid_out_for_reading_and_no_temporary_file_is_left(tmp_path, monkeypatch):
    """summary.json is the summary with one field a line, two-space indentation; it is written to summary.json.tmp
    then renamed (the project's `<file>.tmp` convention), so a summary.json.tmp that a killed earlier write left is
    taken over: the folder ends with summary.json and no .tmp file."""
    (tmp_path / "summary.json.tmp").write_text('{"half": ')  # a killed earlier write's leftover
    summary = summary_of(tmp_path, monkeypatch, "door-open", 3.0)
    text = (tmp_path / "summary.json").read_text()
    assert json.loads(text) == summary
    assert text.splitlines()[:2] == ["{", '  "args": {'] and text.splitlines()[2].startswith('    "task"')
    assert text == json.dumps(json.loads(text), indent=2)
    assert not list(tmp_path.glob("*.tmp"))


# ---------------------------------------------------------------------------------------------------------------
# make_run_dir and open_run


def test_make_run_dir_fails_with_a_message_naming_the_run_and_the_folder(tmp_path, monkeypatch):
    """When no new folder can be made (here every mkdir of a run folder finds one there), a usage error naming the
    run and the output folder, not a crash and not a reused folder."""
    parent = tmp_path / "out"
    parent.mkdir()
    real_mkdir = Path.mkdir

    def mkdir(self, *args, **kwargs):
        if self.parent == parent:
            raise FileExistsError(str(self))
        return real_mkdir(self, *args, **kwargs)

    monkeypatch.setattr(Path, "mkdir", mkdir)
    with pytest.raises(errors.UsageError) as caught:
        run_folder.make_run_dir(str(parent), "door-open__x__0__1")
    assert "cannot create a new run folder for 'door-open__x__0__1'" in str(caught.value)
    assert repr(str(parent)) in str(caught.value)


def test_open_run_warns_when_cuda_was_asked_for_and_the_run_is_on_the_cpu(tmp_path, monkeypatch, capsys):
    """open_run passes the run's --cuda to the start block: CUDA asked for (the default) on a CPU device prints the
    "CUDA is not available" line; --no-cuda does not. The folder is named task__exp_name__seed__time."""
    monkeypatch.setattr(run_folder, "git_state", lambda: dict(FIXED))
    run_dir, info = run_folder.open_run(Args(output_dir=str(tmp_path), cuda=True), torch.device("cpu"), None)
    assert "CUDA is not available: THIS RUN IS ON THE CPU" in capsys.readouterr().out
    assert run_dir.parent == tmp_path and run_dir.name.startswith("no-such-paper-task__pin__3__")
    assert abs(int(run_dir.name.rsplit("__", 1)[1]) - time.time()) < 60
    assert info["run_dir"] == str(run_dir) and (run_dir / "start.json").is_file()
    run_folder.open_run(Args(output_dir=str(tmp_path), cuda=False), torch.device("cpu"), None)
    assert "CUDA is not available" not in capsys.readouterr().out


# ---------------------------------------------------------------------------------------------------------------
# start_block


def block(monkeypatch, capsys, device, cuda_asked, cores, load, bf16=True, extra=None, run_dir="/runs/x"):
    monkeypatch.setattr(os, "cpu_count", lambda: cores)
    monkeypatch.setattr(os, "getloadavg", lambda: (load, load + 0.25, load + 0.5))  # 1, 5 and 15 min differ
    monkeypatch.setattr(hardware, "cpu_has_bf16", lambda: bf16)
    monkeypatch.setattr(hardware, "device_name", lambda d: "NVIDIA Test GPU" if d.type == "cuda" else "CPU: Test Chip")
    info = run_folder.start_block(Path(run_dir), device, cuda_asked, extra)
    return info, capsys.readouterr().out.splitlines()


def labelled(lines, label):
    """The block's line for `label`: labels sit in a 13-column field and a space, the values in one column."""
    found = [line for line in lines if line.startswith(f"{label:<13} ")]
    assert len(found) == 1, (label, lines)
    return found[0][14:]


def test_start_block_on_an_overloaded_cpu_with_cuda_asked(monkeypatch, capsys):
    """2 cores, a 1-minute load average of 3.456 (the 5- and 15-minute ones differ), native bfloat16, CUDA asked for
    on the CPU, an extra line: the values returned (load rounded to 2 places: 3.46), the run folder, the device
    with "native bfloat16: yes", the CUDA warning indented under the values, the threads line, the extra line, the
    load warning (3.5 to one place), between two rules of 100 dashes."""
    info, lines = block(monkeypatch, capsys, torch.device("cpu"), True, 2, 3.456, extra={"VLM": "random:tiny (8-d)"})
    threads = torch.get_num_threads()
    assert info == {"run_dir": "/runs/x", "device": "cpu", "device_name": "CPU: Test Chip", "cpu_native_bf16": True,
                    "torch_threads": threads, "cpu_cores": 2, "load_avg_1min": 3.46}
    assert lines[0] == lines[-1] == "-" * 100
    assert labelled(lines, "run folder") == "/runs/x"
    assert labelled(lines, "device") == "CPU: Test Chip (native bfloat16: yes)"
    warning = [line for line in lines if "CUDA is not available" in line]
    assert len(warning) == 1 and warning[0].startswith(" " * 14 + "CUDA is not available: THIS RUN IS ON THE CPU")
    assert warning[0].endswith("(pass --no-cuda to silence this line)")
    assert labelled(lines, "torch threads") == f"{threads} on 2 cores; load average 3.46"
    assert labelled(lines, "VLM") == "random:tiny (8-d)"
    load = [line for line in lines if line.startswith("WARNING")]
    assert len(load) == 1 and load[0].startswith("WARNING: the load average (3.5) exceeds the 2 cores")
    assert "compete with this run and torch's threads spin against theirs (runs can be 10x slower)" in load[0]
    assert "Run fewer jobs at once, or give each a share of the cores" in load[0]
    assert load[0].endswith("e.g. OMP_NUM_THREADS=1 python ...")


def test_start_block_on_a_cpu_without_bf16_nor_cuda_asked_at_full_load(monkeypatch, capsys):
    """No native bfloat16: "native bfloat16: no"; CUDA not asked for: no CUDA line; a load equal to the cores (2.0
    on 2) does not exceed them: no warning; no extra: 5 lines in all (rule, folder, device, threads, rule)."""
    info, lines = block(monkeypatch, capsys, torch.device("cpu"), False, 2, 2.0, bf16=False)
    assert info["cpu_native_bf16"] is False and info["load_avg_1min"] == 2.0
    assert labelled(lines, "device") == "CPU: Test Chip (native bfloat16: no)"
    assert len(lines) == 5 and not any("CUDA" in line or "WARNING" in line for line in lines)


def test_start_block_on_cuda(monkeypatch, capsys):
    """A CUDA device: the GPU's name and "(CUDA)" (no bfloat16 note, which is about the CPU), no CPU warning even
    with CUDA asked for; the device type "cuda" in the values."""
    info, lines = block(monkeypatch, capsys, torch.device("cuda"), True, 4, 0.5)
    assert (info["device"], info["device_name"]) == ("cuda", "NVIDIA Test GPU")
    assert labelled(lines, "device") == "NVIDIA Test GPU (CUDA)"
    assert not any("CUDA is not available" in line or "bfloat16" in line for line in lines)


def test_start_block_when_the_core_count_is_unknown(monkeypatch, capsys):
    """os.cpu_count() None (it may be): counted as 1 core, so a load of 1.5 exceeds it."""
    info, lines = block(monkeypatch, capsys, torch.device("cpu"), False, None, 1.5)
    assert info["cpu_cores"] == 1
    assert any(line.startswith("WARNING: the load average (1.5) exceeds the 1 cores") for line in lines)


def test_start_block_is_flushed_at_once(monkeypatch):
    """The block reaches a redirected stdout (a log file, a pipe) at once, before the run's first progress line:
    the last write is followed by a flush."""
    class Out:
        def __init__(self):
            self.text, self.flushed_at = "", None

        def write(self, s):
            self.text += s
            return len(s)

        def flush(self):
            self.flushed_at = len(self.text)

    out = Out()
    monkeypatch.setattr(os, "getloadavg", lambda: (0.0, 0.0, 0.0))
    monkeypatch.setattr(sys, "stdout", out)
    run_folder.start_block(Path("/runs/x"), torch.device("cpu"), False)
    assert out.text.endswith("-" * 100 + "\n") and out.flushed_at == len(out.text)
