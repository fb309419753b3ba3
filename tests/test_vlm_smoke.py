"""End to end: the image pipeline on a real render, and smoke runs of sac_furl.py, sac_fudrl.py and the ablations
with `--vlm random:tiny` (random weights: the rewards mean nothing, the plumbing is what is tested).

Each run crosses learning_starts, so head and SAC updates run: 550 steps with updates from step 450 on, the first
episode ending at step 500 while training. The runs are subprocesses (one MuJoCo renderer per process), started
together two at a time when the module's first smoke test asks for one, each configuration once.
"""
import csv
import inspect
import json
import re
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from conftest import (
    load_script, only_run_dir, read_episodes, read_scalars, run_python, run_script, write_positives,
)

STEPS, LEARNING_STARTS, LOG_EVERY = 550, 450, 50
SMOKE_ARGS = (
    "--vlm", "random:tiny", "--render-quality", "fast", "--batch-size", 32, "--log-every", LOG_EVERY,
    "--total-timesteps", STEPS, "--learning-starts", LEARNING_STARTS,
)  # fmt: skip
LOGGED_STEPS = [500, 550]  # updates run at global_step 450..549, logged where global_step + 1 is a multiple of 50

SCRIPTS = {
    "furl": "sac_furl.py",
    "fudrl": "sac_fudrl.py",
    "dir_only": "ablations/sac_fudrl_dir_only.py",
    "no_positional": "ablations/sac_fudrl_no_positional.py",
    "generic_baseline": "ablations/sac_fudrl_generic_baseline.py",
}
# configuration name -> (script, preload the positives file?)
CONFIGS = {
    "furl_scratch": ("sac_furl.py", False),
    "fudrl_scratch": ("sac_fudrl.py", False),
    **{f"{name}_preload": (script, True) for name, script in SCRIPTS.items()},
}
SCRATCH = ["furl_scratch", "fudrl_scratch"]
PRELOAD = [f"{name}_preload" for name in SCRIPTS]

# The positives file: 6 episodes of 500 steps, successful from step 60 to the end, so every frame is a positive:
# 3,000 positive frames, above the 2,500 at which relay exploration is off.
PRELOAD_EPISODES, PRELOAD_FIRST_SUCCESS = 6, 60


def write_smoke_positives(path: Path) -> Path:
    """A positives file in the documented layout, written without the scripts' own writer (conftest)."""
    image = {"camera": "corner2", "render_size": 256, "crop": [32, 224], "flip": "vertical", "render_quality": "fast"}
    return write_positives(path, successes=(True,) * PRELOAD_EPISODES, emb_dim=64, meta_update={"image": image},
                           success_steps=(PRELOAD_FIRST_SUCCESS, 500))  # fmt: skip



@dataclass
class Run:
    stdout: str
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
        script, preload = CONFIGS[name]
        out = self.root / name
        extra = ("--preload-positives", self.positives, "--num-preload", PRELOAD_EPISODES) if preload else ()
        proc = run_script(script, *SMOKE_ARGS, *extra, "--output-dir", out, timeout=400)
        return Run(proc.stdout, only_run_dir(out))

    def get(self, name: str) -> Run:
        if name not in self.futures:  # a test outside the collected set asked for it
            self.futures[name] = self.pool.submit(self.run, name)
        return self.futures[name].result()


@pytest.fixture(scope="module")
def smoke(request, tmp_path_factory):
    names = []  # the configurations of this module's collected tests, in test order
    for item in request.session.items:
        params = getattr(getattr(item, "callspec", None), "params", {})
        config = params.get("config")
        if getattr(item, "module", None) is request.module and config in CONFIGS and config not in names:
            names.append(config)
    runs = SmokeRuns(tmp_path_factory.mktemp("smoke"), names)
    yield runs
    runs.pool.shutdown(wait=True)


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


@pytest.mark.parametrize("name", list(SCRIPTS))
def test_main_makes_the_renderer_after_the_vlm_and_the_optimizers(name):
    """Once a MuJoCo EGL context exists, importing triton (open_clip -> torchvision -> torch._dynamo, or torch's
    optimizers) crashes the process on this machine's Mesa: all of those come first."""
    src = inspect.getsource(load_script(SCRIPTS[name]).main)
    renderer = src.index("FrameRenderer(")
    for before in ("load_vlm(", "head_optimizer = torch.optim.Adam(", "agent = SAC("):
        assert src.index(before) < renderer, before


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


# ---------------------------------------------------------------------------------------------------------------
# Runs that preload positives: Stage 2 from the start, relay off


@pytest.mark.parametrize("config", PRELOAD)
def test_preload_run_starts_in_stage2_with_relay_off(smoke, config):
    run = smoke.get(config)
    assert re.fullmatch(rf"door-open__{Path(CONFIGS[config][0]).stem}__0__\d+", run.run_dir.name)
    assert f"preloaded {PRELOAD_EPISODES} successful episodes (3000 transitions, 3000 positive frames)" in run.stdout
    assert "stage 2, relay off" in run.stdout
    (row,) = run.rows
    assert row["success"] == "0", "a random policy opened the door: the checks below assume a failed episode"
    assert (row["stage"], row["relay"]) == ("2", "0")
    summary = run.summary
    assert (summary["positive_frames"], summary["negative_frames"]) == (3000, 500)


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
        for tag in ("rewards/r_D_mean", "rewards/r_D_high_count", "rewards/r_D_high_frac", "losses/r_D_batch_mean"):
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


# ---------------------------------------------------------------------------------------------------------------
# Bad input of the directional scripts, on the command line


@pytest.mark.parametrize(
    "flag, value, message",
    [("--k", "0", "error: --k must be >= 1, got 0"), ("--lam", "-1", "error: --lam must be >= 0, got -1.0")],
    ids=["k=0", "lam=-1"],
)
def test_bad_directional_flags_are_one_line_errors(flag, value, message, tmp_path):
    proc = run_script("sac_fudrl.py", flag, value, "--output-dir", tmp_path / "runs", check=False, timeout=60)
    assert proc.returncode != 0
    assert proc.stderr.strip().splitlines() == [message]
    assert not (tmp_path / "runs").exists()
