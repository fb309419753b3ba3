"""End to end: the image pipeline on a real render, and smoke runs of sac_furl.py, sac_fudrl.py and the ablations
with `--vlm random:tiny` (random weights: the rewards mean nothing, the plumbing is what is tested).

Each run crosses learning_starts, so head and SAC updates run: 550 steps with updates from step 450 on, the first
episode ending at step 500 while training. The runs are subprocesses (one MuJoCo renderer per process), started
together two at a time when the module's first smoke test asks for one, each configuration once. Every script
getting through its run is also the test of its start-up order: once a MuJoCo EGL context exists, importing triton
(open_clip -> torchvision -> torch._dynamo, or torch's optimizers on their first step) crashes the process on this
machine's Mesa, so a script that made its renderer before the VLM and the optimizers would not finish.

The configurations: FuRL and FuD-RL from scratch (Stage 1 with relay; FuRL's with --save-positives and
--stop-after-successes that the budget cannot reach, so Stage 1 comes short), FuD-RL from scratch twice on the CPU
(the same seed gives the same run), and every script preloading a positives file without --num-preload (Stage 2
from the start, every successful episode of the file). The range checks of the flags are in test_bad_input.py.
"""
import csv
import json
import os
import re
import types
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import only_run_dir, read_episodes, read_scalars, run_python, run_script, write_positives

STEPS, LEARNING_STARTS, LOG_EVERY = 550, 450, 50
SMOKE_ARGS = (
    "--vlm", "random:tiny", "--render-quality", "fast", "--batch-size", 32, "--log-every", LOG_EVERY,
    "--total-timesteps", STEPS, "--learning-starts", LEARNING_STARTS,
)  # fmt: skip
LOGGED_STEPS = [500, 550]  # updates run at global_step 450..549, logged where global_step + 1 is a multiple of 50
STAGE1_ASKED = 2  # --stop-after-successes of the FuRL scratch run: a random policy in 550 steps saves none

SCRIPTS = {
    "furl": "sac_furl.py",
    "fudrl": "sac_fudrl.py",
    "dir_only": "ablations/sac_fudrl_dir_only.py",
    "no_positional": "ablations/sac_fudrl_no_positional.py",
    "generic_baseline": "ablations/sac_fudrl_generic_baseline.py",
}
# configuration name -> (script, preload the positives file?, extra flags; "{root}" is the module's folder)
CONFIGS = {
    "furl_scratch": ("sac_furl.py", False, ("--save-positives", "{root}/stage1.npz", "--stop-after-successes", STAGE1_ASKED)),
    "fudrl_scratch": ("sac_fudrl.py", False, ("--no-cuda",)),
    "fudrl_scratch_again": ("sac_fudrl.py", False, ("--no-cuda",)),
    **{f"{name}_preload": (script, True, ()) for name, script in SCRIPTS.items()},
}
SCRATCH = ["furl_scratch", "fudrl_scratch"]
PRELOAD = [f"{name}_preload" for name in SCRIPTS]

# The positives file: 6 successful episodes of 500 steps, successful from step 60 to the end, so every frame is a
# positive (3,000 positive frames, above the 2,500 at which relay exploration is off), and one failed episode that
# --num-preload's default (every successful episode of the file) leaves out.
PRELOAD_EPISODES, PRELOAD_FIRST_SUCCESS = 6, 60


def write_smoke_positives(path: Path) -> Path:
    """A positives file in the documented layout, written without the scripts' own writer (conftest)."""
    image = {"camera": "corner2", "render_size": 256, "crop": [32, 224], "flip": "vertical", "render_quality": "fast"}
    return write_positives(path, successes=(True,) * PRELOAD_EPISODES + (False,), emb_dim=64,
                           meta_update={"image": image}, success_steps=(PRELOAD_FIRST_SUCCESS, 500))  # fmt: skip


@dataclass
class Run:
    stdout: str
    stderr: str
    run_dir: Path

    @property
    def rows(self) -> list:
        return read_episodes(self.run_dir)[1]

    @property
    def header(self) -> list:
        return read_episodes(self.run_dir)[0]

    @property
    def summary(self) -> dict:
        return json.loads((self.run_dir / "summary.json").read_text())

    def tags(self) -> list:
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

        acc = EventAccumulator(str(self.run_dir))
        acc.Reload()
        return acc.Tags()["scalars"]


class SmokeRuns:
    """Starts the configurations the collected tests of this module use, two processes at a time."""

    def __init__(self, root: Path, names: list):
        self.root = root
        self.positives = write_smoke_positives(root / "positives.npz")
        self.pool = ThreadPoolExecutor(max_workers=2)
        self.futures = {name: self.pool.submit(self.run, name) for name in names}

    def run(self, name: str) -> Run:
        script, preload, extra = CONFIGS[name]
        out = self.root / name
        extra = tuple(str(a).format(root=self.root) for a in extra)
        if preload:  # no --num-preload: every successful episode of the file
            extra += ("--preload-positives", self.positives)
        proc = run_script(script, *SMOKE_ARGS, *extra, "--output-dir", out, timeout=400)
        return Run(proc.stdout, proc.stderr, only_run_dir(out))

    def get(self, name: str) -> Run:
        if name not in self.futures:  # a test outside the collected set asked for it
            self.futures[name] = self.pool.submit(self.run, name)
        return self.futures[name].result()


@pytest.fixture(scope="module")
def smoke(request, tmp_path_factory):
    names = []  # the configurations of this module's collected tests, in test order
    for item in request.session.items:
        params = getattr(getattr(item, "callspec", None), "params", {})
        wanted = [params.get("config")] + list(getattr(item.function, "configs", ()))
        if getattr(item, "module", None) is request.module:
            names += [c for c in wanted if c in CONFIGS and c not in names]
    runs = SmokeRuns(tmp_path_factory.mktemp("smoke"), names)
    yield runs
    runs.pool.shutdown(wait=True)


def uses(*configs):
    """Marks a test that reads these configurations without a `config` parameter, so that they start with the rest."""

    def mark(test):
        test.configs = configs
        return test

    return mark


def read_trace(path: Path) -> tuple:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], rows[1:]


def shaped_return_from_means(config: str, row: dict, args: dict) -> float:
    """The shaped return of a failed 500-step episode, worked out from its logged reward means: 500 steps of
    r_task = -1 plus rho times 500 times the mean VLM reward of the script."""
    r_P = float(row["r_P_mean"])
    if config == "furl_preload":
        vlm = r_P  # FuRL: r = r_task + rho * r_P
    elif config == "no_positional_preload":
        vlm = args["lam"] * float(row["r_D_mean"])  # r = r_task + rho * lam * r_D
    else:
        vlm = r_P + args["lam"] * float(row["r_D_mean"])  # r = r_task + rho * (r_P + lam * r_D)
    return -500 + args["rho"] * 500 * vlm


# ---------------------------------------------------------------------------------------------------------------
# The image pipeline on a real render (its own process: one renderer per process)

PIPELINE = """
import sys
import numpy as np
import torch
import sac_furl as sf


class Recorder:
    def __init__(self, env):
        self.env, self.successes = env, []

    def reset(self):
        return self.env.reset()

    def step(self, action):
        out = self.env.step(action)
        self.successes.append(out[4]["success"])
        return out

    @property
    def unwrapped(self):
        return self.env.unwrapped


# The VLM first, as main does: importing open_clip after a MuJoCo EGL context exists crashes this machine's process.
vlm = sf.load_vlm("random:tiny", None, 0, torch.device("cpu"))
env = Recorder(sf.make_env("door-open", 0))
render = sf.FrameRenderer(env.env, "fast")
env.reset()
render.after_reset()
first = render()
goal = sf.goal_frame(env, render, "door-open")
again = render()
emb = vlm.encode_images(np.stack([first, goal, again])).numpy()
np.savez(sys.argv[1], first=first, goal=goal, again=again, emb=emb, successes=np.array(env.successes))
"""


def test_image_pipeline_goal_frame_and_embeddings(tmp_path):
    out = tmp_path / "pipeline.npz"
    proc = run_python("-c", PIPELINE, out, timeout=180)
    assert proc.returncode == 0, proc.stderr
    data = np.load(out)
    first, goal, again, emb, successes = (data[k] for k in ("first", "goal", "again", "emb", "successes"))
    assert first.shape == (192, 192, 3) and first.dtype == np.uint8
    assert goal.shape == (192, 192, 3) and goal.dtype == np.uint8
    # o_g is the frame at the expert's first successful step, well inside the 500-step limit
    assert successes[-1] == 1 and not successes[:-1].any() and len(successes) < 300
    assert np.array_equal(goal, again)  # the frame of the state where the expert stopped
    assert np.abs(goal.astype(int) - first.astype(int)).mean() > 1  # the door moved: not the reset frame
    assert emb.shape == (3, 64) and emb.dtype == np.float32 and np.isfinite(emb).all()
    np.testing.assert_allclose(emb[1], emb[2], rtol=0, atol=1e-6)  # same frame, same embedding
    assert not np.array_equal(emb[0], emb[1])  # random weights: different frames, barely different embeddings



# ---------------------------------------------------------------------------------------------------------------
# Every script gets through its run (which is also the test of its start-up order: see the module docstring)


@pytest.mark.parametrize("config", list(CONFIGS))
def test_every_configuration_runs_to_the_end_cleanly(smoke, config):
    run = smoke.get(config)
    for text in (run.stdout, run.stderr):
        assert "Traceback" not in text and "Exception ignored" not in text, text[-3000:]
    assert re.search(r"^done: ", run.stdout, re.M)
    assert (run.run_dir / "agent.pt").is_file() and not (run.run_dir / "checkpoint.pt").exists()
    assert [s for s, _ in read_scalars(run.run_dir, "losses/qf_loss")] == LOGGED_STEPS  # optimizer steps ran


# ---------------------------------------------------------------------------------------------------------------
# Runs from scratch: Stage 1 with relay exploration


@pytest.mark.parametrize("config", SCRATCH)
def test_scratch_run_is_stage1_with_relay(smoke, config):
    run = smoke.get(config)
    assert "stage 1, relay on" in run.stdout
    assert "RANDOM WEIGHTS" in run.stdout
    assert re.fullmatch(rf"door-open__{Path(CONFIGS[config][0]).stem}__0__\d+", run.run_dir.name)
    (row,) = run.rows  # one finished episode in 550 steps
    assert row["global_step"] == "500" and row["episode"] == "1"
    assert row["success"] == "0", "a random policy opened the door: the checks below assume a failed episode"
    assert (row["stage"], row["relay"]) == ("1", "1")
    summary = run.summary
    assert summary["vlm_dim"] == 64 and summary["ttfs"] is None and summary["ras_at_budget"] == 0.0
    assert (summary["positive_frames"], summary["negative_frames"]) == (0, 500)  # the failed episode: all negatives
    assert summary["args"]["total_timesteps"] == STEPS and summary["args"]["vlm"] == "random:tiny"


@pytest.mark.parametrize("config", SCRATCH)
def test_scratch_run_logs_stage1_head_losses(smoke, config):
    run = smoke.get(config)
    tags = run.tags()
    assert [s for s, _ in read_scalars(run.run_dir, "losses/head_positional_stage1")] == LOGGED_STEPS
    assert "losses/head_positional_stage2" not in tags
    if config == "fudrl_scratch":
        assert [s for s, _ in read_scalars(run.run_dir, "losses/head_directional_stage1")] == LOGGED_STEPS
        assert "losses/head_directional_stage2" not in tags
    else:
        assert not any("directional" in t for t in tags)
    for tag in ("losses/qf_loss", "losses/actor_loss", "losses/alpha", "charts/episodic_success", "charts/ras", "charts/SPS"):
        assert tag in tags, tag
    assert all(np.isfinite(v) for _, v in read_scalars(run.run_dir, "losses/qf_loss"))


@uses("fudrl_scratch", "fudrl_scratch_again")
def test_same_seed_gives_the_same_run_on_the_cpu(smoke):
    first, again = smoke.get("fudrl_scratch"), smoke.get("fudrl_scratch_again")
    assert first.run_dir != again.run_dir
    drop = lambda rows: [{k: v for k, v in r.items() if k != "wall_time"} for r in rows]  # noqa: E731
    assert drop(first.rows) == drop(again.rows)
    for tag in ("losses/qf_loss", "losses/head_positional_stage1", "losses/head_directional_stage1"):
        assert read_scalars(first.run_dir, tag) == read_scalars(again.run_dir, tag), tag
    assert (first.run_dir / "traces" / "last_failure.csv").read_text() == (again.run_dir / "traces" / "last_failure.csv").read_text()


@uses("furl_scratch")
def test_stage1_that_comes_short_says_so(smoke):
    """--save-positives with --stop-after-successes the budget does not reach: a warning line, and the count in the
    summary (a Stage-2 run preloading fewer episodes than asked for would otherwise go unnoticed)."""
    run = smoke.get("furl_scratch")
    lines = [line for line in run.stdout.splitlines() if line.startswith("warning: Stage 1 came short")]
    assert len(lines) == 1 and f"0 of the {STAGE1_ASKED} successful episodes" in lines[0], run.stdout[-2000:]
    assert "stopping:" not in run.stdout  # the budget ended the run, not --stop-after-successes
    summary = run.summary
    assert (summary["positives_saved"], summary["positives_asked"]) == (0, STAGE1_ASKED)


# ---------------------------------------------------------------------------------------------------------------
# The console: the start block, progress lines, the end line


PROGRESS = re.compile(
    r"^step (?P<step>[\d,]+)/550 \((?P<pct>\d+\.\d)%\) \| (?P<sps>\d+\.\d) steps/s \| elapsed \d+:\d\d:\d\d \| "
    r"ETA \d+:\d\d:\d\d \| success \d\.\d{3} \| stage [12]$"
)


@uses("fudrl_scratch", "furl_scratch")
def test_start_block_progress_lines_and_end_line(smoke):
    run = smoke.get("fudrl_scratch")  # --no-cuda
    lines = run.stdout.splitlines()
    assert f"run folder    {run.run_dir}" in lines
    (device,) = [line for line in lines if line.startswith("device ")]
    assert "CPU" in device and "(CUDA)" not in device
    assert not any("CUDA is not available" in line for line in lines)  # CUDA not asked for: no loud line
    assert any(re.fullmatch(r"torch threads 1 on \d+ cores; load average \d+\.\d\d", line) for line in lines)
    assert any(line.startswith("VLM           random:tiny (64-d, image tower in ") for line in lines)

    progress = [PROGRESS.match(line) for line in lines if line.startswith("step ")]
    assert all(progress), [line for line in lines if line.startswith("step ")]
    assert [int(m["step"].replace(",", "")) for m in progress] == list(range(LOG_EVERY, STEPS + 1, LOG_EVERY))
    assert [m["pct"] for m in progress][-1] == "100.0" and all(float(m["sps"]) > 0 for m in progress)

    done = [line for line in lines if line.startswith("done: ")]
    assert len(done) == 1 and re.fullmatch(
        rf"done: {re.escape(str(run.run_dir))} ras_at_budget=0\.0 ttfs=None sps=\d+\.\d wall_time=\d+:\d\d:\d\d", done[0]
    ), done
    summary = run.summary
    assert summary["wall_time_s"] > 0 and summary["device"] == "cpu" and summary["device_name"].startswith("CPU")

    asked = smoke.get("furl_scratch")  # CUDA asked for (the default)
    if not torch.cuda.is_available():
        assert "CUDA is not available: THIS RUN IS ON THE CPU" in asked.stdout
        assert asked.summary["device"] == "cpu"
    else:
        assert "(CUDA)" in asked.stdout and asked.summary["device"] == "cuda"


def test_start_block_warns_when_the_load_exceeds_the_cores(monkeypatch, capsys, tmp_path):
    from fudrl_utils import records

    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    monkeypatch.setattr(os, "getloadavg", lambda: (9.0, 9.0, 9.0))
    info = records.start_block(tmp_path, torch.device("cpu"), cuda_asked=True)
    out = capsys.readouterr().out
    assert "WARNING: the load average (9.0) exceeds the 2 cores" in out
    assert "CUDA is not available: THIS RUN IS ON THE CPU" in out
    assert info["device"] == "cpu" and info["device_name"].startswith("CPU") and info["load_avg_1min"] == 9.0

    monkeypatch.setattr(os, "getloadavg", lambda: (1.0, 1.0, 1.0))
    records.start_block(tmp_path, torch.device("cpu"), cuda_asked=False)
    out = capsys.readouterr().out
    assert "WARNING" not in out and "CUDA is not available" not in out


def test_progress_speed_is_over_a_recent_window(monkeypatch):
    """The random phase runs far faster than training: the speed and the ETA come from the last marks only."""
    from fudrl_utils import records

    clock = [100.0]
    monkeypatch.setattr(records, "time", types.SimpleNamespace(time=lambda: clock[0]))
    progress = records.Progress(total=10_000, window=2)
    for step in (1000, 2000, 3000):  # 1,000 steps/s
        clock[0] += 1
        progress.mark(step)
    for step in (3010, 3020):  # then 10 steps/s
        clock[0] += 1
        sps = progress.mark(step)
    assert sps == pytest.approx(10.0)  # the window of the last 2 marks, not 3,020 steps over 5 s
    assert progress.rate(3020) == pytest.approx(3020 / 5)
    line = progress.line(3020, sps, success="0.000", stage=1)
    assert line == "step 3,020/10,000 (30.2%) | 10.0 steps/s | elapsed 0:00:05 | ETA 0:11:38 | success 0.000 | stage 1"

    resumed = records.Progress(total=10_000, start_step=3020, elapsed=3600.0)  # a resumed run: elapsed goes on
    clock[0] += 10
    assert resumed.rate(3120) == pytest.approx(10.0) and resumed.line(3120, 10.0).split(" | ")[2] == "elapsed 1:00:10"


# ---------------------------------------------------------------------------------------------------------------
# The agent a run leaves


@uses("fudrl_scratch")
def test_agent_of_a_run_evaluates(smoke):
    run = smoke.get("fudrl_scratch")
    proc = run_python("tools/evaluate.py", run.run_dir, "--episodes", 1, "--device", "cpu", timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert re.search(r"^success_rate=\d\.\d{3} \(\d/1\)", proc.stdout, re.M), proc.stdout
    result = json.loads((run.run_dir / "eval.json").read_text())
    assert 0.0 <= result["success_rate"] <= 1.0


# ---------------------------------------------------------------------------------------------------------------
# Runs that preload positives: Stage 2 from the start, relay off


@pytest.mark.parametrize("config", PRELOAD)
def test_preload_run_starts_in_stage2_with_relay_off(smoke, config):
    run = smoke.get(config)
    assert re.fullmatch(rf"door-open__{Path(CONFIGS[config][0]).stem}__0__\d+", run.run_dir.name)
    # no --num-preload: every successful episode of the file (6 of its 7), with a line that says how many
    (line,) = [line for line in run.stdout.splitlines() if line.startswith("preloaded ")]
    assert line.startswith(f"preloaded {PRELOAD_EPISODES} successful episodes of {smoke.positives}"), line
    assert "(3000 transitions, 3000 positive frames" in line
    assert "stage 2, relay off" in run.stdout
    (row,) = run.rows
    assert row["success"] == "0", "a random policy opened the door: the checks below assume a failed episode"
    assert (row["stage"], row["relay"]) == ("2", "0")
    summary = run.summary
    assert (summary["positive_frames"], summary["negative_frames"]) == (3000, 500)
    assert summary["args"]["num_preload"] is None


@pytest.mark.parametrize("config", PRELOAD)
def test_preload_run_logs_stage2_head_losses(smoke, config):
    run = smoke.get(config)
    tags = run.tags()
    assert [s for s, _ in read_scalars(run.run_dir, "losses/head_positional_stage2")] == LOGGED_STEPS
    assert "losses/head_positional_stage1" not in tags
    if config == "furl_preload":
        assert not any("directional" in t for t in tags)
    else:
        assert [s for s, _ in read_scalars(run.run_dir, "losses/head_directional_stage2")] == LOGGED_STEPS
        assert "losses/head_directional_stage1" not in tags
        for tag in ("rewards/r_D_mean", "rewards/r_D_high_count", "rewards/r_D_high_frac", "rewards/r_D_batch_mean"):
            assert tag in tags, tag


@pytest.mark.parametrize("config", PRELOAD + ["fudrl_scratch"])
def test_episode_row_and_trace_of_the_failed_episode(smoke, config):
    run = smoke.get(config)
    (row,) = run.rows
    directional = config != "furl_preload"
    columns, trace = read_trace(run.run_dir / "traces" / "last_failure.csv")
    if directional:
        assert {"r_D_mean", "r_D_high_count", "r_D_high_frac"} <= set(run.header)
        assert columns == ["step", "r_P", "r_D", "success"]
        r_D = np.array([float(r[2]) for r in trace])
        # the directional diagnostic: steps with r_D above 0.5, and their share of the 500 steps
        assert int(row["r_D_high_count"]) == int((r_D > 0.5).sum())
        assert float(row["r_D_high_frac"]) == pytest.approx(int(row["r_D_high_count"]) / 500, abs=1e-4)
        assert float(row["r_D_mean"]) == pytest.approx(r_D.mean(), abs=1e-5)
    else:
        assert "r_D_mean" not in run.header
        assert columns == ["step", "r_P", "success"]
    assert [int(r[0]) for r in trace] == list(range(1, 501))
    assert all(r[-1] in ("0", "0.0") for r in trace)
    r_P = np.array([float(r[1]) for r in trace])
    assert np.all(np.abs(r_P) <= 1 + 1e-6) and float(row["r_P_mean"]) == pytest.approx(r_P.mean(), abs=1e-5)


@pytest.mark.parametrize("config", PRELOAD)
def test_episodic_return_is_the_shaped_reward_of_the_script(smoke, config):
    """r = r_task + rho * (r_P + lam * r_D) summed over the episode; no_positional drops r_P, FuRL has no r_D."""
    run = smoke.get(config)
    (row,) = run.rows
    args = run.summary["args"]
    # r_D_mean is logged to 6 decimals: off by 5e-7 at most, times 500 * rho * lam (2,000 for lam = 80) = 1e-3
    assert float(row["episodic_return"]) == pytest.approx(shaped_return_from_means(config, row, args), abs=2e-3)
