"""A run's life around the training loop, called directly and fast: the records a run writes as it goes
(fudrl_utils.records: RunLog, its traces and progress line), the Run object (fudrl_utils.training_run), the signal
handling of a preemption (fudrl_utils.preemption) and the choice of MuJoCo's GL backend (fudrl_utils.rendering).
The end-to-end runs reach them too, but slowly; here each is fed hand-made inputs and its outputs are worked out by
hand in the comments next to them."""
import csv
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Optional

import numpy as np
import pytest
import torch

from conftest import Clock, read_scalars
from fudrl_utils import preemption, records, rendering, training_run


def rows_of(path) -> list:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


class Stream:
    """Stands in for sys.stdout: what was written, and the text written before each flush (a Slurm log file shows a
    line only once it is flushed)."""

    def __init__(self):
        self.text, self.flushed = "", []

    def write(self, s: str) -> int:
        self.text += s
        return len(s)

    def flush(self) -> None:
        self.flushed.append(self.text)


# ---------------------------------------------------------------------------------------------------------------
# records: write_trace and the progress line's edges


def test_a_trace_makes_its_folders_and_a_second_trace_goes_beside_the_first(tmp_path):
    """write_trace makes every missing folder above the file (here two levels) and writes into a folder that already
    exists (the second trace of a run, last_success.csv beside last_failure.csv)."""
    folder = tmp_path / "run" / "traces"
    records.write_trace(folder / "last_failure.csv", {"r_D": [0.5]})
    records.write_trace(folder / "last_success.csv", {"r_D": [1.0, 2.0]})
    assert (folder / "last_failure.csv").read_text().splitlines() == ["step,r_D", "1,0.5"]
    assert (folder / "last_success.csv").read_text().splitlines() == ["step,r_D", "1,1.0", "2,2.0"]


def test_the_first_mark_at_learning_starts_gives_the_last_interval_speed(monkeypatch):
    """Progress.mark: when the first mark after the start is at learning_starts, the random phase's start mark leaves
    the window and the speed is that of the one interval: (100 - 0) / 0.5 s = 200 steps/s (not 0)."""
    clock = Clock(10.0)
    monkeypatch.setattr(records, "time", clock)
    progress = records.Progress(total=1000, learning_starts=100)
    clock.now = 10.5
    assert progress.mark(100) == 200.0
    # the window has just been opened: one training mark, the training speed not yet known
    assert progress.line(100, 200.0).endswith("| ETA ? (training speed not yet known)")


def test_the_random_phase_eta_at_half_a_step_a_second():
    """Progress.line before learning_starts: a speed of 0.5 steps/s is a speed (only 0 is none): 300 random steps
    left / 0.5 = 600 s = 0:10:00."""
    progress = records.Progress(total=1000, learning_starts=400)
    assert "| ETA random phase 0:10:00 (training speed not yet known)" in progress.line(100, 0.5)


def test_a_mark_at_learning_starts_counts_as_a_training_mark(monkeypatch):
    """Progress: a mark at or after learning_starts is a training mark. A run resumed exactly at learning_starts has
    its window open; a (zero-step) mark at that same step keeps two training marks, so the speed is known: 0 steps/s,
    whose ETA is '?', and the line does not say the training speed is unknown."""
    clock = Clock(0.0)
    monkeypatch.setattr(records, "time", clock)
    progress = records.Progress(total=1000, start_step=500, learning_starts=500)
    clock.now = 2.0
    assert progress.mark(500) == 0.0
    assert progress.line(500, 0.0).endswith("| ETA ?")


# ---------------------------------------------------------------------------------------------------------------
# records: RunLog, fed hand-made episode ends


FIELDS = ["global_step", "episode", "success", "episodic_return", "r_D", "lam"]


def log_args(**changes):
    """The fields of a script's Args that RunLog reads (and that go to TensorBoard's hyperparameters table)."""
    return SimpleNamespace(**{"ras_window": 2, "log_every": 50, "track": False, "total_timesteps": 2000,
                              "learning_starts": 0, **changes})


def row(step: int, episode: int, success: int, ret: float, r_D: float, lam) -> dict:
    return {"global_step": step, "episode": episode, "success": success, "episodic_return": ret, "r_D": r_D, "lam": lam}


def test_runlog_episode_writes_the_row_the_trace_the_console_line_tensorboard_and_the_gif(tmp_path, capsys):
    """RunLog.episode of two episodes (a failure, then a success) with the reward column r_D and the chart lam:
    - episodes.csv: both rows as given;
    - the traces: traces/last_failure.csv after the failure, traces/last_success.csv after the success;
    - the console: `episode=E, global_step=S, success=Z, ras=R`, then the rewards and charts (floats with 3 decimals,
      others as they are); RAS with w = 2: episode 1 (0) / 1 = 0.000, episode 2 (0 + 1) / 2 = 0.500;
    - TensorBoard at each end step: charts/episodic_success, episodic_return, ras; charts/ttfs from the first success
      on (episode 2); rewards/r_D and charts/lam; a one-element tensor is logged as its number;
    - the GIF of the frames as videos/episode_E.gif, none for an episode without frames."""
    log = records.RunLog(tmp_path, log_args(), FIELDS)
    log.episode(row(500, 1, 0, -500.0, 0.25, 80), trace={"r_D": [0.1, 0.2]}, charts=("lam",), rewards=("r_D",))
    frames = [np.zeros((8, 8, 3), np.uint8), np.full((8, 8, 3), 200, np.uint8)]
    log.episode(row(1000, 2, 1, -493.5, torch.tensor([0.75]).item(), torch.tensor(90)),
                trace={"r_D": [0.3]}, frames=frames, charts=("lam",), rewards=("r_D",))
    log.close()
    assert [(r["global_step"], r["episode"], r["success"], r["episodic_return"], r["r_D"]) for r in
            rows_of(tmp_path / "episodes.csv")] == [("500", "1", "0", "-500.0", "0.25"), ("1000", "2", "1", "-493.5",
                                                                                       "0.75")]
    assert (tmp_path / "traces" / "last_failure.csv").read_text().splitlines() == ["step,r_D", "1,0.1", "2,0.2"]
    assert (tmp_path / "traces" / "last_success.csv").read_text().splitlines() == ["step,r_D", "1,0.3"]
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "episode=1, global_step=500, success=0, ras=0.000, r_D=0.250, lam=80"
    assert out[1] == "episode=2, global_step=1000, success=1, ras=0.500, r_D=0.750, lam=90"
    assert read_scalars(tmp_path, "charts/episodic_success") == [(500, 0.0), (1000, 1.0)]
    assert read_scalars(tmp_path, "charts/episodic_return") == [(500, -500.0), (1000, -493.5)]
    assert read_scalars(tmp_path, "charts/ras") == [(500, 0.0), (1000, 0.5)]
    assert read_scalars(tmp_path, "charts/ttfs") == [(1000, 2.0)]  # no success yet at step 500: no point
    assert read_scalars(tmp_path, "rewards/r_D") == [(500, 0.25), (1000, 0.75)]
    assert read_scalars(tmp_path, "charts/lam") == [(500, 80.0), (1000, 90.0)]
    assert sorted(p.name for p in (tmp_path / "videos").iterdir()) == ["episode_2.gif"]
    from PIL import Image

    with Image.open(tmp_path / "videos" / "episode_2.gif") as gif:
        assert (gif.size, gif.n_frames) == ((8, 8), 2)


def test_runlog_episode_without_trace_writes_no_trace_folder(tmp_path, capsys):
    """RunLog.episode without a trace, frames, rewards or charts: the row, the console line and the three charts
    only. A success in episode 1: RAS 1 / 1 = 1.000, TTFS 1."""
    log = records.RunLog(tmp_path, log_args(), FIELDS[:4])
    log.episode({"global_step": 500, "episode": 1, "success": 1, "episodic_return": -1.0})
    log.close()
    assert capsys.readouterr().out == "episode=1, global_step=500, success=1, ras=1.000\n"
    assert not (tmp_path / "traces").exists() and not (tmp_path / "videos").exists()
    assert read_scalars(tmp_path, "charts/ttfs") == [(500, 1.0)]
    assert read_scalars(tmp_path, "charts/ras") == [(500, 1.0)]


def test_runlog_records_the_hyperparameters_as_a_table(tmp_path):
    """RunLog writes the run's arguments to TensorBoard's text `hyperparameters`: a markdown table, one row a field
    in the order of the arguments."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    records.RunLog(tmp_path, log_args(), FIELDS).close()
    acc = EventAccumulator(str(tmp_path))
    acc.Reload()
    (text,) = acc.Tensors("hyperparameters/text_summary")
    assert text.tensor_proto.string_val[0].decode() == (
        "|param|value|\n|-|-|\n|ras_window|2|\n|log_every|50|\n|track|False|\n|total_timesteps|2000|\n"
        "|learning_starts|0|")


def test_runlog_scalars_takes_numbers_and_one_element_tensors(tmp_path):
    """RunLog.scalars: `prefix/name` at the step, a tensor's value as its number."""
    log = records.RunLog(tmp_path, log_args(), FIELDS)
    log.scalars("losses", {"qf": torch.tensor(1.5), "actor": 2.5}, 7)
    log.close()
    assert read_scalars(tmp_path, "losses/qf") == [(7, 1.5)]
    assert read_scalars(tmp_path, "losses/actor") == [(7, 2.5)]


def test_runlog_progress_line(tmp_path, monkeypatch):
    """RunLog.progress_line: the progress line with the running success and what the caller shows, flushed at
    once, and charts/SPS. 2,000 steps, 500 done in 10 s: 50 steps/s, 25.0%, 1,500 steps left = 30 s; no episode yet:
    success 0.000; after episodes (1, 1) RAS(2; w=2) = 1.000, and 1,000 done at 12.5 s: (1000 - 0) / 12.5 = 80."""
    clock = Clock(100.0)
    monkeypatch.setattr(records, "time", clock)
    log = records.RunLog(tmp_path, log_args(), FIELDS[:3])
    stream = Stream()
    monkeypatch.setattr(sys, "stdout", stream)
    clock.now = 110.0
    log.progress_line(500, stage=1)
    line = "step 500/2,000 (25.0%) | 50.0 steps/s | elapsed 0:00:10 | ETA 0:00:30 | success 0.000 | stage 1\n"
    assert stream.text == line and stream.flushed[-1] == line
    log.episodes.write({"global_step": 500, "episode": 1, "success": 1})
    log.episodes.write({"global_step": 1000, "episode": 2, "success": 1})
    clock.now = 112.5
    log.progress_line(1000)
    assert stream.flushed[-1].splitlines()[-1] == (
        "step 1,000/2,000 (50.0%) | 80.0 steps/s | elapsed 0:00:12 | ETA 0:00:12 | success 1.000")
    monkeypatch.undo()
    log.close()
    assert read_scalars(tmp_path, "charts/SPS") == [(500, 50.0), (1000, 80.0)]


def test_a_resumed_runlog_goes_on_from_the_checkpoint(tmp_path, monkeypatch):
    """RunLog with a checkpoint's loop state (step 1,000, 2 rows logged, 60 s run): episodes.csv keeps its first 2
    rows, the progress counts from step 1,000 and 60 s (elapsed 60 + 10 s after 10 s; 500 steps in 10 s = 50 steps/s;
    1,000 left = 20 s), and TensorBoard drops what was written after the checkpoint's step."""
    clock = Clock(0.0)
    monkeypatch.setattr(records, "time", clock)
    log = records.RunLog(tmp_path, log_args(), FIELDS[:4])
    for e in range(3):
        log.episode({"global_step": 500 * (e + 1), "episode": e + 1, "success": e % 2, "episodic_return": 0.0})
    log.scalars("losses", {"qf": 1.0}, 1001)  # the step right after the checkpoint's: dropped too
    log.close()
    log = records.RunLog(tmp_path, log_args(learning_starts=500), FIELDS[:4],
                         loop={"global_step": 1000, "log_rows": 2, "elapsed": 60.0})
    assert (len(log.episodes), log.episodes.successes) == (2, [0, 1])
    clock.now = 10.0
    assert log.progress.line(1500, log.progress.mark(1500)) == (
        "step 1,500/2,000 (75.0%) | 50.0 steps/s | elapsed 0:01:10 | ETA 0:00:10")
    log.episode({"global_step": 1500, "episode": 3, "success": 1, "episodic_return": 0.0})
    log.close()
    assert [r["global_step"] for r in rows_of(tmp_path / "episodes.csv")] == ["500", "1000", "1500"]
    # the first run's 1,500 point is purged; the resumed run's 1,500 is there, once: success 1, not 0
    assert read_scalars(tmp_path, "charts/episodic_success") == [(500, 0.0), (1000, 1.0), (1500, 1.0)]
    assert read_scalars(tmp_path, "losses/qf") == []


def test_runlog_progress_knows_the_random_phase(tmp_path):
    """RunLog's progress line covers the random phase before --learning-starts (1,000): at step 500 its ETA is the
    random phase's, 500 steps at 100 steps/s = 5 s."""
    log = records.RunLog(tmp_path, log_args(learning_starts=1000), FIELDS)
    assert "| ETA random phase 0:00:05 (training speed not yet known)" in log.progress.line(500, 100.0)
    log.close()


def test_runlog_starts_wandb_synced_to_tensorboard(tmp_path, monkeypatch):
    """--track: wandb is started before TensorBoard's writer, on the run's project and entity, synced to TensorBoard,
    with the run's arguments as its config, the run folder's name and the code saved."""
    calls = []
    monkeypatch.setitem(sys.modules, "wandb", SimpleNamespace(init=lambda **kwargs: calls.append(kwargs)))
    args = log_args(track=True, wandb_project_name="fudrl", wandb_entity="lab")
    records.RunLog(tmp_path / "door-open__x__1__2", args, FIELDS).close()
    assert calls == [{"project": "fudrl", "entity": "lab", "sync_tensorboard": True, "config": vars(args),
                      "name": "door-open__x__1__2", "save_code": True}]


# ---------------------------------------------------------------------------------------------------------------
# preemption: the handler called directly


@pytest.fixture
def handlers():
    """The process's SIGTERM and SIGINT handlers, put back after the test whatever it did."""
    before = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    yield before
    for s, handler in before.items():
        signal.signal(s, handler)


class Exited(Exception):
    pass


def fake_exit(status):
    raise Exited(status)


def test_preemption_takes_both_signals_and_gives_them_back(handlers):
    """Preemption installs its handler for SIGTERM and SIGINT, asks for nothing until a signal comes, and release()
    puts back the handlers it found."""
    p = preemption.Preemption()
    assert signal.getsignal(signal.SIGTERM) == p.handle and signal.getsignal(signal.SIGINT) == p.handle
    assert p.requested is False
    p.release()
    assert signal.getsignal(signal.SIGTERM) == handlers[signal.SIGTERM]
    assert signal.getsignal(signal.SIGINT) == handlers[signal.SIGINT]


def test_a_first_sigterm_asks_for_a_checkpoint_and_a_repeat_within_5_s_is_the_same_one(handlers, monkeypatch):
    """The first SIGTERM asks for the checkpoint (one flushed line naming it); a SIGTERM 4.9 s later is the same
    preemption delivered twice (Slurm signals the job shell and its steps): ignored, silently; one 5 s after the first
    exits at once with 143 (128 + 15), without a checkpoint."""
    clock = Clock(1000.0)
    monkeypatch.setattr(preemption, "time", clock)
    monkeypatch.setattr(preemption.os, "_exit", fake_exit)
    p = preemption.Preemption()
    stream = Stream()
    monkeypatch.setattr(sys, "stdout", stream)
    p.handle(signal.SIGTERM, None)
    first = ("\nSIGTERM: writing a checkpoint at the next step boundary, then exiting (send it again to exit at "
             "once)\n")
    assert p.requested and stream.text == first and stream.flushed == [first]
    clock.now = 1004.9
    p.handle(signal.SIGTERM, None)
    assert stream.text == first and p.signum == signal.SIGTERM
    clock.now = 1005.0
    with pytest.raises(Exited) as exited:
        p.handle(signal.SIGTERM, None)
    assert exited.value.args == (143,)
    second = first + "\nsecond SIGTERM: exiting now, without a checkpoint\n"
    assert stream.text == second and stream.flushed[-1] == second  # said before the process ends


def test_a_second_ctrl_c_exits_at_once_with_130(handlers, monkeypatch):
    """SIGINT (Ctrl-C), then SIGINT again at once: no grace for a repeated SIGINT; the exit status is 130
    (128 + 2). A SIGTERM right after a SIGINT also exits at once (143): only SIGTERM after SIGTERM is taken as one."""
    monkeypatch.setattr(preemption.os, "_exit", fake_exit)
    monkeypatch.setattr(sys, "stdout", Stream())
    p = preemption.Preemption()
    p.handle(signal.SIGINT, None)
    assert sys.stdout.text.startswith("\nSIGINT: writing a checkpoint")
    with pytest.raises(Exited) as exited:
        p.handle(signal.SIGINT, None)
    assert exited.value.args == (130,) and sys.stdout.text.endswith("\nsecond SIGINT: exiting now, without a "
                                                                    "checkpoint\n")
    with pytest.raises(Exited) as exited:
        p.handle(signal.SIGTERM, None)
    assert exited.value.args == (143,)


def test_a_signal_with_no_status_of_its_own_exits_with_1(handlers, monkeypatch):
    """A second signal that is neither SIGTERM nor SIGINT (a handler installed for another one) exits with 1."""
    monkeypatch.setattr(preemption.os, "_exit", fake_exit)
    monkeypatch.setattr(sys, "stdout", Stream())
    p = preemption.Preemption()
    p.handle(signal.SIGINT, None)
    with pytest.raises(Exited) as exited:
        p.handle(signal.SIGHUP, None)
    assert exited.value.args == (1,) and "second SIGHUP: exiting now" in sys.stdout.text


def test_the_exit_after_the_checkpoint_closes_and_names_the_resume(handlers, monkeypatch, tmp_path):
    """Preemption.exit: closes what it is given, says (flushed) which signal stopped the run and how to continue
    it, and exits with the signal's status (SIGTERM: 143)."""
    monkeypatch.setattr(sys, "stdout", Stream())
    p = preemption.Preemption()
    p.handle(signal.SIGTERM, None)
    closed = []
    thing = SimpleNamespace(close=lambda: closed.append(1))
    with pytest.raises(SystemExit) as exited:
        p.exit(tmp_path / "run", thing, thing)
    assert exited.value.code == 143 and closed == [1, 1]
    line = f"stopped by SIGTERM: checkpoint written; continue with --resume {tmp_path / 'run'}\n"
    assert sys.stdout.text.endswith(line) and sys.stdout.flushed[-1].endswith(line)


# ---------------------------------------------------------------------------------------------------------------
# rendering: the backend choice with its probe stood in for


@pytest.fixture
def fresh_choice(monkeypatch):
    """A process that has chosen nothing yet and has not imported mujoco; MUJOCO_GL restored after the test."""
    monkeypatch.setattr(rendering, "_chosen", None)
    monkeypatch.delitem(sys.modules, "mujoco", raising=False)
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    return monkeypatch


def probe(works: dict):
    """A try_backend that says (works, detail) from `works` and records what it was asked."""
    asked = []

    def try_backend(backend):
        asked.append(backend)
        return works[backend]

    return try_backend, asked


def test_egl_is_chosen_first_and_said_nowhere(fresh_choice, capsys):
    """MUJOCO_GL not set, EGL works: EGL, set in MUJOCO_GL, nothing printed, OSMesa not tried; a second call returns
    the same without trying again."""
    try_backend, asked = probe({"egl": (True, "NVIDIA"), "osmesa": (True, "llvmpipe")})
    fresh_choice.setattr(rendering, "try_backend", try_backend)
    assert rendering.choose_backend() == "egl"
    assert rendering.os.environ["MUJOCO_GL"] == "egl" and asked == ["egl"]
    assert rendering.choose_backend() == "egl" and asked == ["egl"]
    assert capsys.readouterr().out == ""


def test_osmesa_where_egl_fails_in_one_line(fresh_choice):
    """EGL fails, OSMesa works: OSMesa, with one line (flushed: it comes before the run's own output) naming EGL's
    error and OSMesa's renderer; triton is imported first (it is loaded before libOSMesa)."""
    try_backend, asked = probe({"egl": (False, "EGLError: no display"), "osmesa": (True, "llvmpipe")})
    fresh_choice.setattr(rendering, "try_backend", try_backend)
    loaded = []
    fresh_choice.setattr(rendering, "load_triton_first", lambda: loaded.append(1))
    stream = Stream()
    fresh_choice.setattr(sys, "stdout", stream)
    assert rendering.choose_backend() == "osmesa"
    assert rendering.os.environ["MUJOCO_GL"] == "osmesa" and asked == ["egl", "osmesa"] and loaded == [1]
    line = "rendering: EGL failed (EGLError: no display); using OSMesa (software, llvmpipe); set MUJOCO_GL=osmesa to " \
           "skip the EGL try\n"
    assert stream.text == line and stream.flushed == [line]


def test_neither_backend_is_one_error_line_naming_both(fresh_choice, capsys):
    """EGL and OSMesa both fail: one `error:` line with both errors and the packages of each, exit status 2."""
    try_backend, _ = probe({"egl": (False, "E1"), "osmesa": (False, "E2")})
    fresh_choice.setattr(rendering, "try_backend", try_backend)
    with pytest.raises(SystemExit) as exited:
        rendering.choose_backend()
    assert exited.value.code == 2
    assert capsys.readouterr().err == (
        f"error: MuJoCo cannot render headless here: EGL failed (E1) and OSMesa failed (E2); install EGL "
        f"({rendering.PACKAGES['egl']}) or OSMesa ({rendering.PACKAGES['osmesa']})\n")
    assert "libosmesa6" in rendering.PACKAGES["osmesa"] and "libegl1" in rendering.PACKAGES["egl"]


def test_the_users_backend_only(fresh_choice, capsys):
    """MUJOCO_GL set by the user (any case, spaces): that backend only, lower-cased; when it fails, one `error:` line
    with its error and the packages to install (a backend the project knows) or the two it knows (another)."""
    try_backend, asked = probe({"osmesa": (True, "llvmpipe"), "egl": (False, "E1"), "glfw": (False, "E3")})
    fresh_choice.setattr(rendering, "try_backend", try_backend)
    fresh_choice.setattr(rendering, "load_triton_first", lambda: None)
    fresh_choice.setenv("MUJOCO_GL", " OSMesa ")
    assert rendering.choose_backend(renders=False) == "osmesa" and asked == ["osmesa"]
    assert rendering.os.environ["MUJOCO_GL"] == "osmesa" and capsys.readouterr().out == ""
    for asked_gl, hint in (("egl", f"install {rendering.PACKAGES['egl']}"), ("glfw", "set MUJOCO_GL=egl or osmesa")):
        fresh_choice.setattr(rendering, "_chosen", None)
        fresh_choice.setenv("MUJOCO_GL", asked_gl)
        with pytest.raises(SystemExit):
            rendering.choose_backend()
        err = "E1" if asked_gl == "egl" else "E3"
        assert capsys.readouterr().err == (f"error: MuJoCo cannot render with MUJOCO_GL={asked_gl} ({err}): {hint}, "
                                           "or unset MUJOCO_GL to let the run try EGL, then OSMesa\n")


def test_a_run_that_renders_nothing_needs_no_gl(fresh_choice):
    """renders=False and MUJOCO_GL not set: `disable`, nothing tried, and the choice is not kept (a later call that
    renders still tries)."""
    try_backend, asked = probe({"egl": (True, "NVIDIA")})
    fresh_choice.setattr(rendering, "try_backend", try_backend)
    assert rendering.choose_backend(renders=False) == "disable"
    assert rendering.os.environ["MUJOCO_GL"] == "disable" and asked == []
    fresh_choice.delenv("MUJOCO_GL")
    assert rendering.choose_backend() == "egl" and asked == ["egl"]


def test_after_mujoco_is_imported_nothing_is_tried(fresh_choice):
    """In a process that has imported mujoco, the backend was fixed by that import: MUJOCO_GL as it is ('' unset)."""
    try_backend, asked = probe({})
    fresh_choice.setattr(rendering, "try_backend", try_backend)
    fresh_choice.setitem(sys.modules, "mujoco", SimpleNamespace())
    assert rendering.choose_backend() == ""
    fresh_choice.setenv("MUJOCO_GL", "glfw")
    assert rendering.choose_backend() == "glfw" and asked == []


def test_try_backend_runs_the_probe_with_that_backend(monkeypatch):
    """try_backend: the probe runs in a child interpreter with MUJOCO_GL=backend (the rest of the environment kept),
    within PROBE_TIMEOUT_S (60 s); success gives the renderer's name, stripped; a failure the last non-blank line of
    its stderr (200 characters at most), or its exit status when it said nothing; a timeout says so."""
    calls = []
    results = iter([
        subprocess.CompletedProcess([], 0, stdout="  llvmpipe (LLVM 15)\n", stderr=""),
        subprocess.CompletedProcess([], 1, stdout="", stderr="warning: x\nwarning: z\n  RuntimeError: " + "y" * 300 + "  \n\n"),
        subprocess.CompletedProcess([], 139, stdout="", stderr=" \n"),
    ])

    def run(cmd, **kwargs):
        calls.append((cmd, kwargs))
        if len(calls) == 4:
            raise subprocess.TimeoutExpired(cmd, kwargs["timeout"])
        return next(results)

    monkeypatch.setattr(rendering.subprocess, "run", run)
    monkeypatch.setenv("SOME_VAR", "kept")
    assert rendering.try_backend("osmesa") == (True, "llvmpipe (LLVM 15)")
    cmd, kwargs = calls[0]
    assert cmd == [sys.executable, "-c", rendering.PROBE]
    assert kwargs["env"]["MUJOCO_GL"] == "osmesa" and kwargs["env"]["SOME_VAR"] == "kept"
    assert (kwargs["timeout"], kwargs["capture_output"], kwargs["text"]) == (60, True, True)
    assert rendering.try_backend("egl") == (False, ("RuntimeError: " + "y" * 300)[:200])
    assert rendering.try_backend("egl") == (False, "exit status 139")
    assert rendering.try_backend("egl") == (False, "no context within 60 s")


# ---------------------------------------------------------------------------------------------------------------
# training_run.Run with stand-in nets


@dataclass
class Args:
    """The fields of a VLM script's Args that fudrl_utils reads (run_args.VLMRunArgs)."""
    task: str = "door-open"
    seed: int = 3
    exp_name: str = "pinned"
    output_dir: str = "runs"
    resume: Optional[str] = None
    cuda: bool = False
    total_timesteps: int = 2000
    learning_starts: int = 0
    log_every: int = 5
    checkpoint_every: int = 2
    keep_checkpoint: bool = False
    save_model: bool = False
    ras_window: int = 2
    track: bool = False
    wandb_project_name: str = "fudrl"
    wandb_entity: Optional[str] = None
    preload_positives: Optional[str] = None
    num_preload: Optional[int] = None
    buffer_size: int = 1000
    vlm: str = "random:tiny"
    save_positives: Optional[str] = None
    stop_after_successes: Optional[int] = None
    overwrite: bool = False


@dataclass
class LoopState:
    episode: int = 0


class Net:
    """A stand-in for a net: one tensor in its state dict."""

    def __init__(self, value: float = 0.0):
        self.w = torch.tensor([value])

    def state_dict(self) -> dict:
        return {"w": self.w.clone()}

    def load_state_dict(self, state: dict) -> None:
        self.w = state["w"].clone()


class Writer:
    """Stands in for positives_file.Writer: the episodes it was given."""

    def __init__(self):
        self.episodes = []

    def add(self, transitions, frames) -> None:
        self.episodes.append((transitions, frames))


RUN_FIELDS = ["global_step", "episode", "success", "first_success_step", "episodic_return", "r_D", "lam",
              "wall_time"]


def make_run(tmp_path, handlers, **changes) -> training_run.Run:
    args = Args(output_dir=str(tmp_path), **changes)
    run = training_run.Run(args, "sac_fudrl.py", torch.device("cpu"), None, None, nets={"net": Net()}, agent={},
                           dims=(39, 4, None), fields=RUN_FIELDS, state=LoopState())
    return run


def test_run_episode_end_writes_the_row_of_the_episode(tmp_path, handlers, monkeypatch, capsys):
    """Run.episode_end: the row of episodes.csv: its step, its number (1, 2, ...), success at any step, the first
    successful step (1-based: index 2 -> 3; '' without success), the return rounded to 4 decimals, the script's
    reward and chart columns, and the wall time so far (2 decimals); a successful episode goes to the positives
    file with its transitions."""
    clock = Clock(100.0)
    monkeypatch.setattr(records, "time", clock)
    run = make_run(tmp_path, handlers)
    run.positives_writer = Writer()
    clock.now = 112.3456
    run.episode_end(500, np.array([0, 0, 1, 1, 0]), -493.123456, [], trace={"r_D": np.array([1, 2, 3, 4, 5.0])},
                    transitions=("T", "F"), rewards={"r_D": 0.5}, charts={"lam": 80})
    run.episode_end(1000, [False, False], np.float32(-500.0), [], rewards={"r_D": 0.25}, charts={"lam": 81})
    run.preemption.release()
    run.records.close()
    rows = rows_of(run.dir / "episodes.csv")
    assert rows[0] == {"global_step": "500", "episode": "1", "success": "1", "first_success_step": "3",
                       "episodic_return": "-493.1235", "r_D": "0.5", "lam": "80", "wall_time": "12.35"}
    assert rows[1] == {"global_step": "1000", "episode": "2", "success": "0", "first_success_step": "",
                       "episodic_return": "-500.0", "r_D": "0.25", "lam": "81", "wall_time": "12.35"}
    assert run.positives_writer.episodes == [("T", "F")]  # the success only
    assert run.steps_done == 1000
    # the trace has the episode's success beside its rewards
    assert (run.dir / "traces" / "last_success.csv").read_text().splitlines() == [
        "step,r_D,success", "1,1.0,0.0", "2,2.0,0.0", "3,3.0,1.0", "4,4.0,1.0", "5,5.0,0.0"]
    assert not (run.dir / "traces" / "last_failure.csv").exists()  # the second episode had no trace
    assert "episode=2, global_step=1000, success=0, ras=0.500, r_D=0.250, lam=81" in capsys.readouterr().out
    assert read_scalars(run.dir, "rewards/r_D") == [(500, 0.5), (1000, 0.25)]
    assert read_scalars(run.dir, "charts/lam") == [(500, 80.0), (1000, 81.0)]


def test_run_stops_after_enough_successes_of_a_vlm_script_only(tmp_path, handlers):
    """Run.enough_successes: --stop-after-successes 2 of a VLM script: not after one success, yes after two; a run
    without a VLM never stops on it."""
    vlm = SimpleNamespace(dim=8, dtype_name="float32", fingerprint="f")
    args = Args(output_dir=str(tmp_path), stop_after_successes=2)
    run = training_run.Run(args, "sac_fudrl.py", torch.device("cpu"), None, None, nets={}, agent={},
                           dims=(39, 4, 8), fields=RUN_FIELDS, state=LoopState(), vlm=vlm,
                           texts={"goal_text": "g", "baseline_text": "b"})
    run.preemption.release()
    run.episode_end(500, [1], 0.0, [])
    assert not run.enough_successes()
    run.episode_end(1000, [0], 0.0, [])
    assert not run.enough_successes()
    run.episode_end(1500, [1], 0.0, [])
    assert run.enough_successes()
    run.records.close()
    plain = make_run(tmp_path, handlers, stop_after_successes=1)
    plain.preemption.release()
    plain.episode_end(500, [1], 0.0, [])
    assert not plain.enough_successes()
    plain.records.close()


def test_run_log_scalars_every_log_every_steps(tmp_path, handlers):
    """Run.log_scalars: only where (global_step + 1) is a multiple of --log-every (5), at that step: steps 3 and 4
    give one point at 5, under losses/ and rewards/."""
    run = make_run(tmp_path, handlers)
    run.preemption.release()
    run.log_scalars(3, {"qf": torch.tensor(1.0)}, {"r_D": 2.0})
    run.log_scalars(4, {"qf": torch.tensor(3.0)}, {"r_D": 4.0})
    run.log_scalars(9, {"qf": 5.0})
    run.records.close()
    assert read_scalars(run.dir, "losses/qf") == [(5, 3.0), (10, 5.0)]
    assert read_scalars(run.dir, "rewards/r_D") == [(5, 4.0)]


def test_run_step_end_progress_and_checkpoints(tmp_path, handlers, monkeypatch, capsys):
    """Run.step_end: the progress line at steps that are multiples of --log-every (5), with what is shown; a
    checkpoint at the end of every --checkpoint-every (2) episodes, given the loop's state, the time so far, the rows
    logged and the positives saved."""
    run = make_run(tmp_path, handlers)
    run.preemption.release()
    saved = []
    monkeypatch.setattr(run.checkpointer, "save", lambda step, loop: saved.append((step, loop)))
    capsys.readouterr()  # the start block
    run.step_end(3, False, alpha=0.5)  # step 4: no line
    assert capsys.readouterr().out == "" and run.steps_done == 4
    run.step_end(4, False, alpha=0.5)
    out = capsys.readouterr().out
    assert out.startswith("step 5/2,000 (0.2%)") and out.endswith("| success 0.000 | alpha 0.5\n")
    run.episode_end(10, [0], 0.0, [])
    run.step_end(9, True)  # one episode: no checkpoint
    assert saved == []
    run.episode_end(20, [1], 0.0, [])
    run.loop_state.episode = 2
    run.step_end(19, True)  # two episodes: a checkpoint at step 20
    assert [s for s, _ in saved] == [20]
    loop = saved[0][1]
    assert (loop["episode"], loop["log_rows"], loop["saved_episodes"]) == (2, 2, None)
    assert loop["elapsed"] >= 0
    run.step_end(20, False)  # not at an episode's end: none
    assert len(saved) == 1
    run.records.close()


def test_run_step_end_on_a_signal_checkpoints_and_exits(tmp_path, handlers, monkeypatch):
    """Run.step_end after a SIGTERM: a checkpoint at this step boundary (not at an episode's end), then the exit
    with 143 closing the records."""
    monkeypatch.setattr(sys, "stdout", Stream())
    closed = []
    args = Args(output_dir=str(tmp_path), checkpoint_every=0)
    run = training_run.Run(args, "sac_fudrl.py", torch.device("cpu"), None, None, nets={}, agent={},
                           dims=(39, 4, None), fields=RUN_FIELDS, state=LoopState(),
                           close=(SimpleNamespace(close=lambda: closed.append("renderer")),))
    saved = []
    monkeypatch.setattr(run.checkpointer, "save", lambda step, loop: saved.append(step))
    run.step_end(0, True)
    assert saved == []  # --checkpoint-every 0: none
    run.preemption.handle(signal.SIGTERM, None)
    with pytest.raises(SystemExit) as exited:
        run.step_end(6, False)
    assert exited.value.code == 143 and saved == [7]
    assert run.records.episodes.file.closed and closed == ["renderer"]
    assert sys.stdout.text.endswith(f"continue with --resume {run.dir}\n")


def test_checkpoint_every_episode(tmp_path, handlers, monkeypatch):
    """--checkpoint-every 1: a checkpoint at the end of each episode."""
    run = make_run(tmp_path, handlers, checkpoint_every=1)
    run.preemption.release()
    saved = []
    monkeypatch.setattr(run.checkpointer, "save", lambda step, loop: saved.append(step))
    for step in (9, 19):
        run.episode_end(step + 1, [0], 0.0, [])
        run.step_end(step, True)
    run.records.close()
    assert saved == [10, 20]


def test_run_finish_writes_the_summary(tmp_path, handlers, monkeypatch, capsys):
    """Run.finish: gives the signal handlers back, removes the checkpoint, closes what it was given, writes
    summary.json with the start block's values and the extra ones, and says where the run is. Episodes (0, 1) with
    w = 2 at a 2,000-step budget: closest end step 1,000, RAS (0 + 1) / 2 = 0.5; TTFS 2."""
    closed = []
    args = Args(output_dir=str(tmp_path))
    run = training_run.Run(args, "sac_fudrl.py", torch.device("cpu"), None, None, nets={}, agent={},
                           dims=(39, 4, None), fields=RUN_FIELDS, state=LoopState(),
                           close=(SimpleNamespace(close=lambda: closed.append(1)), None))
    run.episode_end(500, [0], 0.0, [])
    run.episode_end(1000, [1], 0.0, [])
    finished = []
    monkeypatch.setattr(run.checkpointer, "finish", lambda step, loop, keep=False: finished.append((step, keep)))
    summary = run.finish({"note": "x"})
    assert signal.getsignal(signal.SIGTERM) == handlers[signal.SIGTERM]
    assert finished == [(1000, False)] and closed == [1]
    assert (summary["ras_at_budget"], summary["ttfs"], summary["episodes"], summary["note"]) == (0.5, 2, 2, "x")
    assert summary["run_dir"] == str(run.dir) and "positives_saved" not in summary
    out = capsys.readouterr().out.splitlines()[-1]
    assert out.startswith(f"done: {run.dir} ras_at_budget=0.5 ttfs=2 sps=")
    assert run.records.episodes.file.closed


def test_a_stage_1_that_came_short_keeps_its_checkpoint(tmp_path, handlers, monkeypatch, capsys):
    """A VLM run with --save-positives and --stop-after-successes 3 that saved 1: the summary says 1 of 3, the
    checkpoint is kept (keep=True) and a warning says how to go on; a run from scratch removed an old positives
    file of that name first."""
    pos = tmp_path / "pos.npz"
    pos.write_text("old")
    vlm = SimpleNamespace(dim=8, dtype_name="float32", fingerprint="fp")
    args = Args(output_dir=str(tmp_path), save_positives=str(pos), stop_after_successes=3)
    run = training_run.Run(args, "sac_fudrl.py", torch.device("cpu"), None, None, nets={}, agent={},
                           dims=(39, 4, 8), fields=RUN_FIELDS, state=LoopState(), vlm=vlm,
                           texts={"goal_text": "g", "baseline_text": "b"}, image={"camera": "corner2"})
    assert not pos.exists()
    assert run.positives_writer.meta == {"task": "door-open", "seed": 3, "vlm": "random:tiny", "vlm_fingerprint": "fp",
                                         "emb_dim": 8, "image": {"camera": "corner2"},
                                         "project_version": training_run.PROJECT_VERSION, "goal_text": "g",
                                         "baseline_text": "b", "format": "fudrl-positives/1"}
    run.positives_writer.episodes = ["one"]
    finished = []
    monkeypatch.setattr(run.checkpointer, "finish", lambda step, loop, keep=False: finished.append((step, keep,
                                                                                                   loop)))
    run.steps_done = 700
    summary = run.finish()
    assert (summary["positives_saved"], summary["positives_asked"]) == (1, 3)
    assert finished[0][:2] == (700, True) and finished[0][2]["saved_episodes"] == ["one"]
    out = capsys.readouterr().out
    assert (f"warning: Stage 1 came short: 1 of the 3 successful episodes asked for are in {pos} (the budget ran out "
            f"first); its checkpoint is kept: continue with --resume {run.dir} --total-timesteps N") in out
    assert "VLM           random:tiny (8-d, image tower in float32)" in out  # the start block


def test_a_resumed_run_puts_back_the_loop_state_and_the_saved_episodes(tmp_path, handlers, monkeypatch):
    """Run on --resume: the run folder is the resumed one, the checkpoint's loop state goes back into the script's
    LoopState field by field, the positives file keeps its episodes (the checkpoint's list; the file is not removed),
    episodes.csv keeps the checkpoint's 2 rows of 3, and the step count starts at the checkpoint's 1,000."""
    first = make_run(tmp_path, handlers)
    first.preemption.release()
    for e in range(3):
        first.episode_end(500 * (e + 1), [e % 2], 0.0, [])
    first.records.close()
    pos = tmp_path / "pos.npz"
    pos.write_text("kept")
    loop = {"global_step": 1000, "log_rows": 2, "elapsed": 60.0, "saved_episodes": ["e1"], "episode": 2}
    envs = []
    monkeypatch.setattr(training_run.checkpoint, "set_env_state", lambda env, state: envs.append((env, state)))
    ckpt = {"loop": loop, "objects": {"net": {"w": torch.tensor([7.0])}}, "rows": {}, "serial": 3,
            "env": {"mj": "the env's state"}, "rng": training_run.checkpoint.rng_state()}
    vlm = SimpleNamespace(dim=8, dtype_name="float32", fingerprint="fp")
    args = Args(output_dir=str(tmp_path / "elsewhere"), resume=str(first.dir), save_positives=str(pos))
    state, net, env = LoopState(), Net(), SimpleNamespace(name="env")
    run = training_run.Run(args, "sac_fudrl.py", torch.device("cpu"), ckpt, env, nets={"net": net}, agent={},
                           dims=(39, 4, 8), fields=RUN_FIELDS, state=state, vlm=vlm, texts={"goal_text": "g"})
    run.preemption.release()
    assert net.w.tolist() == [7.0] and envs == [(env, {"mj": "the env's state"})]  # the checkpoint's, put back
    assert run.dir == first.dir and not (tmp_path / "elsewhere").exists()
    assert pos.read_text() == "kept" and run.positives_writer.episodes == ["e1"]
    assert state.episode == 2 and run.loop_state is state
    assert (run.start_step, run.steps_done, len(run.records.episodes)) == (1000, 1000, 2)
    assert run.checkpoint_state() == {"episode": 2, "elapsed": pytest.approx(60.0, abs=5), "log_rows": 2,
                                      "saved_episodes": ["e1"]}
    run.records.close()


def test_run_episode_end_saves_the_gif_of_its_frames(tmp_path, handlers):
    """Run.episode_end with frames: the episode's GIF, videos/episode_1.gif, with each frame."""
    from PIL import Image

    run = make_run(tmp_path, handlers)
    run.preemption.release()
    run.episode_end(500, [0], 0.0, [np.full((8, 8, 3), 80 * i, np.uint8) for i in range(3)])
    run.records.close()
    with Image.open(run.dir / "videos" / "episode_1.gif") as gif:
        assert gif.n_frames == 3


def test_run_finish_saves_the_agent_with_its_dims(tmp_path, handlers, capsys):
    """Run.finish of a fresh run that took no step (--save-model): agent.pt holds the agent's state dicts, the dims
    given (obs 39, action 4, no embedding), the script and step 0; no step in the process: 0 steps/s."""
    args = Args(output_dir=str(tmp_path), save_model=True)
    run = training_run.Run(args, "sac_fudrl.py", torch.device("cpu"), None, None, nets={"net": Net()},
                           agent={"policy": Net(2.5)}, dims=(39, 4, None), fields=RUN_FIELDS, state=LoopState())
    summary = run.finish()
    assert summary["sps"] == 0.0 and run.start_step == 0
    agent = torch.load(run.dir / "agent.pt", weights_only=True)
    assert (agent["obs_dim"], agent["act_dim"], agent["emb_dim"], agent["global_step"]) == (39, 4, None, 0)
    assert agent["policy"]["w"].tolist() == [2.5] and agent["script"] == "sac_fudrl.py"
    assert agent["args"]["seed"] == 3
    assert not (run.dir / "checkpoint.pt").exists()


def vlm_run(tmp_path, **changes) -> training_run.Run:
    """A VLM script's Run (stand-in VLM) with its checkpointer's finish recorded in run.finished."""
    vlm = SimpleNamespace(dim=8, dtype_name="float32", fingerprint="fp")
    args = Args(output_dir=str(tmp_path), **changes)
    run = training_run.Run(args, "sac_fudrl.py", torch.device("cpu"), None, None, nets={}, agent={},
                           dims=(39, 4, 8), fields=RUN_FIELDS, state=LoopState(), vlm=vlm,
                           texts={"goal_text": "g", "baseline_text": "b"})
    run.finished = []
    run.checkpointer.finish = lambda step, loop, keep=False: run.finished.append(keep)
    return run


def test_a_stage_1_that_reached_its_count_stops_and_keeps_no_checkpoint(tmp_path, handlers, capsys):
    """--save-positives with --stop-after-successes 2, and 2 successes saved (of 3 episodes): the closing lines say
    it stopped on 2 successful episodes; 2 of 2 is not short: no warning, the checkpoint not kept."""
    run = vlm_run(tmp_path, save_positives=str(tmp_path / "pos.npz"), stop_after_successes=2)
    run.positives_writer = Writer()
    for step, z in ((500, 1), (1000, 0), (1500, 1)):
        run.episode_end(step, [z], 0.0, [], transitions=(step, z))
    assert run.positives_writer.episodes == [(500, 1), (1500, 1)]
    summary = run.finish()
    out = capsys.readouterr().out
    assert "stopping: 2 successful episodes (--stop-after-successes)\n" in out and "warning" not in out
    assert run.finished == [False] and (summary["positives_saved"], summary["positives_asked"]) == (2, 2)


def test_a_vlm_run_that_saves_nothing_is_never_short(tmp_path, handlers, capsys):
    """--stop-after-successes 2 without --save-positives: it still stops on its count, but there is no Stage 1 to
    come short: no positives in the summary, no warning, no checkpoint kept."""
    run = vlm_run(tmp_path, stop_after_successes=2)
    run.episode_end(500, [0], 0.0, [])
    summary = run.finish()
    assert "positives_saved" not in summary and "positives_asked" not in summary
    assert run.finished == [False] and "warning" not in capsys.readouterr().out


def test_a_stage_1_that_saved_nothing_says_no_file_was_written(tmp_path, handlers, capsys):
    """A Stage 1 short by all it asked for (0 of 2): the warning says none were saved and no positives file was
    written (rather than naming a file that is not there)."""
    pos = tmp_path / "pos.npz"
    run = vlm_run(tmp_path, save_positives=str(pos), stop_after_successes=2)
    run.finish()
    assert ("warning: Stage 1 came short: 0 of the 2 successful episodes asked for were saved: no positives file was "
            "written (the budget ran out first)") in capsys.readouterr().out
    assert run.finished == [True] and not pos.exists()
