"""fudrl_utils on its own: argument checks, run folders, episode logs, the progress line, checkpoint state, positives
files' checks and VLM weights. Expected values are worked out by hand in the comments next to them."""
import csv
import hashlib
import json
import socket
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Optional

import numpy as np
import pytest
import torch

from conftest import rewrite_npz, write_positives
from fudrl_utils import checks, positives_file, records, resume, weights

# ---------------------------------------------------------------------------------------------------------------
# checks: fail / UsageError


def test_fail_is_one_error_line_and_exit_status_2(capsys):
    with pytest.raises(SystemExit) as exc:
        checks.fail("--foo must be positive")
    assert isinstance(exc.value, checks.UsageError)
    assert exc.value.code == 2 and str(exc.value) == "--foo must be positive"
    captured = capsys.readouterr()
    assert captured.err == "error: --foo must be positive\n" and captured.out == ""


# ---------------------------------------------------------------------------------------------------------------
# checks.check_ranges: every float finite, every named field inside its interval


@dataclass
class Numbers:
    lr: float = 0.1
    gamma: float = 0.99
    tau: float = 0.01  # no interval of its own: only finiteness is checked
    k: int = 5
    num_preload: Optional[int] = None
    name: str = "x"


RANGES = {"lr": "(0, inf)", "gamma": "[0, 1]", "k": "[1, 499]", "num_preload": "[1, inf)"}


@pytest.mark.parametrize(
    "changes",
    [{}, {"gamma": 0.0}, {"gamma": 1.0}, {"k": 1}, {"k": 499}, {"num_preload": 1}, {"lr": 1e-12}, {"tau": -3.0}],
    ids=lambda c: ",".join(f"{k}={v}" for k, v in c.items()) or "defaults",
)
def test_check_ranges_accepts(changes):
    checks.check_ranges(Numbers(**changes), RANGES)  # closed ends included, None (unset) not checked


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"lr": float("nan")}, "--lr must be a finite number, got nan"),
        ({"lr": float("inf")}, "--lr must be a finite number, got inf"),
        ({"gamma": float("-inf")}, "--gamma must be a finite number, got -inf"),
        ({"tau": float("nan")}, "--tau must be a finite number, got nan"),  # a float with no interval
        ({"lr": 0.0}, r"--lr must lie in \(0, inf\), got 0.0"),  # open end excluded
        ({"gamma": 1.0000001}, r"--gamma must lie in \[0, 1\], got 1.0000001"),
        ({"gamma": -0.5}, r"--gamma must lie in \[0, 1\], got -0.5"),
        ({"k": 0}, r"--k must lie in \[1, 499\], got 0"),
        ({"k": 500}, r"--k must lie in \[1, 499\], got 500"),
        ({"num_preload": 0}, r"--num-preload must lie in \[1, inf\), got 0"),  # the flag's name, with dashes
    ],
)
def test_check_ranges_refuses(changes, message, capsys):
    with pytest.raises(SystemExit, match=f"^{message}$") as exc:
        checks.check_ranges(Numbers(**changes), RANGES)
    assert exc.value.code == 2
    assert len(capsys.readouterr().err.splitlines()) == 1


@pytest.mark.parametrize(
    "value, interval, inside",
    [
        (0, "(0, 1]", False), (1, "(0, 1]", True), (0.5, "(0, 1]", True), (1.5, "(0, 1]", False),
        (0, "[0, 1)", True), (1, "[0, 1)", False), (-1, "[-1, 1]", True), (1e300, "[1, inf)", True),
        (-1e300, "(-inf, 0]", True), (2.5, "[ 2.5 , 2.5 ]", True),
    ],
)  # fmt: skip
def test_in_interval(value, interval, inside):
    assert checks.in_interval(value, interval) is inside


def test_bad_interval_is_a_programming_error():
    with pytest.raises(ValueError, match="bad interval"):
        checks.in_interval(1, "0..1")


# ---------------------------------------------------------------------------------------------------------------
# checks: names, tasks, files, folders


@pytest.mark.parametrize("name", ["", "a/b", "../x", "a\\b", ".", "..", "a\0b"])
def test_check_exp_name_refuses_path_like_names(name):
    with pytest.raises(SystemExit, match="must be a plain name"):
        checks.check_exp_name(name)


@pytest.mark.parametrize("name", ["sac_fudrl", "my.run-1", "..x", "lam=80"])
def test_check_exp_name_accepts_plain_names(name):
    checks.check_exp_name(name)


def test_resolve_task():
    """MetaWorld's own list of v3 tasks, short or -v3 names; an unknown one names the closest."""
    assert checks.resolve_task("door-open") == "door-open"
    assert checks.resolve_task("push-v3") == "push"
    assert checks.resolve_task("peg-insert-side-v3") == "peg-insert-side"  # outside the paper's six
    # difflib's closest three (ratios 0.89, 0.74, 0.67)
    closest = r"\(closest: door-open, door-close, door-lock\)"
    with pytest.raises(SystemExit, match=rf"^unknown task 'door-opne': not a MetaWorld v3 task {closest}$"):
        checks.resolve_task("door-opne")


def test_task_text():
    assert checks.task_text(None, "open a drawer", "drawer-open", "--goal-text") == "open a drawer"
    assert checks.task_text("shut it", "open a drawer", "drawer-open", "--goal-text") == "shut it"
    with pytest.raises(SystemExit, match=r"^task 'reach' has no default baseline text l_b .*--baseline-text"):
        checks.task_text(None, None, "reach", "--baseline-text")
    with pytest.raises(SystemExit, match=r"^--goal-text must not be empty$"):
        checks.task_text("", "open a drawer", "drawer-open", "--goal-text")


def test_make_run_dir_is_exclusive(tmp_path):
    parent = tmp_path / "runs" / "deeper"  # made on the way
    first = checks.make_run_dir(str(parent), "door-open__x__0__1700000000")
    second = checks.make_run_dir(str(parent), "door-open__x__0__1700000000")  # the same name: the same second
    third = checks.make_run_dir(str(parent), "door-open__x__0__1700000000")
    assert first.name == "door-open__x__0__1700000000"
    assert (second.name, third.name) == ("door-open__x__0__1700000000_1", "door-open__x__0__1700000000_2")
    assert all(p.is_dir() and not any(p.iterdir()) for p in (first, second, third))


def test_check_new_file(tmp_path):
    checks.check_new_file(None, "--save-positives", overwrite=False)  # not asked for: nothing to check
    path = tmp_path / "sub" / "pos.npz"
    checks.check_new_file(str(path), "--save-positives", overwrite=False)  # a new file in a folder still to make
    assert not path.parent.exists()  # checking writes nothing
    existing = tmp_path / "pos.npz"
    existing.write_bytes(b"keep me")
    with pytest.raises(SystemExit, match="--save-positives '.*pos.npz' exists; pass --overwrite to replace it"):
        checks.check_new_file(str(existing), "--save-positives", overwrite=False)
    checks.check_new_file(str(existing), "--save-positives", overwrite=True)
    assert existing.read_bytes() == b"keep me"
    with pytest.raises(SystemExit, match="is a folder, not a file"):
        checks.check_new_file(str(tmp_path), "--save-positives", overwrite=True)


def test_check_writable_dir_and_check_file(tmp_path):
    checks.check_writable_dir(str(tmp_path / "not" / "yet"), "--output-dir")
    afile = tmp_path / "f"
    afile.write_text("")
    with pytest.raises(SystemExit, match="--output-dir '.*f' is a file, not a folder"):
        checks.check_writable_dir(str(afile), "--output-dir")
    checks.check_file(None, "--vlm-checkpoint")
    checks.check_file(str(afile), "--vlm-checkpoint")
    with pytest.raises(SystemExit, match="--vlm-checkpoint: no such file '.*missing.pt'"):
        checks.check_file(str(tmp_path / "missing.pt"), "--vlm-checkpoint")


# ---------------------------------------------------------------------------------------------------------------
# records: EpisodeLog, write_trace, write_summary, hms, Progress

FIELDS = ["global_step", "episode", "success"]


def rows_of(path) -> list:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_episode_log_appends_and_flushes_each_row(tmp_path):
    log = records.EpisodeLog(tmp_path / "episodes.csv", FIELDS)
    log.write({"global_step": 500, "episode": 1, "success": 0})
    assert rows_of(tmp_path / "episodes.csv") == [{"global_step": "500", "episode": "1", "success": "0"}]  # before close
    log.write({"global_step": 1000, "episode": 2, "success": 1})
    assert (len(log), log.end_steps, log.successes) == (2, [500, 1000], [0, 1])
    log.close()


def test_episode_log_keep_rows_truncates_to_the_checkpoint(tmp_path):
    path = tmp_path / "episodes.csv"
    log = records.EpisodeLog(path, FIELDS)
    for e, success in enumerate([1, 0, 1, 0, 1]):
        log.write({"global_step": 500 * (e + 1), "episode": e + 1, "success": success})
    log.close()
    # the checkpoint was written after episode 3: episodes 4 and 5 are dropped, and the log goes on from 3
    log = records.EpisodeLog(path, FIELDS, keep_rows=3)
    assert (len(log), log.end_steps, log.successes) == (3, [500, 1000, 1500], [1, 0, 1])
    log.write({"global_step": 2000, "episode": 4, "success": 1})
    log.close()
    assert [(r["global_step"], r["success"]) for r in rows_of(path)] == [("500", "1"), ("1000", "0"), ("1500", "1"), ("2000", "1")]
    assert not path.with_name("episodes.csv.tmp").exists()
    with pytest.raises(ValueError, match="holds 4 episodes, the checkpoint 6"):
        records.EpisodeLog(path, FIELDS, keep_rows=6)
    assert len(rows_of(path)) == 4  # a refused resume leaves the file alone
    records.EpisodeLog(path, FIELDS, keep_rows=0).close()
    assert rows_of(path) == [] and path.read_text().strip() == "global_step,episode,success"
    records.EpisodeLog(path, FIELDS).close()  # a new run: a new file with the header alone
    assert path.read_text().strip() == "global_step,episode,success"


def test_write_trace(tmp_path):
    path = tmp_path / "traces" / "last_failure.csv"
    records.write_trace(path, {"r_P": np.array([0.1234567, -0.5]), "success": np.array([False, True])})
    assert path.read_text().splitlines() == ["step,r_P,success", "1,0.123457,0.0", "2,-0.5,1.0"]  # 6 decimals


def test_save_gif_keeps_every_frame_close_to_its_pixels(tmp_path):
    from PIL import Image

    # 30 frames of 48x64: a smooth two-channel ramp (the walls and table of a scene) with a 10x10 square of a colour
    # of its own (the gripper) moving 1 pixel a frame, each frame different from the one before
    y, x = np.mgrid[:48, :64]
    frames = []
    for t in range(30):
        f = np.stack([x * 4, y * 5, np.full_like(x, 90)], -1).astype(np.uint8)
        f[10:20, t:t + 10] = (250, 30, 200)
        frames.append(f)
    records.save_gif(frames, tmp_path / "videos" / "a.gif")  # the folder is made
    with Image.open(tmp_path / "videos" / "a.gif") as gif:
        assert gif.size == (64, 48) and gif.n_frames == 30
        for t in (0, 17, 29):
            gif.seek(t)
            got = np.asarray(gif.convert("RGB"), dtype=float)
            assert np.abs(got - frames[t]).mean() < 4  # of 255 levels: a 256-colour palette per frame
            square = np.array([250, 30, 200])
            assert np.abs(got[12:18, t + 2:t + 8] - square).max() <= 8  # the square, where it was
            assert np.abs(got[12:18, t + 11:t + 14] - square).max() > 60  # and not after it
            assert gif.info["duration"] == 40  # ms: 25 frames/s


def test_write_summary(tmp_path):
    @dataclass
    class Args:
        task: str = "door-open"
        total_timesteps: int = 1200
        ras_window: int = 2

    log = records.EpisodeLog(tmp_path / "episodes.csv", FIELDS)
    for e, success in enumerate([0, 1, 1]):
        log.write({"global_step": 500 * (e + 1), "episode": e + 1, "success": success})
    summary = records.write_summary(tmp_path, Args(), log, 12.5, 61.04, {"note": "x"})
    log.close()
    # budget 1200: closest end step 1000 (episode 2); RAS(2; w=2) = (0 + 1) / 2; first success: episode 2
    assert (summary["episodes"], summary["ras_at_budget"], summary["ttfs"]) == (3, 0.5, 2)
    assert (summary["sps"], summary["wall_time_s"], summary["note"]) == (12.5, 61.0, "x")
    # door-open's paper budget, 200,000 steps: past the run's end, its last episode: RAS(3; w=2) = (1 + 1) / 2
    assert (summary["paper_budget"], summary["ras_at_paper_budget"]) == (200_000, 1.0)
    assert summary["args"] == {"task": "door-open", "total_timesteps": 1200, "ras_window": 2}
    assert summary["versions"]["torch"] == torch.__version__ and "numpy" in summary["versions"]
    assert json.loads((tmp_path / "summary.json").read_text()) == summary


@pytest.mark.parametrize(
    "seconds, text",
    [(0, "0:00:00"), (59.9, "0:00:59"), (61, "0:01:01"), (3725, "1:02:05"), (360_000, "100:00:00"), (-5, "0:00:00")],
)
def test_hms(seconds, text):
    assert records.hms(seconds) == text


class Clock:
    def __init__(self, now: float):
        self.now = now

    def time(self) -> float:
        return self.now


def test_progress_rate_is_over_a_window_of_marks(monkeypatch):
    clock = Clock(100.0)
    monkeypatch.setattr(records, "time", clock)
    progress = records.Progress(total=1000, window=2)  # keeps the last 3 marks, the start included
    clock.now = 110.0
    assert progress.mark(100) == pytest.approx(10.0)  # (100 - 0) / (110 - 100)
    clock.now = 112.0
    assert progress.mark(300) == pytest.approx(25.0)  # (300 - 0) / 12
    clock.now = 113.0
    assert progress.mark(400) == pytest.approx(100.0)  # the start falls out: (400 - 100) / (113 - 110)
    assert progress.rate(400) == pytest.approx(400 / 13)  # since the start: 30.8
    # 40% done, elapsed 13 s, 600 steps to go at 100 steps/s: ETA 6 s
    assert progress.line(400, 100.0, success="0.500", stage=2) == (
        "step 400/1,000 (40.0%) | 100.0 steps/s | elapsed 0:00:13 | ETA 0:00:06 | success 0.500 | stage 2"
    )
    assert progress.line(400, 0.0).endswith("| ETA ?")  # no speed yet: no ETA


def test_progress_of_a_resumed_run(monkeypatch):
    clock = Clock(0.0)
    monkeypatch.setattr(records, "time", clock)
    progress = records.Progress(total=500_000, start_step=200_000, elapsed=3600.0)
    clock.now = 100.0
    assert progress.rate(210_000) == pytest.approx(100.0)  # this process's 10,000 steps in 100 s
    assert progress.elapsed() == pytest.approx(3700.0)  # the run's time before the resume counts
    # 290,000 steps to go at 100 steps/s: 2,900 s = 0:48:20; elapsed 3,700 s = 1:01:40
    assert progress.line(210_000, 100.0) == "step 210,000/500,000 (42.0%) | 100.0 steps/s | elapsed 1:01:40 | ETA 0:48:20"


def test_pick_device_without_cuda():
    assert records.pick_device(False) == torch.device("cpu")


# ---------------------------------------------------------------------------------------------------------------
# resume: capture / restore, resume_args


class Ring:
    """A buffer-like object as the scripts have them: tensors with one row per slot, a dict of them, plain values."""

    def __init__(self, size: int):
        self.size, self.ptr, self.full, self.name = size, 0, False, "ring"
        self.x = torch.zeros(size, 2)
        self.extra = {"a": torch.zeros(size), "b": torch.zeros(size, 3, dtype=torch.float16)}
        self.total = torch.tensor(0.0)  # not one row per slot: kept whole
        self.rows = []

    def __len__(self) -> int:
        return self.size if self.full else self.ptr

    def add(self, v: float) -> None:
        i = self.ptr
        self.x[i], self.extra["a"][i], self.extra["b"][i] = v, -v, 2 * v
        self.total += v
        self.rows.append(i)
        self.ptr = (i + 1) % self.size
        self.full = self.full or self.ptr == 0


def test_capture_restore_a_buffer_object():
    ring = Ring(5)
    for v in (1.0, 2.0, 3.0):
        ring.add(v)
    state = resume.capture({"ring": ring, "absent": None})
    assert set(state) == {"ring"}
    assert state["ring"]["x"].shape == (3, 2) and state["ring"]["extra"]["b"].shape == (3, 3)  # only the filled rows
    ring.add(4.0)  # after the capture: not in it
    assert state["ring"]["ptr"] == 3 and state["ring"]["rows"] == [0, 1, 2]

    fresh = Ring(5)
    resume.restore({"ring": fresh, "absent": None}, state)
    assert (fresh.ptr, fresh.full, fresh.name, fresh.rows, len(fresh)) == (3, False, "ring", [0, 1, 2], 3)
    assert fresh.x[:, 0].tolist() == [1.0, 2.0, 3.0, 0.0, 0.0]
    assert fresh.extra["a"].tolist() == [-1.0, -2.0, -3.0, 0.0, 0.0] and fresh.extra["b"].dtype == torch.float16
    assert fresh.extra["b"][:, 0].tolist() == [2.0, 4.0, 6.0, 0.0, 0.0]
    assert fresh.total.item() == 6.0
    fresh.add(4.0)  # and it goes on as the original did
    assert torch.equal(fresh.x, ring.x) and fresh.rows == ring.rows and fresh.total.item() == ring.total.item()


def test_a_checkpoint_without_a_part_or_an_attribute_is_one_line_and_restores_nothing(capsys):
    ring = Ring(5)
    ring.add(1.0)
    state = resume.capture({"ring": ring})
    del state["ring"]["total"]  # as a checkpoint of code whose Ring had no `total`
    fresh, other = Ring(5), Ring(5)
    with pytest.raises(SystemExit) as e:
        resume.restore({"other": other, "ring": fresh}, {**state, "other": state["ring"]})
    assert e.value.code == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("error: --resume: the checkpoint has no other.total, ring.total: ")
    assert other.ptr == 0 and fresh.ptr == 0  # nothing put back
    with pytest.raises(SystemExit):
        resume.restore({"ring": fresh, "agent": torch.nn.Linear(1, 1)}, resume.capture({"ring": ring}))
    assert "the checkpoint has no agent:" in capsys.readouterr().err


def test_capture_restore_a_module_and_its_optimizer(tmp_path):
    torch.manual_seed(0)
    x, y = torch.randn(8, 3), torch.randn(8, 2)

    def step(net, opt):
        opt.zero_grad()
        torch.nn.functional.mse_loss(net(x), y).backward()
        opt.step()

    net = torch.nn.Linear(3, 2)
    opt = torch.optim.Adam(net.parameters(), lr=0.1)
    step(net, opt)
    state = resume.capture({"net": net, "opt": opt})
    torch.save(state, tmp_path / "state.pt")  # what save_checkpoint does with it
    step(net, opt)  # the run goes on after the checkpoint

    net2 = torch.nn.Linear(3, 2)
    opt2 = torch.optim.Adam(net2.parameters(), lr=0.1)
    resume.restore({"net": net2, "opt": opt2}, torch.load(tmp_path / "state.pt", weights_only=True))
    step(net2, opt2)  # Adam's moments came back too: the same second step, to the bit
    assert torch.equal(net2.weight, net.weight) and torch.equal(net2.bias, net.bias)


def test_capture_restore_a_positive_ring_with_valid_anchors():
    import sac_fudrl as sd

    cpu = torch.device("cpu")
    positives, negatives = sd.ranking_buffers(SimpleNamespace(ranking_buffer_size=100), 3, cpu)
    ep = sd.EpisodeFrames(3, cpu, ("r_P", "r_D"))
    ep.reset(torch.zeros(3))
    for t in range(30):
        ep.add(t, torch.full((3,), t + 1.0), True, {"r_P": 0.0, "r_D": 0.0})
    sd.add_episode_to_ranking_buffers(ep, positives, negatives, SimpleNamespace(lag_gap=10, k=5))  # 30 positives, transitions 10-29 valid
    state = resume.capture({"positives": positives})
    fresh, _ = sd.ranking_buffers(SimpleNamespace(ranking_buffer_size=100), 3, cpu)
    resume.restore({"positives": fresh}, state)
    assert (len(fresh), fresh.num_valid()) == (30, 20)


@dataclass
class RunArgs:
    total_timesteps: int = 100
    lr: float = 0.1
    seed: int = 0
    resume: Optional[str] = None
    output_dir: str = "runs"


def test_resume_args(tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    resume.save_checkpoint(run_dir, "sac_x", RunArgs(total_timesteps=100, lr=0.5, seed=3), {"loop": {"global_step": 50}})
    merged, ckpt = resume.resume_args(RunArgs(resume=str(run_dir)), RunArgs(), "sac_x")
    assert merged == RunArgs(total_timesteps=100, lr=0.5, seed=3, resume=str(run_dir))  # defaults take the run's values
    assert ckpt["loop"] == {"global_step": 50} and ckpt["script"] == "sac_x"
    longer, _ = resume.resume_args(RunArgs(resume=str(run_dir), total_timesteps=300, lr=0.5), RunArgs(), "sac_x")
    assert (longer.total_timesteps, longer.lr) == (300, 0.5)  # the budget may change; the same value is no change
    with pytest.raises(SystemExit, match="--lr 0.2 differs from the run's 0.5; only the budget"):
        resume.resume_args(RunArgs(resume=str(run_dir), lr=0.2), RunArgs(), "sac_x")
    with pytest.raises(SystemExit, match="the checkpoint is of 'sac_x', not of 'sac_y'"):
        resume.resume_args(RunArgs(resume=str(run_dir)), RunArgs(), "sac_y")
    with pytest.raises(SystemExit, match="no checkpoint.pt there"):
        resume.resume_args(RunArgs(resume=str(tmp_path)), RunArgs(), "sac_x")


# ---------------------------------------------------------------------------------------------------------------
# positives_file: shapes, and the VLM weights' fingerprint


def load(path, num=None, vlm="random:tiny"):
    return positives_file.load(str(path), "door-open", 0, num, 500, vlm)


@pytest.fixture
def two_episodes(tmp_path):
    """conftest's file: 2 episodes of 500 steps (1,000 transitions), the second successful, 8-d embeddings."""
    return write_positives(tmp_path / "pos.npz", successes=(False, True), emb_dim=8)


@pytest.mark.parametrize(
    "key, shape, message",
    [
        ("obs", (1000, 38), r"obs has shape \(1000, 38\), expected \(1000, 39\)"),
        ("actions", (1000, 3), r"actions has shape \(1000, 3\), expected \(1000, 4\)"),
        ("next_obs", (999, 39), r"next_obs has shape \(999, 39\), expected \(1000, 39\)"),
        ("success", (999,), r"obs has shape \(1000, 39\), expected \(999, 39\)"),  # T is read off `success`
        ("emb", (1000, 7), r"emb has shape \(1000, 7\), expected \(1000, 8\)"),  # emb_dim 8 in the metadata
        ("reset_emb", (3, 8), r"reset_emb has shape \(3, 8\), expected \(2, 8\)"),  # one per episode
    ],
)
def test_load_refuses_arrays_of_the_wrong_shape(two_episodes, key, shape, message):
    dtype = {"success": bool, "emb": np.float16, "reset_emb": np.float16}.get(key, np.float32)
    rewrite_npz(two_episodes, **{key: np.zeros(shape, dtype)})
    with pytest.raises(SystemExit, match=message):
        load(two_episodes)


def test_load_refuses_bad_episode_ends(two_episodes):
    rewrite_npz(two_episodes, episode_ends=np.array([500.0, 1000.0]))
    with pytest.raises(SystemExit, match="episode_ends must be a non-empty 1-d integer array"):
        load(two_episodes)
    rewrite_npz(two_episodes, episode_ends=np.array([400, 1000]))  # episodes of 400 and 600 steps
    with pytest.raises(SystemExit, match="not 500 steps long"):
        load(two_episodes)
    rewrite_npz(two_episodes, episode_ends=np.array([500]))  # one episode: 500 of the 1,000 transitions
    with pytest.raises(SystemExit, match=r"reset_emb has shape \(2, 8\), expected \(1, 8\)"):
        load(two_episodes)  # a VLM run: the two reset frames disagree with one episode first
    with pytest.raises(SystemExit, match="episode_ends disagrees with its arrays"):
        load(two_episodes, vlm=None)  # the state part alone: the ends disagree with the 1,000 transitions


def test_a_vlm_run_needs_embeddings_but_the_baseline_does_not(two_episodes):
    with np.load(two_episodes) as f:
        data = {k: f[k] for k in f.files if k not in ("emb", "reset_emb")}
    with open(two_episodes, "wb") as f:
        np.savez(f, **data)
    with pytest.raises(SystemExit, match="holds no embeddings"):
        load(two_episodes)
    assert len(load(two_episodes, vlm=None)["episodes"]) == 1


def test_check_vlm(capsys):
    meta = {"emb_dim": 64, "vlm_fingerprint": "0123456789abcdef"}
    positives_file.check_vlm(meta, 64, "0123456789abcdef", "random:tiny")
    assert capsys.readouterr().out == ""
    with pytest.raises(SystemExit, match=r"file made with other weights under --vlm random:tiny \(fingerprint "
                                         r"0123456789abcdef, this run's fedcba9876543210\)"):  # fmt: skip
        positives_file.check_vlm(meta, 64, "fedcba9876543210", "random:tiny")
    with pytest.raises(SystemExit, match="embeddings of dim 64, --vlm liv gives 1024"):
        positives_file.check_vlm(meta, 1024, "0123456789abcdef", "liv")
    positives_file.check_vlm({"emb_dim": 64}, 64, "fedcba9876543210", "random:tiny")  # an older file: no fingerprint
    assert capsys.readouterr().out.startswith("warning: the positives file records no VLM weights fingerprint")


# ---------------------------------------------------------------------------------------------------------------
# weights


def test_fingerprint_follows_every_weight():
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.ReLU(), torch.nn.Linear(4, 2))
    first = weights.fingerprint(model)
    # the first 16 hex digits of SHA-256 over each (name, float32 bytes) in name order, worked out here by hand
    h = hashlib.sha256()
    for name in ("0.bias", "0.weight", "2.bias", "2.weight"):
        h.update(name.encode())
        h.update(model.state_dict()[name].numpy().astype(np.float32).tobytes())
    assert first == h.hexdigest()[:16]
    twin = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.ReLU(), torch.nn.Linear(4, 2))
    twin.load_state_dict(model.state_dict())
    assert weights.fingerprint(twin) == first  # the weights, not the object
    with torch.no_grad():
        twin[2].bias[1] += 1e-3  # one number of 26
    assert weights.fingerprint(twin) != first
    assert weights.fingerprint(model.double()) == first  # float32 values kept in float64: the same weights


def test_random_vlm_fingerprint_follows_the_seed():
    prints = [weights.fingerprint(weights.load_clip("random:tiny", None, seed)[0]) for seed in (0, 0, 1)]
    assert prints[0] == prints[1] != prints[2]


@pytest.fixture
def no_network(monkeypatch):
    """Any connection attempt fails the test: open_clip's name lists are local."""

    def refuse(*args, **kwargs):
        raise AssertionError("the network was used")

    monkeypatch.setattr(socket, "create_connection", refuse)
    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")


@pytest.mark.parametrize(
    "name, checkpoint",
    [("liv", None), ("liv", "model.pt"), ("random:tiny", None), ("random:RN50", None), ("openclip:RN50:openai", None),
     ("openclip:RN50", "state_dict.pt"), ("openclip:RN50:yfcc15m", "state_dict.pt")],
)  # fmt: skip
def test_check_vlm_name_accepts(name, checkpoint, no_network):
    weights.check_vlm_name(name, checkpoint)


@pytest.mark.parametrize(
    "name, checkpoint, message",
    [
        ("foo", None, "unknown --vlm 'foo'; use liv, openclip:MODEL:PRETRAINED, random:tiny or random:RN50"),
        ("random:huge", None, "unknown --vlm 'random:huge'"),
        ("openclip:", None, "unknown --vlm 'openclip:'"),
        ("random:tiny", "x.pt", "--vlm random:\\* builds random weights and takes no --vlm-checkpoint"),
        ("openclip:NoSuchModel:x", None, "--vlm 'openclip:NoSuchModel:x': open_clip has no model 'NoSuchModel'"),
        ("openclip:RN50", None, r"names no pretrained weights: use openclip:RN50:TAG \(tags: openai, yfcc15m, cc12m\) or "
                                "pass --vlm-checkpoint"),
        ("openclip:RN50:nosuchtag", None, r"open_clip has no pretrained weights 'nosuchtag' for RN50 \(tags: openai, "
                                          r"yfcc15m, cc12m\)"),
    ],
)  # fmt: skip
def test_check_vlm_name_refuses(name, checkpoint, message, no_network, capsys):
    with pytest.raises(SystemExit, match=message) as exc:
        weights.check_vlm_name(name, checkpoint)
    assert exc.value.code == 2
    assert len(capsys.readouterr().err.splitlines()) == 1


def test_clip_state_dict_unwraps_liv_and_openai_layouts():
    t = [torch.full((2,), float(i)) for i in range(4)]
    liv = {"liv": {"module.model.visual.conv1.weight": t[0], "module.model.logit_scale": t[1], "module.other": t[2]}}
    assert weights.clip_state_dict(liv) == {"visual.conv1.weight": t[0], "logit_scale": t[1]}  # LIV's own key dropped
    jit = {"visual.conv1.weight": t[0], "input_resolution": t[3], "context_length": t[3], "vocab_size": t[3]}
    assert weights.clip_state_dict(jit) == {"visual.conv1.weight": t[0]}  # OpenAI's metadata entries dropped
    assert weights.clip_state_dict({"state_dict": {"logit_scale": t[1]}}) == {"logit_scale": t[1]}


@pytest.mark.parametrize(
    "checkpoint, message",
    [
        ({"liv": [1, 2]}, r"--vlm-checkpoint: 'model.pt' holds no state dict \(found list\)"),
        ({"liv": {}}, r"--vlm-checkpoint: 'model.pt' holds no state dict \(found dict\)"),
        ({"liv": {"a": 1}}, "--vlm-checkpoint: 'model.pt' is not a state dict of tensors"),
    ],
)
def test_clip_state_dict_refuses_what_is_not_one(checkpoint, message, capsys):
    with pytest.raises(SystemExit, match=message):
        weights.clip_state_dict(checkpoint, "model.pt")
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("error: --vlm-checkpoint: ")


def test_wrong_shape_state_dict_is_one_error_line(tmp_path, capsys):
    sd = weights.tiny_clip().state_dict()
    good = tmp_path / "good.pt"
    torch.save(sd, good)
    loaded = weights.load_clip_weights(str(good), weights.clip_from_openai_state_dict)  # the layout loads
    assert loaded.state_dict().keys() == sd.keys() and all(torch.equal(loaded.state_dict()[k], v) for k, v in sd.items())
    sd["visual.attnpool.c_proj.bias"] = torch.zeros(63)  # 64 in the model
    bad = tmp_path / "bad.pt"
    torch.save(sd, bad)
    with pytest.raises(SystemExit, match="does not hold the CLIP weights this --vlm needs") as exc:
        weights.load_clip_weights(str(bad), weights.clip_from_openai_state_dict)
    assert exc.value.code == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("error: --vlm-checkpoint: ") and "RuntimeError" in err[0]


def test_hub_reachable_offline_is_false_without_trying(no_network):
    assert weights.hub_reachable() is False  # HF_HUB_OFFLINE=1: no connection attempt at all
