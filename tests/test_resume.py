"""Checkpoints and resume: a stopped run, resumed, is the run that never stopped (on the CPU, bit for bit).

The issue's test, twice: an uninterrupted run of 3,000 steps (updates from step 1,000 on) against
  (a) sac_fudrl.py stopped by its budget at step 1,700, in the middle of episode 4 (--keep-checkpoint), then
      `--resume DIR --total-timesteps 3000`: the env's mid-episode MuJoCo state, the running episode's frames, the
      ranking buffers, both agents and the RNGs come back;
  (b) sac_baseline.py stopped by SIGTERM once its episodes.csv has 3 rows (--checkpoint-every 1), then
      `--resume DIR` alone.
episodes.csv must match in every column but wall_time, and the TensorBoard losses in steps and values. A third
chain (sac_baseline.py) resumes from an older checkpoint than the run reached, with a garbage row appended to
episodes.csv: the row goes, and TensorBoard shows each step once. The references and the first parts run
concurrently (OMP_NUM_THREADS=1 each, two at a time), started when the module's first test asks for them.
"""
import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

from conftest import ROOT, only_run_dir, read_episodes, read_scalars, run_python

TOTAL, STOP, LEARNING_STARTS, LOG_EVERY = 3000, 1700, 1000, 100
BASE = ("--learning-starts", LEARNING_STARTS, "--batch-size", 32, "--log-every", LOG_EVERY, "--no-cuda")
FUDRL = ("--vlm", "random:tiny", "--render-quality", "fast", *BASE)
LOSS_STEPS = list(range(LEARNING_STARTS + LOG_EVERY, TOTAL + 1, LOG_EVERY))  # updates from step 1,000 on
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def start(script: str, *args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(ROOT / script), *map(str, args)], cwd=ROOT, env=ENV, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip


def finish(proc: subprocess.Popen, expect: int = 0, timeout: float = 600) -> str:
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == expect, f"exit {proc.returncode}\n--- stdout\n{out[-3000:]}\n--- stderr\n{err[-3000:]}"
    return out


def run(script: str, *args, expect: int = 0) -> str:
    return finish(start(script, *args), expect)


def rows_but_wall_time(run_dir: Path) -> list:
    header, rows = read_episodes(run_dir)
    assert "wall_time" in header
    return [{k: v for k, v in row.items() if k != "wall_time"} for row in rows]


def count_rows(path: Path) -> int:
    if not path.exists():
        return 0
    with open(path, newline="") as f:
        return max(len(list(csv.reader(f))) - 1, 0)


@dataclass
class Chain:
    run_dir: Path
    stdout: list  # of each process of the chain, in order
    rows_at_stop: int = 0


class Runs:
    """The runs of this module, two processes at a time, each started once."""

    def __init__(self, root: Path, names: list):
        self.root, self.pool = root, ThreadPoolExecutor(max_workers=2)
        self.futures = {}
        for name in names:
            self.get_future(name)

    def get_future(self, name: str):
        if name not in self.futures:
            self.futures[name] = self.pool.submit(getattr(self, name))
        return self.futures[name]

    def get(self, name: str):
        return self.get_future(name).result()

    # (a) sac_fudrl.py: the budget stops it in the middle of an episode
    def fudrl_ref(self) -> Chain:
        out = self.root / "fudrl_ref"
        stdout = run("sac_fudrl.py", *FUDRL, "--total-timesteps", TOTAL, "--output-dir", out)
        return Chain(only_run_dir(out), [stdout])

    def fudrl_resumed(self) -> Chain:
        out = self.root / "fudrl_resumed"
        first = run("sac_fudrl.py", *FUDRL, "--total-timesteps", STOP, "--keep-checkpoint", "--output-dir", out)
        run_dir = only_run_dir(out)
        rows = count_rows(run_dir / "episodes.csv")
        second = run("sac_fudrl.py", "--resume", run_dir, "--total-timesteps", TOTAL)
        return Chain(run_dir, [first, second], rows)

    # (b) sac_baseline.py: SIGTERM once episodes.csv has 3 rows
    def base_ref(self) -> Chain:
        out = self.root / "base_ref"
        stdout = run("sac_baseline.py", *BASE, "--total-timesteps", TOTAL, "--checkpoint-every", 0, "--output-dir", out)
        return Chain(only_run_dir(out), [stdout])

    def base_sigterm(self) -> Chain:
        out = self.root / "base_sigterm"
        proc = start("sac_baseline.py", *BASE, "--total-timesteps", TOTAL, "--checkpoint-every", 1, "--output-dir", out)
        deadline = time.time() + 300
        while time.time() < deadline and proc.poll() is None:
            runs = list(out.glob("*/episodes.csv"))
            if runs and count_rows(runs[0]) >= 3:
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the run ended before it could be stopped: " + proc.stdout.read()[-2000:]
        proc.send_signal(signal.SIGTERM)
        first = finish(proc, expect=143, timeout=120)
        run_dir = only_run_dir(out)
        rows = count_rows(run_dir / "episodes.csv")
        second = run("sac_baseline.py", "--resume", run_dir)
        return Chain(run_dir, [first, second], rows)

    # a checkpoint older than what the run wrote afterwards, plus a garbage row in episodes.csv
    def base_purge(self) -> Chain:
        out = self.root / "base_purge"
        first = run("sac_baseline.py", *BASE, "--total-timesteps", 1500, "--keep-checkpoint", "--output-dir", out)
        run_dir = only_run_dir(out)
        shutil.copy(run_dir / "checkpoint.pt", self.root / "checkpoint_1500.pt")
        second = run("sac_baseline.py", "--resume", run_dir, "--total-timesteps", STOP)  # logs 1,600 and 1,700
        shutil.copy(self.root / "checkpoint_1500.pt", run_dir / "checkpoint.pt")  # back to step 1,500
        with open(run_dir / "episodes.csv", "a") as f:
            f.write("1600,4,1,12,-11.0,9.99\n")  # a row written after the checkpoint, as if the run went on
        rows = count_rows(run_dir / "episodes.csv")
        third = run("sac_baseline.py", "--resume", run_dir, "--total-timesteps", TOTAL)
        return Chain(run_dir, [first, second, third], rows)


# which runs each test reads, so that the module's collected tests start theirs together
NEEDS = {
    "test_fudrl_resumed_mid_episode_equals_the_uninterrupted_run": ("fudrl_resumed", "fudrl_ref"),
    "test_fudrl_resumed_losses_continue_in_tensorboard": ("fudrl_resumed", "fudrl_ref"),
    "test_fudrl_resume_takes_the_run_flags_and_finishes_the_records": ("fudrl_resumed", "fudrl_ref"),
    "test_resume_refuses_a_changed_flag_in_one_line": ("fudrl_resumed",),
    "test_sigterm_writes_a_checkpoint_and_exits_143": ("base_sigterm",),
    "test_sigterm_then_resume_equals_the_uninterrupted_run": ("base_sigterm", "base_ref"),
    "test_rows_after_the_checkpoint_are_dropped_and_tensorboard_has_each_step_once": ("base_purge", "base_ref"),
    "test_finished_run_without_keep_checkpoint_has_no_checkpoint_to_resume": ("base_ref",),
    "test_resume_below_the_checkpoints_step_is_refused": ("base_purge",),
}


@pytest.fixture(scope="module")
def runs(request, tmp_path_factory):
    names = []
    for item in request.session.items:
        if getattr(item, "module", None) is request.module:
            names += [n for n in NEEDS.get(item.originalname, ()) if n not in names]
    r = Runs(tmp_path_factory.mktemp("resume"), names)
    yield r
    r.pool.shutdown(wait=True)


def assert_each_step_once(run_dir: Path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir))
    acc.Reload()
    for tag in acc.Tags()["scalars"]:
        steps = [s for s, _ in read_scalars(run_dir, tag)]
        assert steps == sorted(set(steps)), f"{tag}: steps {steps}"


def one_line_error(proc) -> str:
    text = proc.stdout + proc.stderr
    assert "Traceback" not in text and "Exception ignored" not in text, text[-3000:]
    assert proc.returncode == 2, text[-3000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    return lines[0]


def tree(root: Path) -> dict:
    return {str(p): (p.stat().st_size, p.stat().st_mtime_ns) for p in [root, *root.rglob("*")]}


# ---------------------------------------------------------------------------------------------------------------
# (a) sac_fudrl.py, stopped mid-episode by its budget


def test_fudrl_resumed_mid_episode_equals_the_uninterrupted_run(runs):
    ref, resumed = runs.get("fudrl_ref"), runs.get("fudrl_resumed")
    assert resumed.rows_at_stop == 3  # episodes end at 500, 1,000, 1,500: step 1,700 is in the middle of the 4th
    assert f"checkpoint at step {STOP:,}" in resumed.stdout[0]
    assert f"resumed at step {STOP:,} (episode 3)" in resumed.stdout[1]
    assert read_episodes(resumed.run_dir)[0] == read_episodes(ref.run_dir)[0]
    expected = rows_but_wall_time(ref.run_dir)
    assert len(expected) == TOTAL // 500
    assert rows_but_wall_time(resumed.run_dir) == expected


def test_fudrl_resumed_losses_continue_in_tensorboard(runs):
    """Updates ran before and after the stop; the losses of the resumed run are the uninterrupted run's."""
    ref, resumed = runs.get("fudrl_ref"), runs.get("fudrl_resumed")
    for tag in ("losses/qf_loss", "losses/actor_loss", "losses/alpha", "losses/head_positional_stage1",
                "losses/head_directional_stage1", "rewards/r_D_batch_mean"):  # fmt: skip
        got = read_scalars(resumed.run_dir, tag)
        assert [s for s, _ in got] == LOSS_STEPS, tag  # before and after step 1,700, each once
        assert got == read_scalars(ref.run_dir, tag), tag
    assert_each_step_once(resumed.run_dir)


def test_fudrl_resume_takes_the_run_flags_and_finishes_the_records(runs):
    """`--resume DIR --total-timesteps 3000` alone: every other flag is the run's; summary.json and agent.pt at the end;
    the checkpoint kept (--keep-checkpoint was the run's)."""
    ref, resumed = runs.get("fudrl_ref"), runs.get("fudrl_resumed")
    summary, ref_summary = (json.loads((r.run_dir / "summary.json").read_text()) for r in (resumed, ref))
    own = ("resume", "keep_checkpoint", "output_dir")
    assert {k: v for k, v in summary["args"].items() if k not in own} == {
        k: v for k, v in ref_summary["args"].items() if k not in own
    }
    assert summary["args"]["resume"] == str(resumed.run_dir) and summary["args"]["keep_checkpoint"] is True
    assert summary["episodes"] == ref_summary["episodes"] == 6
    assert summary["wall_time_s"] > 0 and summary["device"] == "cpu"
    assert "done: " in resumed.stdout[1]
    agent = torch.load(resumed.run_dir / "agent.pt", map_location="cpu", weights_only=False)
    assert agent["global_step"] == TOTAL
    ckpt = torch.load(resumed.run_dir / "checkpoint.pt", map_location="cpu", weights_only=False)
    assert ckpt["loop"]["global_step"] == TOTAL and ckpt["loop"]["log_rows"] == 6


@pytest.mark.parametrize("flag, value", [("--seed", 1), ("--lam", 30.0), ("--learning-starts", 500)])
def test_resume_refuses_a_changed_flag_in_one_line(runs, flag, value):
    run_dir = runs.get("fudrl_resumed").run_dir
    before = tree(run_dir)
    proc = run_python("sac_fudrl.py", "--resume", run_dir, flag, value, timeout=120)
    line = one_line_error(proc)
    assert flag in line and "differs from the run's" in line
    assert tree(run_dir) == before


def test_resume_of_a_folder_without_checkpoint_is_one_line(tmp_path):
    proc = run_python("sac_fudrl.py", "--resume", tmp_path, timeout=120)
    assert "checkpoint.pt" in one_line_error(proc)
    assert list(tmp_path.iterdir()) == []
    proc = run_python("sac_baseline.py", "--resume", tmp_path / "no_such_run", timeout=120)
    one_line_error(proc)
    assert list(tmp_path.iterdir()) == []


def test_finished_run_without_keep_checkpoint_has_no_checkpoint_to_resume(runs):
    """The checkpoint goes at the end of a run (agent.pt stays); resuming such a run is one line."""
    run_dir = runs.get("base_ref").run_dir
    assert not (run_dir / "checkpoint.pt").exists() and (run_dir / "agent.pt").is_file()
    assert "checkpoint at step" not in runs.get("base_ref").stdout[0]  # --checkpoint-every 0: none on the way
    before = tree(run_dir)
    assert "checkpoint.pt" in one_line_error(run_python("sac_baseline.py", "--resume", run_dir, "--total-timesteps", 4000))
    assert tree(run_dir) == before


def test_resume_below_the_checkpoints_step_is_refused(runs, tmp_path):
    run_dir = tmp_path / runs.get("base_purge").run_dir.name
    shutil.copytree(runs.get("base_purge").run_dir, run_dir)  # the original stays as the other tests read it
    before = tree(run_dir)
    proc = run_python("sac_baseline.py", "--resume", run_dir, "--total-timesteps", 2000, timeout=120)
    one_line_error(proc)
    assert tree(run_dir) == before


# ---------------------------------------------------------------------------------------------------------------
# (b) sac_baseline.py, stopped by SIGTERM


def test_sigterm_writes_a_checkpoint_and_exits_143(runs):
    chain = runs.get("base_sigterm")
    first = chain.stdout[0]
    assert "SIGTERM: writing a checkpoint at the next step boundary" in first
    assert f"stopped by SIGTERM: checkpoint written; continue with --resume {chain.run_dir}" in first
    for step in (500, 1000, 1500):  # --checkpoint-every 1: one at each episode end
        assert f"checkpoint at step {step:,} " in first
    assert 3 <= chain.rows_at_stop < 6
    assert "resumed at step" in chain.stdout[1]


def test_sigterm_then_resume_equals_the_uninterrupted_run(runs):
    ref, chain = runs.get("base_ref"), runs.get("base_sigterm")
    stop = int(chain.stdout[1].split("resumed at step ")[1].split(" ")[0].replace(",", ""))
    assert 1500 <= stop < TOTAL
    assert rows_but_wall_time(chain.run_dir) == rows_but_wall_time(ref.run_dir)
    for tag in ("losses/qf_loss", "losses/actor_loss", "losses/alpha"):
        got = read_scalars(chain.run_dir, tag)
        assert [s for s, _ in got] == LOSS_STEPS and any(s > stop for s, _ in got) and any(s < stop for s, _ in got)
        assert got == read_scalars(ref.run_dir, tag), tag
    assert_each_step_once(chain.run_dir)
    summary = json.loads((chain.run_dir / "summary.json").read_text())
    assert summary["episodes"] == 6 and summary["args"]["checkpoint_every"] == 1
    assert torch.load(chain.run_dir / "agent.pt", map_location="cpu", weights_only=False)["global_step"] == TOTAL


def test_rows_after_the_checkpoint_are_dropped_and_tensorboard_has_each_step_once(runs):
    """Resumed from step 1,500 after the run had logged 1,600 and 1,700 and a row had been appended: episodes.csv keeps
    the checkpoint's 3 rows and goes on from there, and TensorBoard (purge_step) shows each step once."""
    ref, chain = runs.get("base_ref"), runs.get("base_purge")
    assert chain.rows_at_stop == 4  # the 3 rows of the checkpoint and the garbage one
    assert "resumed at step 1,500 (episode 3)" in chain.stdout[2]
    assert rows_but_wall_time(chain.run_dir) == rows_but_wall_time(ref.run_dir)
    assert_each_step_once(chain.run_dir)
    assert [s for s, _ in read_scalars(chain.run_dir, "charts/SPS")] == list(range(LOG_EVERY, TOTAL + 1, LOG_EVERY))
    assert read_scalars(chain.run_dir, "losses/qf_loss") == read_scalars(ref.run_dir, "losses/qf_loss")
    assert len(list(chain.run_dir.glob("events.out.tfevents.*"))) == 3  # one per process, in the same folder


# ---------------------------------------------------------------------------------------------------------------
# Signals and the checkpoint file, without a run

SIGNALS = """
import os, signal, sys, time
from pathlib import Path
from fudrl_utils.resume import Preemption

stop = Preemption()
for _ in range({times}):
    os.kill(os.getpid(), signal.{signal})
    time.sleep(0.2)
assert stop.requested
print("still running", flush=True)
stop.exit(Path("RUN_DIR"))
"""


@pytest.mark.parametrize("name, code", [("SIGTERM", 143), ("SIGINT", 130)])
def test_a_signal_asks_for_a_checkpoint_and_exits_with_its_status(name, code):
    proc = run_python("-c", SIGNALS.format(times=1, signal=name), timeout=60)
    assert proc.returncode == code, proc.stdout + proc.stderr
    assert "still running" in proc.stdout  # the first signal only asks; the loop goes on to its step boundary
    assert f"stopped by {name}: checkpoint written; continue with --resume RUN_DIR" in proc.stdout
    assert "Traceback" not in proc.stderr


def test_a_second_sigint_exits_at_once():
    proc = run_python("-c", SIGNALS.format(times=2, signal="SIGINT"), timeout=60)
    assert proc.returncode == 130, proc.stdout + proc.stderr
    assert "second SIGINT: exiting now, without a checkpoint" in proc.stdout
    assert "still running" not in proc.stdout and "stopped by" not in proc.stdout


def test_checkpoint_write_is_atomic(tmp_path):
    """A write that fails half way leaves the previous checkpoint as it was."""
    from fudrl_utils import resume

    path = tmp_path / "checkpoint.pt"
    resume.atomic_save({"step": 1}, path)
    with pytest.raises(Exception):
        resume.atomic_save({"step": 2, "unpicklable": lambda: None}, path)
    assert torch.load(path, weights_only=True) == {"step": 1}


# ---------------------------------------------------------------------------------------------------------------
# (c) Stage 2: sac_fudrl.py from preloaded positives, stopped inside an episode and resumed


def test_stage2_run_resumes_exactly(tmp_path):
    """With a preload the positive ring holds valid anchors from the start (a tensor whose length follows the ring's
    contents), relay is off and Stage 2 samples the rings every step: the resumed run must still match."""
    from conftest import write_positives

    pipeline = {"camera": "corner2", "render_size": 256, "crop": [32, 224], "flip": "vertical", "render_quality": "fast"}
    positives = write_positives(tmp_path / "pos.npz", successes=(True, True, True, True, True), emb_dim=64,
                                meta_update={"image": pipeline})  # fmt: skip
    common = (*FUDRL, "--preload-positives", positives, "--relay-off-positives", 2500, "--learning-starts", 500)
    ref = start("sac_fudrl.py", *common, "--total-timesteps", 1300, "--output-dir", tmp_path / "ref")
    part = start("sac_fudrl.py", *common, "--total-timesteps", 800, "--keep-checkpoint", "--output-dir", tmp_path / "cut")
    first = finish(part)
    assert "stage 2, relay off" in first and "2500 positive frames" in first
    cut_dir = only_run_dir(tmp_path / "cut")
    second = run("sac_fudrl.py", "--resume", cut_dir, "--total-timesteps", 1300)
    assert "resumed at step 800" in second
    finish(ref)
    ref_dir = only_run_dir(tmp_path / "ref")
    assert rows_but_wall_time(cut_dir) == rows_but_wall_time(ref_dir)
    assert [r["stage"] for r in rows_but_wall_time(ref_dir)] == ["2", "2"]
    ref_losses = read_scalars(ref_dir, "losses/head_positional_stage2")
    assert ref_losses and read_scalars(cut_dir, "losses/head_positional_stage2") == ref_losses
