"""A run folder's records of how it was made: start.json (the code it starts with), the start block on the console,
and summary.json at the end. What the run writes while it runs is records.py's."""
import json
import os
import platform
import subprocess
import time
from dataclasses import asdict
from pathlib import Path
from typing import Optional

import torch

from fudrl_utils import PROJECT_VERSION, hardware
from fudrl_utils.errors import fail
from fudrl_utils.metrics import PAPER_RAS_BUDGETS, ras_at_budget, time_to_first_success
from fudrl_utils.records import EpisodeLog


def package_versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version(), "project": PROJECT_VERSION}
    for pkg in ("metaworld", "mujoco", "gymnasium", "open_clip_torch", "numpy"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = None
    out.update(torch=torch.__version__, cuda=torch.version.cuda)  # "+cu130" tells a CUDA build from a CPU one
    return out


def git_state() -> dict:
    """HEAD of this checkout and whether tracked files have uncommitted changes (None, None outside git)."""
    try:
        here = Path(__file__).resolve().parents[1]

        def git(*cmd):  # "" where git fails: before the first commit, `rev-parse HEAD` prints "HEAD" and fails
            done = subprocess.run(["git", *cmd], cwd=here, capture_output=True, text=True, timeout=5)
            return done.stdout.strip() if done.returncode == 0 else ""

        commit = git("rev-parse", "HEAD") or None
        return {"git_commit": commit, "git_dirty": bool(git("status", "--porcelain", "--untracked-files=no"))
                if commit else None}
    except Exception:
        return {"git_commit": None, "git_dirty": None}


def make_run_dir(output_dir: str, run_name: str) -> Path:
    """Create the run's folder exclusively: two runs started in the same second never share one."""
    parent = Path(output_dir)
    parent.mkdir(parents=True, exist_ok=True)
    for n in range(1000):
        run_dir = parent / (run_name if n == 0 else f"{run_name}_{n}")
        try:
            run_dir.mkdir()
            return run_dir
        except FileExistsError:
            continue
    fail(f"cannot create a new run folder for {run_name!r} under {output_dir!r}")


START = "start.json"  # the run's start record, written as the run folder is made


def write_start(run_dir: Path, args) -> dict:
    """The code a run starts with (commit and dirty flag), recorded at once in the run folder: a tree changed during
    a long run, or a run killed before its end, still tells which code made it. A resumed run keeps its record."""
    path = run_dir / START
    if path.is_file():
        return json.loads(path.read_text())
    start = {**git_state(), "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "args": asdict(args)}
    path.write_text(json.dumps(start, indent=2))
    return start


def write_summary(run_dir: Path, args, log: EpisodeLog, sps: float, wall_time: float, extra: dict) -> dict:
    summary = {
        "args": asdict(args),
        "episodes": len(log.successes),
        "ras_at_budget": ras_at_budget(log.end_steps, log.successes, args.total_timesteps, args.ras_window),
        "ras_window": args.ras_window,
        "paper_budget": PAPER_RAS_BUDGETS.get(args.task),
        "ras_at_paper_budget": None if args.task not in PAPER_RAS_BUDGETS else
        ras_at_budget(log.end_steps, log.successes, PAPER_RAS_BUDGETS[args.task], args.ras_window),
        "ttfs": time_to_first_success(log.successes),
        "sps": sps,
        "wall_time_s": round(wall_time, 1),
        "versions": package_versions(),
        **extra,
    }
    start = json.loads((run_dir / START).read_text()) if (run_dir / START).is_file() else {}
    summary.update(git_commit=start.get("git_commit"), git_dirty=start.get("git_dirty"))
    end = git_state()
    if (end["git_commit"], end["git_dirty"]) != (summary["git_commit"], summary["git_dirty"]):
        summary["git_at_end"] = end  # the tree changed while the run ran
    tmp = run_dir / "summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2))
    os.replace(tmp, run_dir / "summary.json")
    return summary


def start_block(run_dir: Path, device: torch.device, cuda_asked: bool, extra: Optional[dict] = None) -> dict:
    """The lines a long run starts with: where it writes, what it runs on, and whether the machine is overloaded."""
    cores, load = os.cpu_count() or 1, os.getloadavg()[0]
    info = {"run_dir": str(run_dir), "device": device.type, "device_name": hardware.device_name(device),
            "cpu_native_bf16": hardware.cpu_has_bf16(), "torch_threads": torch.get_num_threads(), "cpu_cores": cores,
            "load_avg_1min": round(load, 2)}
    print("-" * 100)
    print(f"run folder    {run_dir}")
    bf16 = f"native bfloat16: {'yes' if info['cpu_native_bf16'] else 'no'}"
    print(f"device        {info['device_name']} ({'CUDA' if device.type == 'cuda' else bf16})")
    if device.type == "cpu" and cuda_asked:
        print("              CUDA is not available: THIS RUN IS ON THE CPU (pass --no-cuda to silence this line)")
    print(f"torch threads {info['torch_threads']} on {cores} cores; load average {load:.2f}")
    for key, value in (extra or {}).items():
        print(f"{key:<13} {value}")
    if load > cores:
        print(f"WARNING: the load average ({load:.1f}) exceeds the {cores} cores: other processes compete with this "
              "run and torch's threads spin against theirs (runs can be 10x slower). Run fewer jobs at once, or give "
              "each a share of the cores, e.g. OMP_NUM_THREADS=1 python ...")
    print("-" * 100, flush=True)
    return info


def open_run(args, device: torch.device, ckpt: Optional[dict], extra: Optional[dict] = None) -> tuple:
    """The run folder (made exclusively; the resumed run's own on --resume), its start.json and the start block.
    Returns (run_dir, the start block's values)."""
    run_name = f"{args.task}__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir = Path(args.resume) if ckpt else make_run_dir(args.output_dir, run_name)
    write_start(run_dir, args)
    return run_dir, start_block(run_dir, device, args.cuda, extra)
