"""The environment of every script: fixed hidden goal, 500-step truncation, success at any step, the image."""
import json
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

import sac_baseline as sb
import sac_furl
from benchmark.experiments import PAPER_TASKS
from conftest import run_python, start_process
from fudrl_utils import tasks

TASKS = list(PAPER_TASKS)

# Printed by a fresh process: the first observation, goal and object positions of every task for seeds 0 and 1.
SNAPSHOT = """
import json
import sac_baseline as sb
from benchmark.experiments import PAPER_TASKS
out = {}
for task in PAPER_TASKS:
    for seed in (0, 1):
        env = sb.make_env(task, seed)
        obs, _ = env.reset()
        u = env.unwrapped
        out[f"{task}/{seed}"] = [obs.tolist(), u._target_pos.tolist(), u._get_pos_objects().tolist()]
print(json.dumps(out))
"""


def snapshot(env):
    obs, _ = env.reset()
    u = env.unwrapped
    return [obs.tolist(), u._target_pos.tolist(), u._get_pos_objects().tolist()]


def test_six_tasks_and_bad_name(tmp_path):
    assert TASKS == ["drawer-open", "door-open", "window-open", "window-close", "push", "button-press-topdown"]
    assert all(sac_furl.TASK_TEXTS[task][1] is not None for task in TASKS)  # each has its task-specific l_b
    assert tasks.resolve_task("door-open-v3") == "door-open"
    args = sb.Args(task="door-open-v3", output_dir=str(tmp_path))
    sb.check_args(args)
    assert args.task == "door-open"  # the run, its folder and its records use the short name
    unknown = r"unknown task 'door-opne': not a MetaWorld v3 task \(closest: door-open"  # MetaWorld's list
    with pytest.raises(SystemExit, match=unknown) as exc:
        tasks.resolve_task("door-opne")
    assert exc.value.code == 2


@pytest.mark.parametrize("task", TASKS)
def test_goal_fixed_across_resets_and_hidden(task):
    env = sb.make_env(task, 0)
    first = snapshot(env)
    for _ in range(3):  # 30 random steps in between, so the reset really has something to undo
        for _ in range(30):
            env.step(env.action_space.sample())
        assert snapshot(env) == first
    obs = np.array(first[0])
    assert obs.shape == (39,)
    assert np.all(obs[-3:] == 0.0), "the goal must be hidden"
    assert np.linalg.norm(env.unwrapped._get_pos_goal()) > 0.05, "the goal exists, it is only hidden"
    next_obs, *_ = env.step(env.action_space.sample())
    assert np.all(next_obs[-3:] == 0.0)


@pytest.mark.slow
def test_goal_same_across_processes_and_differs_across_seeds():
    # a fresh interpreter (a process forked from the warm one would share whatever state it holds) against this
    # one, which has run other tests and drawn from every global generator meanwhile
    process = start_process("-c", SNAPSHOT, fresh=True)
    here = {f"{task}/{seed}": snapshot(sb.make_env(task, seed)) for task in TASKS for seed in (0, 1)}  # meanwhile
    proc = process.completed(timeout=120)
    assert proc.returncode == 0, proc.stderr
    there = json.loads(proc.stdout.strip().splitlines()[-1])
    for task in TASKS:
        for seed in (0, 1):
            assert there[f"{task}/{seed}"] == here[f"{task}/{seed}"]  # exact floats: the same configuration
        s0, s1 = there[f"{task}/0"], there[f"{task}/1"]
        assert s0[1] != s1[1] and s0[2] != s1[2], f"{task}: seeds 0 and 1 give the same goal or objects"


def test_truncation_at_500_and_no_step_past_it():
    env = sb.make_env("drawer-open", 0)
    env.reset()
    for t in range(1, 501):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        assert not terminated  # MetaWorld never terminates
        assert truncated == (t == 500), f"step {t}"
    assert sb.MAX_EPISODE_STEPS == 500
    with pytest.raises(ValueError):
        env.step(env.action_space.sample())
    env.reset()
    _, _, _, truncated, _ = env.step(env.action_space.sample())
    assert not truncated


@pytest.mark.filterwarnings("ignore:Constant\\(s\\) may be too high")
def test_expert_succeeds_and_success_is_not_sticky():
    """The scripted expert (fed the goal-visible observation) succeeds well before 500 steps; `info["success"]`
    falls back to 0 later, so success must be counted at any step, not at the last one."""
    from metaworld.policies import SawyerDoorOpenV3Policy

    env, policy = sb.make_env("door-open", 0), SawyerDoorOpenV3Policy()
    obs, _ = env.reset()
    successes = []
    for _ in range(500):
        seen = obs.copy()
        seen[-3:] = env.unwrapped._get_pos_goal()
        obs, _, _, truncated, info = env.step(np.clip(policy.get_action(seen), -1, 1))
        successes.append(info["success"])
        assert np.all(obs[-3:] == 0.0)
    assert truncated
    first = next(t for t, s in enumerate(successes) if s)
    assert first < 300
    assert successes[-1] == 0.0 and 0.0 in successes[first:], "success is not sticky"


# One renderer per process: each render test runs in its own process and saves the frames it saw.
RENDER = """
import sys
import numpy as np
import sac_baseline as sb
env = sb.make_env("door-open", 0)
env.reset()
r = sb.FrameRenderer(env, sys.argv[1])
r.after_reset()
img = r()
r.renderer.update_scene(r.env.data, camera="corner2")
raw = r.renderer.render()
r.renderer.close()
np.savez(sys.argv[2], img=img, raw=raw)
"""


@pytest.mark.slow
@pytest.mark.parametrize("quality", ["fast", "default"])
def test_frame_renderer_shape_and_orientation(quality, tmp_path):
    out = tmp_path / "frames.npz"
    proc = run_python("-c", RENDER, quality, out, timeout=120)
    assert proc.returncode == 0, proc.stderr
    frames = np.load(out)
    img, raw = frames["img"], frames["raw"]
    assert img.shape == (192, 192, 3) and img.dtype == np.uint8
    assert raw.shape == (256, 256, 3)
    assert img.std() > 10, "a blank frame"
    assert np.array_equal(img, raw[::-1][32:224, 32:224]), "flip vertically, then crop [32:224, 32:224]"
    assert not np.array_equal(img, raw[32:224, 32:224])
    # Upright: the light floor is at the top, the dark table legs and robot pedestal at the bottom.
    assert img[:40].mean() > img[-40:].mean() + 20


RENDER_THREADS = """
import os, sys
import numpy as np
import sac_baseline as sb
env = sb.make_env("door-open", 0)
env.reset()
r = sb.FrameRenderer(env, "fast")
r.after_reset()
np.savez(sys.argv[1], img=r(), lp=os.environ.get("LP_NUM_THREADS", "unset"))
r.close()
"""


@pytest.mark.slow
def test_fast_rendering_draws_in_the_calling_thread_with_the_same_pixels(tmp_path):
    """`fast` asks Mesa's software rasteriser for no worker threads (LP_NUM_THREADS=0) unless the user set it: the
    frame is the one two worker threads draw, pixel for pixel."""
    def render(setting: str):  # fresh: Mesa reads LP_NUM_THREADS when it loads
        env = {"LP_NUM_THREADS": setting} if setting != "default" else {}
        return run_python("-c", RENDER_THREADS, tmp_path / f"{setting}.npz", env=env, fresh=True, timeout=120)

    frames = {}
    with ThreadPoolExecutor(max_workers=2) as pool:  # both at once
        for setting, proc in zip(("default", "2"), pool.map(render, ("default", "2"))):
            assert proc.returncode == 0, proc.stderr
            frames[setting] = np.load(tmp_path / f"{setting}.npz")
    assert str(frames["default"]["lp"]) == "0" and str(frames["2"]["lp"]) == "2"  # setdefault: the user's wins
    assert frames["default"]["img"].std() > 10
    assert np.array_equal(frames["default"]["img"], frames["2"]["img"])
