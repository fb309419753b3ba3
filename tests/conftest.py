"""Shared helpers for the tests: import the scripts, run them as subprocesses, read their outputs."""
import csv
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))  # so that tests can `import sac_baseline`


def run_python(*args, timeout: float = 300, env: dict = None) -> subprocess.CompletedProcess:
    """`python ARGS...` in a fresh process at the repo root, output captured as text."""
    return subprocess.run(
        [sys.executable, *map(str, args)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        # One torch thread unless told otherwise: the nets are small, and on a busy 2-core machine two spinning
        # OpenMP threads per process make a run several times slower.
        env={"OMP_NUM_THREADS": "1", **os.environ, **(env or {})},
    )


def run_script(script: str, *args, timeout: float = 300, check: bool = True) -> subprocess.CompletedProcess:
    """Run one of the repo's scripts (`run_script("sac_baseline.py", "--seed", 1)`); by default it must succeed."""
    proc = run_python(ROOT / script, *args, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"{script} exited {proc.returncode}\n--- stdout\n{proc.stdout[-3000:]}\n--- stderr\n{proc.stderr[-3000:]}")
    return proc


def only_run_dir(output_dir) -> Path:
    """The single run folder a script wrote under `--output-dir`."""
    dirs = [p for p in Path(output_dir).iterdir() if p.is_dir()]
    assert len(dirs) == 1, f"expected one run folder in {output_dir}, found {dirs}"
    return dirs[0]


def read_episodes(run_dir) -> tuple:
    """(header, rows) of a run's episodes.csv; rows are dicts of strings."""
    with open(Path(run_dir) / "episodes.csv", newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
        return reader.fieldnames, rows


def read_scalars(run_dir, tag: str) -> list:
    """[(step, value), ...] of one TensorBoard scalar tag of a run."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir))
    acc.Reload()
    if tag not in acc.Tags()["scalars"]:
        return []
    return [(s.step, s.value) for s in acc.Scalars(tag)]


def write_positives(path, task="door-open", seed=0, successes=(False, True), vlm="random:tiny", emb_dim=8, steps=500,
                    meta_update=None, success_steps=(80, 110)):
    """A positives file in the documented format ("fudrl-positives/1"): one episode of `steps` per entry of
    `successes`; a successful episode has `info["success"]` = 1 on its steps in range(*success_steps) (by default
    80-109: not sticky, as MetaWorld). `meta_update` overrides metadata fields (to make a foreign file)."""
    rng = np.random.default_rng(0)
    n_ep, T = len(successes), len(successes) * steps
    obs = rng.uniform(-1, 1, (T, 39)).astype(np.float32)
    obs[:, -3:] = 0.0  # the goal is hidden
    success = np.zeros(T, bool)
    for e, ok in enumerate(successes):
        if ok:
            success[e * steps + success_steps[0] : e * steps + success_steps[1]] = True
    meta = {"format": "fudrl-positives/1", "task": task, "seed": seed, "vlm": vlm, "emb_dim": emb_dim}
    meta.update(meta_update or {})
    with open(path, "wb") as f:  # a file object: np.savez would append ".npz" to a bare name
        np.savez(
            f,
            meta=json.dumps(meta),
            obs=obs,
            actions=rng.uniform(-1, 1, (T, 4)).astype(np.float32),
            next_obs=np.roll(obs, -1, axis=0),
            success=success,
            emb=rng.standard_normal((T, emb_dim)).astype(np.float16),
            reset_emb=rng.standard_normal((n_ep, emb_dim)).astype(np.float16),
            episode_ends=np.arange(1, n_ep + 1, dtype=np.int64) * steps,
        )
    return Path(path)


def load_script(relative_path: str):
    """Import a script that is not on sys.path (the ablations) from its file."""
    path = ROOT / relative_path
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# The image pipeline of a `--render-quality fast` run, as a positives file records it (the scripts' image_pipeline).
FAST_IMAGE = {"camera": "corner2", "render_size": 256, "crop": [32, 224], "flip": "vertical", "render_quality": "fast"}


def rewrite_npz(path, **arrays):
    """Replace (or add) members of an `.npz` file in place: a positives file with hand-made embeddings, say."""
    with np.load(path, allow_pickle=False) as f:
        data = {k: f[k] for k in f.files}
    data.update(arrays)
    with open(path, "wb") as f:
        np.savez(f, **data)
    return Path(path)


def index_embeddings(n_episodes: int, steps: int = 500, emb_dim: int = 8) -> tuple:
    """(emb, reset_emb) that say where each frame came from: the frame of transition t of episode e is
    (t, e, 0, ...), the reset frame of episode e is (-1, e, 0, ...). Integers below 2048 are exact in float16."""
    emb = np.zeros((n_episodes * steps, emb_dim), np.float16)
    emb[:, 0] = np.tile(np.arange(steps), n_episodes)
    emb[:, 1] = np.repeat(np.arange(n_episodes), steps)
    reset_emb = np.zeros((n_episodes, emb_dim), np.float16)
    reset_emb[:, 0], reset_emb[:, 1] = -1, np.arange(n_episodes)
    return emb, reset_emb


class FakeRenderer:
    """Stands in for a script's FrameRenderer (no GL context, so a script's main can run inside the test process):
    a different seeded random 192x192 RGB frame at every call."""

    size, crop = 256, (32, 224)  # what image_pipeline() reads off the class

    def __init__(self, env, quality: str = "default", camera: str = "corner2"):
        self.rng, self.calls = np.random.default_rng(0), 0

    def __call__(self) -> np.ndarray:
        self.calls += 1
        return self.rng.integers(0, 256, (192, 192, 3), dtype=np.uint8)

    def after_reset(self) -> None:
        pass

    def close(self) -> None:
        pass


def without_rendering(module, monkeypatch) -> None:
    """Run `module.main` without MuJoCo rendering: FakeRenderer frames, and a random goal frame o_g in place of
    the scripted expert's episode. Everything else (env, VLM, heads, SAC, buffers, records) is the script's own."""
    monkeypatch.setattr(module, "FrameRenderer", FakeRenderer)
    monkeypatch.setattr(module, "goal_frame", lambda env, render, task: render())
