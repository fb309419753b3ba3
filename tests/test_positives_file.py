"""Positives files ("fudrl-positives/1"): written by `PositivesWriter`, read by `load_positives`, and refused when
they were made for another task, seed, VLM, embedding size or image pipeline."""
import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import sac_furl as sf
from conftest import run_script, write_positives

DIM = 4
CPU = torch.device("cpu")
FAST_PIPELINE = {"camera": "corner2", "render_size": 256, "crop": [32, 224], "flip": "vertical", "render_quality": "fast"}


def meta(**changes):
    m = {"format": "fudrl-positives/1", "task": "door-open", "seed": 0, "vlm": "random:tiny", "emb_dim": DIM,
         "image": dict(FAST_PIPELINE), "project_version": sf.PROJECT_VERSION}  # fmt: skip
    m.update(changes)
    return m


def hand_episode(rng, steps: int, first_success: int):
    """An EpisodeFrames of `steps` transitions, successful from `first_success` on, and the arrays it was built from.
    Embeddings are multiples of 1/8 in [-8, 8): exact in float16, so the file must give them back exactly."""
    frames = rng.integers(-64, 64, (steps + 1, DIM)) / 8.0
    obs = rng.uniform(-1, 1, (steps, 39)).astype(np.float32)
    next_obs = rng.uniform(-1, 1, (steps, 39)).astype(np.float32)
    actions = rng.uniform(-1, 1, (steps, 4)).astype(np.float32)
    success = np.arange(steps) >= first_success
    ep = sf.EpisodeFrames(DIM, CPU)
    ep.reset(torch.tensor(frames[0], dtype=torch.float32))
    for t in range(steps):
        transition = (obs[t], actions[t], next_obs[t], float(success[t]))
        ep.add(t, torch.tensor(frames[t + 1], dtype=torch.float32), bool(success[t]), 0.0, transition)
    arrays = {"obs": obs, "actions": actions, "next_obs": next_obs, "success": success, "emb": frames[1:], "reset_emb": frames[0]}
    return ep, arrays


@pytest.fixture
def written(tmp_path):
    """A file with two successful 500-step episodes (successes from steps 12 and 3 on), as `--save-positives` writes it."""
    rng = np.random.default_rng(0)
    path = tmp_path / "pos.npz"
    writer = sf.PositivesWriter(str(path), meta())
    episodes = []
    for steps, first_success in ((500, 12), (500, 3)):
        ep, arrays = hand_episode(rng, steps, first_success)
        writer.add(ep)
        episodes.append(arrays)
    return path, episodes


def test_round_trip(written):
    path, episodes = written
    loaded = sf.load_positives(str(path), "door-open", 0, 2, vlm="random:tiny")
    assert loaded["meta"] == dict(meta(), num_episodes=2)
    assert len(loaded["episodes"]) == 2
    for got, want in zip(loaded["episodes"], episodes):
        for key in ("obs", "actions", "next_obs", "success"):
            np.testing.assert_array_equal(got[key], want[key], err_msg=key)
        assert got["emb"].dtype == np.float16
        np.testing.assert_array_equal(got["emb"].astype(np.float64), want["emb"])
        np.testing.assert_array_equal(got["reset_emb"].astype(np.float64), want["reset_emb"])


def test_file_layout(written):
    path, _ = written
    data = np.load(path)
    assert sorted(data.files) == sorted(["meta", "obs", "actions", "next_obs", "success", "emb", "reset_emb", "episode_ends"])
    assert data["episode_ends"].tolist() == [500, 1000]  # cumulative ends of the two 500-step episodes
    assert data["obs"].shape == (1000, 39) and data["emb"].shape == (1000, DIM) and data["reset_emb"].shape == (2, DIM)
    assert data["success"].dtype == bool and data["emb"].dtype == np.float16
    assert json.loads(str(data["meta"]))["num_episodes"] == 2
    assert not path.with_name(path.name + ".tmp").exists()  # written atomically through a temporary file


def test_first_episodes_only_and_too_few_is_an_error(written):
    path, episodes = written
    one = sf.load_positives(str(path), "door-open", 0, 1, vlm="random:tiny")["episodes"]
    assert len(one) == 1 and len(one[0]["obs"]) == 500
    with pytest.raises(SystemExit, match="holds 2 successful episodes, --num-preload asks for 3"):
        sf.load_positives(str(path), "door-open", 0, 3, vlm="random:tiny")


def test_without_a_vlm_only_the_state_part_is_read(written):
    path, _ = written
    ep = sf.load_positives(str(path), "door-open", 0, 1)["episodes"][0]  # the baseline's way
    assert set(ep) == {"obs", "actions", "next_obs", "success"}


def test_failed_episodes_in_a_file_are_skipped(tmp_path):
    # conftest's file: episode 0 failed, episode 1 successful at its steps 80-109 (500 steps each).
    path = write_positives(tmp_path / "pos.npz", successes=(False, True), emb_dim=DIM)
    (ep,) = sf.load_positives(str(path), "door-open", 0, 1, vlm="random:tiny")["episodes"]
    assert ep["success"].sum() == 30 and ep["success"][80] and not ep["success"][79]
    np.testing.assert_array_equal(ep["obs"], np.load(path)["obs"][500:1000])


@pytest.mark.parametrize(
    "load_args, message",
    [
        (("drawer-open", 0, "random:tiny"), "made for task 'door-open', this run has task 'drawer-open'"),
        (("door-open", 1, "random:tiny"), "made for seed 0, this run has seed 1"),
        (("door-open", 0, "liv"), "made for vlm 'random:tiny', this run has vlm 'liv'"),
    ],
)
def test_mismatched_task_seed_or_vlm_is_an_error(written, load_args, message):
    path, _ = written
    task, seed, vlm = load_args
    with pytest.raises(SystemExit, match=message) as exc:
        sf.load_positives(str(path), task, seed, 1, vlm=vlm)
    assert "\n" not in str(exc.value.code)


def test_foreign_format_and_non_positives_file_are_errors(tmp_path):
    path = write_positives(tmp_path / "old.npz", emb_dim=DIM, meta_update={"format": "fudrl-positives/0"})
    with pytest.raises(SystemExit, match="has format 'fudrl-positives/0', expected 'fudrl-positives/1'"):
        sf.load_positives(str(path), "door-open", 0, 1, vlm="random:tiny")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"\x00" * 64)
    with pytest.raises(SystemExit, match="is not a positives file"):
        sf.load_positives(str(junk), "door-open", 0, 1, vlm="random:tiny")


def pipeline_args(quality: str):
    return SimpleNamespace(render_quality=quality)


def test_image_crop_mismatch_is_an_error():
    file_meta = meta(image=dict(FAST_PIPELINE, crop=[0, 192]))
    with pytest.raises(SystemExit, match=r"image crop \[0, 192\], this run has \[32, 224\]"):
        sf.check_positives_pipeline(file_meta, pipeline_args("fast"))


def test_missing_image_metadata_is_an_error():
    with pytest.raises(SystemExit, match="image camera None, this run has 'corner2'"):
        sf.check_positives_pipeline(meta(image={}), pipeline_args("fast"))


def test_render_quality_mismatch_is_only_a_warning(capsys):
    sf.check_positives_pipeline(meta(), pipeline_args("default"))  # file: fast, run: default
    out = capsys.readouterr().out
    assert "warning" in out and "'fast'" in out and "'default'" in out
    sf.check_positives_pipeline(meta(), pipeline_args("fast"))
    assert capsys.readouterr().out == ""


def test_pipeline_of_a_run_matches_the_documented_settings():
    assert sf.image_pipeline(pipeline_args("fast")) == FAST_PIPELINE


@pytest.mark.parametrize("script", ["sac_furl.py", "sac_fudrl.py"])
def test_emb_dim_mismatch_is_one_line_from_main(script, tmp_path):
    # random:tiny gives 64-d embeddings; this file holds 8-d ones.
    path = write_positives(tmp_path / "pos.npz", emb_dim=8, meta_update={"image": FAST_PIPELINE})
    proc = run_script(script, "--vlm", "random:tiny", "--render-quality", "fast", "--preload-positives", path,
                      "--num-preload", 1, "--output-dir", tmp_path / "runs", check=False, timeout=120)  # fmt: skip
    assert proc.returncode != 0
    assert proc.stderr.strip().splitlines() == [
        "error: --preload-positives: embeddings of dim 8, --vlm random:tiny gives 64"
    ], proc.stderr
    assert not (tmp_path / "runs").exists()


def test_episodes_of_another_length_are_refused(tmp_path):
    """MetaWorld episodes run 500 steps: a file whose episodes do not was not written by these scripts."""
    rng = np.random.default_rng(1)
    path = tmp_path / "short.npz"
    writer = sf.PositivesWriter(str(path), meta())
    writer.add(hand_episode(rng, 20, 5)[0])
    with pytest.raises(SystemExit, match="not 500 steps long"):
        sf.load_positives(str(path), "door-open", 0, 1, vlm="random:tiny")
