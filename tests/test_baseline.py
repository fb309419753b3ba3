"""sac_baseline.py end to end: a smoke run that crosses learning_starts, preloading, determinism, bad input."""
import json
import math
import re
import subprocess
import time
from importlib.metadata import version

import numpy as np
import pytest
import torch

import sac_baseline as sb
import sac_fudrl
import sac_furl
from conftest import ROOT, only_run_dir, read_episodes, read_scalars, run_script, write_positives
from fudrl_utils import positives_file


def git_head():
    git = lambda *cmd: subprocess.run(["git", *cmd], cwd=ROOT, capture_output=True, text=True).stdout.strip()  # noqa: E731
    dirty = git("status", "--porcelain", "--untracked-files=no")
    return git("rev-parse", "HEAD") + ("-dirty" if dirty else "")


def test_smoke_run_outputs(tmp_path):
    run_script(
        "sac_baseline.py",
        *("--total-timesteps", 1500, "--learning-starts", 1000, "--batch-size", 64, "--log-every", 100),
        *("--output-dir", tmp_path),
    )
    run_dir = only_run_dir(tmp_path)
    assert re.fullmatch(r"door-open__sac_baseline__0__\d+", run_dir.name)

    # Updates run for global_step 1000..1499 and are logged when global_step + 1 is a multiple of 100.
    qf = read_scalars(run_dir, "losses/qf_loss")
    assert [step for step, _ in qf] == [1100, 1200, 1300, 1400, 1500]
    assert all(math.isfinite(v) and v >= 0 for _, v in qf)  # a sum of squared errors
    for tag in ("losses/actor_loss", "losses/alpha_loss", "losses/alpha"):
        assert len(read_scalars(run_dir, tag)) == 5, tag
    assert [s for s, _ in read_scalars(run_dir, "charts/episodic_success")] == [500, 1000, 1500]
    assert len(read_scalars(run_dir, "charts/SPS")) == 15  # every 100 steps

    header, rows = read_episodes(run_dir)
    assert header == sb.EPISODE_FIELDS
    assert [int(r["global_step"]) for r in rows] == [500, 1000, 1500]
    assert [int(r["episode"]) for r in rows] == [1, 2, 3]
    for r in rows:  # r_task = success - 1 per step: -500 exactly when no step succeeded
        if r["success"] == "0":
            assert r["first_success_step"] == "" and float(r["episodic_return"]) == -500.0
        else:
            assert 1 <= int(r["first_success_step"]) <= 500 and float(r["episodic_return"]) > -500.0

    summary = json.loads((run_dir / "summary.json").read_text())
    assert {"args", "ras_at_budget", "ttfs", "sps", "versions", "git_commit"} <= summary.keys()
    assert summary["args"]["total_timesteps"] == 1500 and summary["args"]["task"] == "door-open"
    successes = [int(r["success"]) for r in rows]
    assert summary["ras_at_budget"] == pytest.approx(sum(successes) / 3)  # w=150 covers all 3 episodes
    assert summary["ttfs"] == (successes.index(1) + 1 if 1 in successes else None)
    assert summary["sps"] > 0
    assert summary["versions"]["torch"] == torch.__version__ and torch.__version__.startswith(version("torch"))
    assert summary["git_commit"] == git_head()


def test_preload_positives_run_takes_every_successful_episode_by_default(tmp_path):
    f = write_positives(tmp_path / "pos.npz", successes=(False, True, True))  # 2 successful episodes of 500 steps
    out = tmp_path / "runs"
    proc = run_script(
        "sac_baseline.py",
        *("--preload-positives", f, "--total-timesteps", 600, "--learning-starts", 100),  # no --num-preload
        *("--batch-size", 32, "--output-dir", out),
    )
    assert f"preloaded 2 successful episodes of {f} (1000 transitions) into the replay buffer" in proc.stdout
    _, rows = read_episodes(only_run_dir(out))
    assert [int(r["global_step"]) for r in rows] == [500]
    assert json.loads((only_run_dir(out) / "summary.json").read_text())["args"]["num_preload"] is None


def load(path, task="door-open", seed=0, num=None, vlm=None):
    return positives_file.load(str(path), task, seed, num, sb.MAX_EPISODE_STEPS, vlm)


def test_load_positives_picks_successful_episodes(tmp_path):
    f = write_positives(tmp_path / "pos.npz", successes=(False, True, True))
    raw = np.load(f)
    got = load(f, num=1)
    assert len(got["episodes"]) == 1
    ep = got["episodes"][0]  # episode 2 of the file: its rows 500..999
    assert np.array_equal(ep["obs"], raw["obs"][500:1000])
    assert np.array_equal(ep["next_obs"], raw["next_obs"][500:1000])
    assert np.array_equal(ep["actions"], raw["actions"][500:1000])
    assert ep["success"].sum() == 30 and "emb" not in ep  # the baseline needs only the state part
    both = load(f, vlm="random:tiny")["episodes"]  # num None: every successful episode, episodes 2 and 3
    assert len(both) == 2
    assert np.array_equal(both[1]["obs"], raw["obs"][1000:1500])
    assert np.array_equal(both[1]["emb"], raw["emb"][1000:1500])
    assert np.array_equal(both[1]["reset_emb"], raw["reset_emb"][2])


@pytest.mark.parametrize(
    "task, seed, vlm, num, message",
    [
        ("drawer-open", 0, None, 1, r"made for task 'door-open', this run has task 'drawer-open'"),
        ("door-open", 3, None, 1, r"made for seed 0, this run has seed 3"),
        ("door-open", 0, "liv", 1, r"made for vlm 'random:tiny', this run has vlm 'liv'"),
        ("door-open", 0, None, 2, r"holds 1 successful episodes, --num-preload asks for 2"),
    ],
)
def test_load_positives_mismatch_is_an_error(tmp_path, task, seed, vlm, num, message, capsys):
    f = write_positives(tmp_path / "pos.npz", successes=(False, True))
    with pytest.raises(SystemExit, match=message) as e:
        load(f, task, seed, num, vlm)
    assert e.value.code == 2 and str(e.value).startswith("--preload-positives:")
    assert capsys.readouterr().err.splitlines() == [f"error: {e.value}"]


def test_load_positives_bad_files(tmp_path):
    with pytest.raises(SystemExit, match="not a positives file"):
        load(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(SystemExit, match="not a positives file"):
        load(tmp_path / "junk.npz")
    f = write_positives(tmp_path / "other.npz", meta_update={"format": "other/9"})
    with pytest.raises(SystemExit, match="has format 'other/9'"):
        load(f)


def test_buffer_size_defaults():
    """The authors' SAC baseline keeps 1,000,000 transitions; the VLM scripts 500,000 (FuRL)."""
    assert sb.Args().buffer_size == 1_000_000
    assert sac_furl.Args().buffer_size == sac_fudrl.Args().buffer_size == 500_000
    assert sb.Args().num_preload is None and sac_fudrl.Args().num_preload is None  # all the file's episodes


def test_help_shows_the_buffer_default(tmp_path):
    proc = run_script("sac_baseline.py", "--help", timeout=60)
    text = " ".join(proc.stdout.replace("\u2502", " ").split())  # without tyro's box and its line breaks
    buffer_help = text.split("--buffer-size INT", 1)[1].split("--gamma", 1)[0]
    assert "(default: 1000000)" in buffer_help, buffer_help


def short_run(out, seed):
    run_script(
        "sac_baseline.py",
        *("--seed", seed, "--total-timesteps", 1200, "--learning-starts", 1000, "--batch-size", 32),
        *("--log-every", 50, "--output-dir", out),
    )
    run_dir = only_run_dir(out)
    _, rows = read_episodes(run_dir)
    for r in rows:
        del r["wall_time"]
    return rows, read_scalars(run_dir, "losses/qf_loss"), read_scalars(run_dir, "losses/actor_loss")


def test_same_seed_same_run(tmp_path):
    rows_a, qf_a, actor_a = short_run(tmp_path / "a", 0)
    rows_b, qf_b, actor_b = short_run(tmp_path / "b", 0)
    assert [int(r["global_step"]) for r in rows_a] == [500, 1000]
    assert rows_a == rows_b
    assert len(qf_a) == 4  # updates from step 1000 logged at 1050, 1100, 1150, 1200
    assert qf_a == qf_b and actor_a == actor_b  # bit-identical losses: the updates are deterministic too
    _, qf_c, _ = short_run(tmp_path / "c", 1)
    assert qf_c != qf_a, "another seed must give another run"


@pytest.mark.parametrize(
    "args, message",
    [
        (["--total-timesteps", "0"], "--total-timesteps must lie in [1, inf), got 0"),
        (["--total-timesteps", "500", "--learning-starts", "1000"], "must exceed --learning-starts"),
        (["--gamma", "nan"], "--gamma must be a finite number, got nan"),
        (["--batch-size", "512", "--buffer-size", "256"], "--buffer-size 256 must hold a batch (512)"),
        (["--preload-positives", "/nonexistent"], "no such file '/nonexistent'"),
        (["--exp-name", "a/b"], "--exp-name 'a/b' must be a plain name"),
    ],
)
def test_bad_input_fails_fast_in_one_line(tmp_path, args, message):
    start = time.time()
    proc = run_script("sac_baseline.py", *args, "--output-dir", tmp_path / "runs", timeout=60, check=False)
    assert proc.returncode == 2
    assert time.time() - start < 15
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), proc.stderr
    assert message in lines[0]
    assert not (tmp_path / "runs").exists(), "checked before anything is written"


def test_unknown_task_is_refused_by_the_command_line(tmp_path):
    proc = run_script("sac_baseline.py", "--task", "no-such-task", "--output-dir", tmp_path / "runs", timeout=60, check=False)
    assert proc.returncode == 2
    assert "invalid choice 'no-such-task'" in " ".join((proc.stdout + proc.stderr).replace("\u2502", " ").split())  # tyro
    assert not (tmp_path / "runs").exists()
    with pytest.raises(SystemExit, match="unknown task 'no-such-task'; choose one of: drawer-open"):
        sb.check_args(sb.Args(task="no-such-task", output_dir=str(tmp_path / "runs")))  # a caller past the CLI


def test_mismatched_positives_file_fails_in_one_line(tmp_path):
    f = write_positives(tmp_path / "pos.npz", seed=1)
    proc = run_script("sac_baseline.py", "--preload-positives", f, "--output-dir", tmp_path, timeout=60, check=False)
    assert proc.returncode != 0
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --preload-positives:") and "seed 1" in lines[0], proc.stderr


def test_capture_video(tmp_path):
    from PIL import Image

    run_script(
        "sac_baseline.py",
        *("--capture-video", "--video-interval", 1, "--total-timesteps", 600, "--learning-starts", 100),
        *("--output-dir", tmp_path),
    )
    gif = Image.open(only_run_dir(tmp_path) / "videos" / "episode_1.gif")
    assert gif.size == (192, 192) and gif.n_frames == 500  # one frame after each of the 500 steps
