"""What a careful user meets first: run folders from elsewhere cannot run code, the ETA does not mislead, and the
report reads a sweep folder that holds broken runs."""
import csv
import importlib.util
import json
import os
import random
import shlex
from collections import OrderedDict
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import pytest
import torch

from conftest import ROOT, load_script, run_python
from fudrl_utils import records, resume


# ---------------------------------------------------------------------------------------------------------------
# 1. Safe checkpoints: a checkpoint or agent.pt whose pickle would run code is refused, and the code does not run


class Payload:
    """Unpickling it runs a shell command that creates `marker`."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {shlex.quote(str(self.marker))}",)


@dataclass
class RunArgs:
    total_timesteps: int = 100
    lr: float = 0.1
    seed: int = 0
    resume: Optional[str] = None
    output_dir: str = "runs"


def one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


def test_the_payload_runs_code_when_unpickled_unsafely(tmp_path):
    """The check of the tests below: loaded without weights_only, this file does create its marker."""
    marker = tmp_path / "MARKER"
    torch.save({"evil": Payload(marker)}, tmp_path / "evil.pt")
    torch.load(tmp_path / "evil.pt", weights_only=False)
    assert marker.exists()


def test_a_checkpoint_that_would_run_code_is_refused_in_one_line(tmp_path, capsys):
    run_dir, marker = tmp_path / "run", tmp_path / "MARKER"
    run_dir.mkdir()
    torch.save({"script": "sac_x", "args": asdict(RunArgs()), "loop": {"global_step": 10}, "evil": Payload(marker)},
               run_dir / "checkpoint.pt")
    with pytest.raises(SystemExit) as stop:
        resume.resume_args(RunArgs(resume=str(run_dir)), RunArgs(), "sac_x")
    assert stop.value.code == 2
    line = one_error_line(capsys.readouterr().err)
    assert line == (f"error: --resume {str(run_dir)!r}: checkpoint.pt holds objects a safe load refuses (it names "
                    "posix.system); only checkpoints written by this version of the code can be resumed")
    assert not marker.exists()


def test_an_unreadable_checkpoint_keeps_its_own_error(tmp_path, capsys):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "checkpoint.pt").write_bytes(b"PK\x03\x04 cut short")
    with pytest.raises(SystemExit):
        resume.resume_args(RunArgs(resume=str(run_dir)), RunArgs(), "sac_x")
    assert one_error_line(capsys.readouterr().err).startswith(f"error: --resume {str(run_dir)!r}: cannot read "
                                                              "checkpoint.pt (")


@pytest.mark.slow  # a process of its own
def test_the_script_refuses_such_a_checkpoint(tmp_path):
    run_dir, marker = tmp_path / "run", tmp_path / "MARKER"
    run_dir.mkdir()
    torch.save({"script": "sac_baseline", "args": {}, "loop": {"global_step": 10}, "evil": Payload(marker)},
               run_dir / "checkpoint.pt")
    proc = run_python(ROOT / "sac_baseline.py", "--resume", run_dir, timeout=120)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr
    assert "checkpoint.pt holds objects a safe load refuses (it names posix.system)" in one_error_line(proc.stderr)
    assert not marker.exists()


@pytest.mark.slow  # a process of its own
def test_evaluate_refuses_an_agent_file_that_would_run_code(tmp_path, capsys):
    marker, path = tmp_path / "MARKER", tmp_path / "agent.pt"
    torch.save({"format": "fudrl-agent/1", "script": "sac_baseline.py", "args": {"task": "door-open"}, "obs_dim": 39,
                "act_dim": 4, "actor": {}, "evil": Payload(marker)}, path)
    ev = load_script("tools/evaluate.py")
    assert ev.main([str(path), "--episodes", "1", "--device", "cpu"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert line == (f"error: {str(path)!r} holds objects a safe load refuses (it names posix.system); only agent "
                    "files written by this code can be evaluated")
    assert not marker.exists()

    proc = run_python(ROOT / "tools" / "evaluate.py", path, "--episodes", 1, "--device", "cpu", timeout=120)
    assert proc.returncode == 2 and one_error_line(proc.stderr) == line, proc.stderr
    assert not marker.exists() and not (tmp_path / "eval.json").exists()


def same(a, b, where="state") -> None:
    """a and b are equal and of the same types all the way down; arrays to the byte (NaN included)."""
    assert type(a) is type(b), (where, type(a), type(b))
    if isinstance(a, np.ndarray):
        assert (a.dtype, a.shape, a.tobytes()) == (b.dtype, b.shape, np.ascontiguousarray(b).tobytes()), where
    elif isinstance(a, np.generic):
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), where
    elif isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and torch.equal(a, b), where
    elif isinstance(a, dict):
        assert list(a) == list(b), where
        for k in a:
            same(a[k], b[k], f"{where}[{k!r}]")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            same(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


def test_encode_decode_round_trip_through_a_weights_only_load(tmp_path):
    random.seed(3)
    np.random.seed(4)
    np.random.standard_normal(3)  # a cached Gaussian in the legacy state
    mt = np.random.Generator(np.random.MT19937(5))  # its state holds a uint32 array
    pcg = np.random.default_rng(6)  # its state holds 128-bit Python ints
    net = torch.nn.Linear(3, 2)
    state = {
        "arrays": [np.array([0.1, np.nan, -np.inf]), np.arange(6, dtype=np.float32).reshape(2, 3),
                   np.array([1.5, -2.25], np.float16), np.array([-(2**62), 7]), np.array([3, 4], np.int32),
                   np.array([255, 0], np.uint8), np.array([True, False]), np.array([2**32 - 1], np.uint32),
                   np.array(2.5), np.zeros((0, 3)), np.arange(12.0).reshape(3, 4)[:, ::2],
                   np.array([1.0, 2.0], dtype=">f8")],
        "scalars": (np.float64(0.1), np.int64(-3), np.float32(1.25), np.bool_(True), 7, 0.5, "text", None, True),
        "python_random": random.getstate(),
        "numpy_random": np.random.get_state(),
        "generators": {"mt": mt.bit_generator.state, "pcg": pcg.bit_generator.state},
        "nested": {"a": [{"b": (np.array([1, 2]), [np.float64(3.0)])}], 1: ()},
        "tensor": torch.arange(4, dtype=torch.int16),
        "net": net.state_dict(),
    }
    path = tmp_path / "state.pt"
    torch.save(resume.encode(state), path)
    back = resume.decode(torch.load(path, weights_only=True))
    same(state, back)
    assert isinstance(back["net"], OrderedDict) and back["net"]._metadata == state["net"]._metadata
    # and the generators go on as they would have
    expected = (random.random(), np.random.standard_normal(2).tolist(), mt.random(), pcg.random())
    random.setstate(back["python_random"])
    np.random.set_state(back["numpy_random"])
    mt.bit_generator.state, pcg.bit_generator.state = back["generators"]["mt"], back["generators"]["pcg"]
    assert (random.random(), np.random.standard_normal(2).tolist(), mt.random(), pcg.random()) == expected


def test_encode_refuses_what_a_safe_load_would_refuse():
    with pytest.raises(TypeError, match=r"state\['x'\]\[1\]: a NumPy array of Python objects"):
        resume.encode({"x": [1, np.array([object()])]})
    with pytest.raises(TypeError, match=r"state\['p'\]: a \S*Payload cannot be stored safely"):
        resume.encode({"p": Payload(Path("unused"))})
    with pytest.raises(TypeError, match="the key '__numpy__' is reserved"):
        resume.encode({"__numpy__": 1})


def test_save_checkpoint_and_save_agent_write_what_a_weights_only_load_reads(tmp_path):
    loop = {"global_step": 50, "obs": np.linspace(0, 1, 39), "saved_episodes": [(np.ones((2, 39), np.float32),
            np.zeros(2, bool), np.zeros(8, np.float16))], "log_rows": 3}
    resume.save_checkpoint(tmp_path, "sac_x", RunArgs(seed=3), {"loop": loop, "rng": resume.rng_state()})
    raw = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert raw["loop"]["log_rows"] == 3 and raw["loop"]["obs"]["__numpy__"] == "array"
    merged, ckpt = resume.resume_args(RunArgs(resume=str(tmp_path)), RunArgs(), "sac_x")
    assert merged.seed == 3
    same(loop, ckpt["loop"])

    actor = torch.nn.Linear(39, 4)
    path = resume.save_agent(tmp_path, "sac_baseline.py", RunArgs(seed=3), 39, 4, 50, None, {"actor": actor})
    agent = torch.load(path, weights_only=True)
    assert agent["args"] == asdict(RunArgs(seed=3)) and (agent["obs_dim"], agent["global_step"]) == (39, 50)
    assert torch.equal(agent["actor"]["weight"], actor.weight)


def test_env_state_comes_back_bit_for_bit_through_the_file(tmp_path):
    import sac_baseline as sb

    env, fresh = sb.make_env("door-open", 0), sb.make_env("door-open", 0)
    env.reset()
    for _ in range(7):
        env.step(env.action_space.sample())
    torch.save(resume.encode({"env": resume.env_state(env)}), tmp_path / "env.pt")
    fresh.reset()
    resume.set_env_state(fresh, resume.decode(torch.load(tmp_path / "env.pt", weights_only=True))["env"])
    for _ in range(5):  # the same sampled actions, the same observations to the bit
        a, b = env.action_space.sample(), fresh.action_space.sample()
        assert np.array_equal(a, b)
        assert env.step(a)[0].tobytes() == fresh.step(b)[0].tobytes()


# ---------------------------------------------------------------------------------------------------------------
# 2. The progress line before and after learning_starts


class Clock:
    def __init__(self, now: float):
        self.now = now

    def time(self) -> float:
        return self.now


def test_progress_before_and_after_learning_starts(monkeypatch):
    clock = Clock(100.0)
    monkeypatch.setattr(records, "time", clock)
    progress = records.Progress(total=10_000, window=2, learning_starts=3000)
    clock.now = 110.0
    assert progress.mark(1000) == pytest.approx(100.0)  # 1,000 random steps in 10 s
    # the random phase has 2,000 steps left at 100 steps/s: 20 s
    assert progress.line(1000, 100.0, success="0.000") == (
        "step 1,000/10,000 (10.0%) | 100.0 steps/s | elapsed 0:00:10 | ETA random phase 0:00:20 (training speed not "
        "yet known) | success 0.000"
    )
    clock.now = 120.0
    progress.mark(2000)
    clock.now = 130.0
    sps = progress.mark(3000)  # the random phase ends here: its last interval's speed
    assert sps == pytest.approx(100.0)
    assert progress.line(3000, sps) == (
        "step 3,000/10,000 (30.0%) | 100.0 steps/s | elapsed 0:00:30 | ETA ? (training speed not yet known)"
    )
    clock.now = 230.0
    sps = progress.mark(4000)  # training: (4000 - 3000) / (230 - 130); with the random marks 2000 / 110 = 18.2
    assert sps == pytest.approx(10.0)
    # 6,000 steps to go at 10 steps/s: 600 s
    assert progress.line(4000, sps) == "step 4,000/10,000 (40.0%) | 10.0 steps/s | elapsed 0:02:10 | ETA 0:10:00"
    clock.now = 330.0
    assert progress.mark(5000) == pytest.approx(10.0)  # (5000 - 3000) / (330 - 130)
    clock.now = 355.0
    sps = progress.mark(6000)  # the window of 3 marks: (6000 - 4000) / (355 - 230)
    assert sps == pytest.approx(16.0)
    assert progress.line(6000, sps).endswith("| 16.0 steps/s | elapsed 0:04:15 | ETA 0:04:10")  # 4,000 / 16


def test_progress_when_learning_starts_falls_between_marks(monkeypatch):
    clock = Clock(0.0)
    monkeypatch.setattr(records, "time", clock)
    progress = records.Progress(total=10_000, window=10, learning_starts=2500)
    clock.now = 10.0
    progress.mark(1000)
    clock.now = 20.0
    assert progress.line(2000, progress.mark(2000)).endswith("| ETA random phase 0:00:05 (training speed not yet "
                                                             "known)")  # 500 steps at 100 steps/s
    clock.now = 65.0
    sps = progress.mark(3000)  # 500 random and 500 training steps: not the training speed
    assert sps == pytest.approx(1000 / 45)
    assert progress.line(3000, sps) == (
        "step 3,000/10,000 (30.0%) | 22.2 steps/s | elapsed 0:01:05 | ETA ? (training speed not yet known)"
    )
    clock.now = 165.0
    sps = progress.mark(4000)  # from the mark at 3,000 only: 1,000 / 100
    assert sps == pytest.approx(10.0)
    assert progress.line(4000, sps).endswith("| 10.0 steps/s | elapsed 0:02:45 | ETA 0:10:00")


def test_progress_of_a_run_resumed_after_learning_starts(monkeypatch):
    clock = Clock(0.0)
    monkeypatch.setattr(records, "time", clock)
    progress = records.Progress(total=10_000, start_step=5000, elapsed=100.0, learning_starts=3000)
    clock.now = 50.0
    sps = progress.mark(6000)  # 1,000 steps in 50 s
    assert sps == pytest.approx(20.0)
    # 4,000 steps to go at 20 steps/s: 200 s; elapsed 100 + 50 s
    assert progress.line(6000, sps) == "step 6,000/10,000 (60.0%) | 20.0 steps/s | elapsed 0:02:30 | ETA 0:03:20"


# ---------------------------------------------------------------------------------------------------------------
# 6. benchmark/report.py on a sweep folder with broken runs

EPISODE_COLUMNS = ["global_step", "episode", "success", "first_success_step", "episodic_return", "wall_time"]


def episode_rows(successes: list) -> list:
    return [[500 * (i + 1), i + 1, z, 7 if z else "", -493.0 if z else -500.0, i] for i, z in enumerate(successes)]


def write_run(root: Path, task: str, seed: int, successes: list, summary: bool = True, csv_text: str = None,
              exp_name: str = "sac") -> Path:
    """A run folder as the scripts write it (500-step episodes, a budget of 2,000 steps, w = 2)."""
    run_dir = root / f"{task}__{exp_name}__{seed}__1700000000"
    run_dir.mkdir(parents=True)
    if csv_text is None:
        with open(run_dir / "episodes.csv", "w", newline="") as f:
            csv.writer(f).writerows([EPISODE_COLUMNS, *episode_rows(successes)])
    elif csv_text:
        (run_dir / "episodes.csv").write_text(csv_text)
    if summary:
        (run_dir / "summary.json").write_text(json.dumps({
            "args": {"task": task, "seed": seed, "exp_name": exp_name, "total_timesteps": 2000},
            "episodes": len(successes), "ras_window": 2,
            "ras_at_budget": sum(successes[-2:]) / 2, "ttfs": successes.index(1) + 1 if 1 in successes else None,
        }))
    return run_dir


@pytest.fixture
def sweep(tmp_path):
    """Good runs of `sac`, w = 2 at 2,000 steps (episodes 3 and 4; RAS = their mean):
    door-open seed 0 [0, 1, 1, 0] -> 0.5, seed 1 [0, 0, 1, 1] -> 1.0: 75.0
    push seed 0, unfinished, [0, 1, 1] and a last row cut short (dropped): episode 3 ends closest to 2,000,
        episodes 2 and 3 -> 1.0: 100.0
    Avg 87.5. Every broken run succeeds in every episode: were one read, door-open would not be 75.0."""
    root = tmp_path / "runs"
    write_run(root, "door-open", 0, [0, 1, 1, 0])
    write_run(root, "door-open", 1, [0, 0, 1, 1])
    rows = "\n".join(",".join(map(str, r)) for r in [EPISODE_COLUMNS, *episode_rows([0, 1, 1])])
    write_run(root, "push", 0, [0, 1, 1], summary=False, csv_text=rows + "\n2000,4,0,,-5")
    broken = {
        "half-written summary": write_run(root, "door-open", 2, [1, 1, 1, 1]),
        "summary, no episodes.csv": write_run(root, "door-open", 3, [1, 1, 1, 1], csv_text=""),
        "half row": write_run(root, "door-open", 4, [1, 1, 1, 1], csv_text="\n".join(
            ",".join(map(str, r)) for r in [EPISODE_COLUMNS, *episode_rows([1, 1, 1])]) + "\n2000,4,1\n"),
        "cut at a row boundary": write_run(root, "door-open", 5, [1, 1, 1, 1], csv_text="\n".join(
            ",".join(map(str, r)) for r in [EPISODE_COLUMNS, *episode_rows([1, 1])]) + "\n"),
    }
    summary = broken["half-written summary"] / "summary.json"
    summary.write_text(summary.read_text()[:40])
    for name, content in (("tensorboard_export", '{"loss": [0.5, 0.25]}'), ("a_list", "[1, 2]")):
        (root / name).mkdir()
        (root / name / "summary.json").write_text(content)
    (root / "other_tool").mkdir()
    (root / "other_tool" / "episodes.csv").write_text("episode,reward\n1,3.0\n")
    return root


def test_report_skips_broken_folders_and_reports_the_rest(sweep, tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("report", ROOT / "benchmark" / "report.py")
    report = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(report)
    text = report.main(["--runs", str(sweep), "--out", str(tmp_path / "out"), "--window", "2", "--budget", "2000",
                        "--no-figures"])
    row = next(line for line in text.splitlines() if line.startswith("| SAC (`sac`)"))
    # push's run stopped at step 1,500 of the 2,000 it is scored at: marked short, and the average with it
    assert [c.strip() for c in row.strip("|").split("|")][1:] == ["75.0", "100.0 (short: 1.5k of 2k)",
                                                                  "87.5 (2/6 tasks) (short runs)", "1-2"]
    assert "- `push__sac__0__1700000000`: 3 episodes, last step 1500" in text
    assert "Skipped: 7 folders that could not be read as runs" in text
    assert "Skipped: 7 folders" in (tmp_path / "out" / "report.md").read_text()

    err = capsys.readouterr().err.strip().splitlines()
    warnings = [line for line in err if line.startswith("warning: skipped ")]
    reasons = {
        "door-open__sac__2__1700000000": "summary.json is not valid JSON (JSONDecodeError:",
        "door-open__sac__3__1700000000": "no episodes.csv beside its summary.json",
        "door-open__sac__4__1700000000": "episodes.csv row 5 is cut short or not numbers ('2000,4,1')",
        "door-open__sac__5__1700000000": "episodes.csv holds 2 episodes, summary.json says 4",
        "tensorboard_export": "summary.json is not a run summary (no args with task, exp_name and seed)",
        "a_list": "summary.json is not a run summary",
        "other_tool": "neither summary.json nor a run-folder name",
    }
    assert len(warnings) == len(reasons) == 7, err
    for folder, reason in reasons.items():
        assert any(line.startswith(f"warning: skipped {sweep / folder}: {reason}") for line in warnings), folder
    assert err[-1] == "skipped 7 of 10 folders: not readable runs (see the warnings above)"


@pytest.mark.slow  # a process of its own
def test_report_of_only_broken_folders_is_one_error(tmp_path):
    (tmp_path / "runs" / "x").mkdir(parents=True)
    (tmp_path / "runs" / "x" / "summary.json").write_text('{"args": ')
    proc = run_python(ROOT / "benchmark" / "report.py", "--runs", tmp_path / "runs", "--out", tmp_path / "out",
                      "--no-figures", timeout=120)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert lines[0].startswith(f"warning: skipped {tmp_path / 'runs' / 'x'}: summary.json is not valid JSON")
    assert lines[1:] == [f"error: no run folders (episodes.csv or summary.json) under {tmp_path / 'runs'} that can "
                         "be read (1 skipped)"]
