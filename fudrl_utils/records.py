"""Run records and console output: episodes.csv, traces, summary.json, the metrics of paper Sec. V-C, the start
block, the progress line and GIFs."""
import csv
import json
import os
import platform
import subprocess
import time
from collections import deque
from dataclasses import asdict
from pathlib import Path
from typing import Optional

import torch

from fudrl_utils import PROJECT_VERSION
from fudrl_utils.metrics import PAPER_RAS_BUDGETS, ras_at_budget, running_average_success, time_to_first_success
from fudrl_utils.checks import make_run_dir


class EpisodeLog:
    """`episodes.csv`, one row per finished episode, appended and flushed as it ends (a crash keeps every row).

    `keep_rows` (resume): keep the first `keep_rows` rows of an existing file, drop the rest (written after the
    checkpoint the run resumes from), and append from there.
    """

    def __init__(self, path: Path, fields: list, keep_rows: Optional[int] = None):
        self.path, self.fields, self.end_steps, self.successes = Path(path), fields, [], []
        rows = []
        if keep_rows is not None:
            with open(self.path, newline="") as f:
                rows = list(csv.DictReader(f))[:keep_rows]
            if len(rows) < keep_rows:
                raise ValueError(f"{self.path} holds {len(rows)} episodes, the checkpoint {keep_rows}")
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=fields)
            w.writeheader()
            w.writerows(rows)
        os.replace(tmp, self.path)
        for row in rows:
            self.end_steps.append(int(row["global_step"]))
            self.successes.append(int(row["success"]))
        self.file = open(self.path, "a", newline="")
        self.writer = csv.DictWriter(self.file, fieldnames=fields)

    def __len__(self) -> int:
        return len(self.successes)

    def write(self, row: dict) -> None:
        self.writer.writerow(row)
        self.file.flush()
        self.end_steps.append(row["global_step"])
        self.successes.append(int(row["success"]))

    def close(self) -> None:
        self.file.close()


def write_trace(path: Path, columns: dict) -> None:
    """Per-step rewards of one episode (Fig. 6), as a small CSV."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", *columns])
        for t, values in enumerate(zip(*columns.values())):
            w.writerow([t + 1, *(round(float(v), 6) for v in values)])


def save_gif(frames: list, path: Path) -> None:
    """The frames (H, W, 3 uint8) as an animated GIF at 25 frames/s. Each frame gets its own 256-colour palette by
    PIL's fast octree (about 1 ms a 192x192 frame, against 7-60 ms for GIF's default median cut, which grows with the
    colours a frame has), off by about 2 of 255 grey levels on MetaWorld's frames."""
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    images = [Image.fromarray(f).quantize(method=Image.Quantize.FASTOCTREE) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=40, loop=0)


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

        def git(*cmd):
            return subprocess.run(["git", *cmd], cwd=here, capture_output=True, text=True, timeout=5).stdout.strip()

        commit = git("rev-parse", "HEAD") or None
        return {"git_commit": commit, "git_dirty": bool(git("status", "--porcelain", "--untracked-files=no"))
                if commit else None}
    except Exception:
        return {"git_commit": None, "git_dirty": None}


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


def hyperparameters_text(args) -> str:
    return "|param|value|\n|-|-|\n%s" % "\n".join(f"|{key}|{value}|" for key, value in vars(args).items())


# Console
def pick_device(cuda: bool) -> torch.device:
    """CUDA when asked for and usable; otherwise the CPU, said loudly when CUDA was asked for explicitly."""
    if cuda and torch.cuda.is_available():
        return torch.device("cuda")
    return torch.device("cpu")


# oneDNN's ISA caps below AVX512_CORE_BF16 (ONEDNN_MAX_CPU_ISA): under them oneDNN runs bfloat16 emulated
ISA_CAPS_WITHOUT_BF16 = {"SSE41", "AVX", "AVX2", "AVX2_VNNI", "AVX2_VNNI_2", "AVX512_CORE", "AVX512_CORE_VNNI"}


def cpu_has_bf16() -> bool:
    """Native bfloat16 on this CPU (AVX512-BF16 or AMX), as oneDNN may use it (not capped by ONEDNN_MAX_CPU_ISA):
    there autocast to bfloat16 speeds the image tower up; elsewhere bfloat16 is emulated, many times slower."""
    if os.environ.get("ONEDNN_MAX_CPU_ISA", "").strip().upper() in ISA_CAPS_WITHOUT_BF16:
        return False
    try:
        flags = next((line for line in open("/proc/cpuinfo") if line.startswith("flags")), "").split()
    except OSError:
        return False
    return "avx512_bf16" in flags or "amx_bf16" in flags


def device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return f"CPU: {line.split(':', 1)[1].strip()}"
    except OSError:
        pass
    return f"CPU: {platform.processor() or platform.machine()}"


def start_block(run_dir: Path, device: torch.device, cuda_asked: bool, extra: Optional[dict] = None) -> dict:
    """The lines a long run starts with: where it writes, what it runs on, and whether the machine is overloaded."""
    cores, load = os.cpu_count() or 1, os.getloadavg()[0]
    info = {"run_dir": str(run_dir), "device": device.type, "device_name": device_name(device),
            "cpu_native_bf16": cpu_has_bf16(), "torch_threads": torch.get_num_threads(), "cpu_cores": cores,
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


def hms(seconds: float) -> str:
    seconds = int(max(seconds, 0))
    return f"{seconds // 3600}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"


class Progress:
    """Steps/s over a recent window (not since the start: the random phase runs far faster than training), and
    the progress line: step / total, percent, speed, elapsed, ETA and what the caller adds.

    `learning_starts`: the step the updates start at. Before it the speed is the random phase's and the ETA covers
    the random phase only; from the first mark at or after it the window holds training marks only (a mark at
    `learning_starts` itself opens it), and until the window spans a training interval the ETA is unknown.
    """

    def __init__(self, total: int, start_step: int = 0, elapsed: float = 0.0, window: int = 10,
                 learning_starts: int = 0):
        self.total, self.t0, self.elapsed0, self.start_step = total, time.time(), elapsed, start_step
        self.learning_starts = learning_starts
        self.marks = deque([(start_step, self.t0)], maxlen=window + 1)
        self.training_speed = start_step >= learning_starts  # whether the window's speed is the training speed

    def elapsed(self) -> float:
        return self.elapsed0 + time.time() - self.t0

    def mark(self, step: int) -> float:
        """Record that `step` steps are done; returns steps/s over the window of the last marks (from the first
        mark at or after `learning_starts` on, over training marks only)."""
        self.marks.append((step, time.time()))
        (s0, t0), (s1, t1) = self.marks[-2] if len(self.marks) > 1 else self.marks[-1], self.marks[-1]
        last = (s1 - s0) / max(t1 - t0, 1e-9)
        if step >= self.learning_starts:
            while self.marks[0][0] < self.learning_starts:  # the random phase leaves the window
                self.marks.popleft()
        self.training_speed = step >= self.learning_starts and len(self.marks) > 1
        if len(self.marks) == 1:  # the window has just been opened: the speed of the last interval
            return last
        (s0, t0), (s1, t1) = self.marks[0], self.marks[-1]
        return (s1 - s0) / max(t1 - t0, 1e-9)

    def rate(self, step: int) -> float:
        """Steps/s of this process's part of the run (a resumed run counts from where it resumed)."""
        return (step - self.start_step) / max(time.time() - self.t0, 1e-9)

    def line(self, step: int, sps: float, **extra) -> str:
        if step < self.learning_starts:
            left = (self.learning_starts - step) / sps if sps > 0 else float("inf")
            eta = f"ETA random phase {hms(left) if left != float('inf') else '?'} (training speed not yet known)"
        elif not self.training_speed:
            eta = "ETA ? (training speed not yet known)"
        else:
            left = (self.total - step) / sps if sps > 0 else float("inf")
            eta = f"ETA {hms(left) if left != float('inf') else '?'}"
        tail = "".join(f" | {k} {v}" for k, v in extra.items())
        return (f"step {step:,}/{self.total:,} ({100 * step / self.total:.1f}%) | {sps:.1f} steps/s | "
                f"elapsed {hms(self.elapsed())} | {eta}{tail}")


def open_run(args, device: torch.device, ckpt: Optional[dict], extra: Optional[dict] = None):
    """The run folder (made exclusively; the resumed run's own on --resume), the start block, wandb and TensorBoard
    (continued without duplicate steps on resume). Returns (run_dir, writer, start info)."""
    run_name = f"{args.task}__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir = Path(args.resume) if ckpt else make_run_dir(args.output_dir, run_name)
    write_start(run_dir, args)
    info = start_block(run_dir, device, args.cuda, extra)
    if args.track:
        import wandb

        wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, sync_tensorboard=True, config=vars(args),
                   name=run_dir.name, save_code=True)
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(str(run_dir), purge_step=ckpt["loop"]["global_step"] + 1 if ckpt else None)
    writer.add_text("hyperparameters", hyperparameters_text(args))
    return run_dir, writer, info


def add_scalars(writer, prefix: str, values: dict, step: int) -> None:
    for tag, value in values.items():
        writer.add_scalar(f"{prefix}/{tag}", value, step)


def log_episode(writer, log: EpisodeLog, run_dir: Path, row: dict, ras_window: int, trace: Optional[dict] = None,
                frames: Optional[list] = None, charts: tuple = (), rewards: tuple = ()) -> None:
    """A finished episode everywhere it goes: its row of episodes.csv, its reward trace (Fig. 6), the console line,
    the TensorBoard scalars (`charts/` and `rewards/`, the row's fields named in `charts` and `rewards`), the GIF."""
    step = row["global_step"]
    log.write(row)
    if trace is not None:
        write_trace(run_dir / "traces" / f"last_{'success' if row['success'] else 'failure'}.csv", trace)
    ras = running_average_success(log.successes, ras_window)[-1]
    ttfs = time_to_first_success(log.successes)
    shown = {k: f"{row[k]:.3f}" if isinstance(row[k], float) else row[k] for k in (*rewards, *charts)}
    print(f"episode={row['episode']}, global_step={step}, success={row['success']}, ras={ras:.3f}"
          + "".join(f", {k}={v}" for k, v in shown.items()))
    add_scalars(writer, "charts", {"episodic_success": row["success"], "episodic_return": row["episodic_return"],
                                   "ras": ras, **({"ttfs": ttfs} if ttfs is not None else {})}, step)
    add_scalars(writer, "charts", {k: row[k] for k in charts}, step)
    add_scalars(writer, "rewards", {k: row[k] for k in rewards}, step)
    if frames:
        save_gif(frames, run_dir / "videos" / f"episode_{row['episode']}.gif")
