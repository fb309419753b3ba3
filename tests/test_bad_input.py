"""The bad-input probe: every way to start a script wrongly ends in one line, at once, and writes nothing.

Each case starts a script as a subprocess (in an empty working folder, with a fresh --output-dir) and asserts:
exit status 2; exactly one line on stderr, starting "error:" (for a Literal choice such as --task, tyro's own boxed
"invalid choice" message instead); no "Traceback" and no "Exception ignored" in stdout or stderr; an answer in
seconds; and nothing written: no run folder, no new or changed file anywhere under the test's folders.

The cases, on each of sac_baseline.py, sac_furl.py and sac_fudrl.py where the flag exists (and on the ablations for
a few): NaN, +inf and -inf for every float field of each script's Args; out-of-range numbers; an --exp-name that
would leave the output folder; unwritable or occupied --output-dir and --save-positives; --vlm names that open_clip
does not have; --vlm-checkpoint files that are missing, not torch files, or hold the wrong weights; positives files
that are missing, foreign, made for another task / seed / VLM / weights, or whose arrays disagree; --resume of a
missing folder; and a few found while probing (a seed numpy refuses, --track without wandb, a replay buffer that
cannot be allocated, checkpoints that load but cannot run). `test_case_count` holds the count (its id says it): 334
cases, all ending as they should: 325 in one `error:` line, 9 in tyro's choice box (the 5 read-only-folder cases
are skipped as root, where chmod does not stop a write).
"""
import json
import os
import subprocess
import sys
import threading
import time
import typing
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, load_script, write_positives

EXPECTED_CASES = 334
EXPECTED_XFAIL = 0
SCRIPTS = ("sac_baseline.py", "sac_furl.py", "sac_fudrl.py")
VLM_SCRIPTS = ("sac_furl.py", "sac_fudrl.py")
ABLATIONS = ("ablations/sac_fudrl_dir_only.py", "ablations/sac_fudrl_no_positional.py",
             "ablations/sac_fudrl_generic_baseline.py")  # fmt: skip
TINY = ("--vlm", "random:tiny", "--render-quality", "fast")  # positives cases: the file's VLM and pipeline
PIPELINE = {"camera": "corner2", "render_size": 256, "crop": [32, 224], "flip": "vertical", "render_quality": "fast"}
SUBPROCESS_ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}


@dataclass
class Case:
    script: str
    name: str
    args: tuple  # "{inputs}" is replaced by the folder of the input files
    choice: bool = False  # a Literal flag: tyro's "Invalid choice" box instead of one `error:` line
    xfail: str = ""  # a known bug: the reason gives the fix

    @property
    def id(self) -> str:
        return f"{Path(self.script).stem}-{self.name}"


def float_fields(script: str) -> list:
    module = load_script(script)
    hints = typing.get_type_hints(module.Args)
    return [f.name for f in fields(module.Args) if hints[f.name] in (float, typing.Optional[float])]


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


# Bugs found by the probe: the fix of each is in its reason (the scripts and fudrl_utils are not edited here)


def build_cases() -> list:
    cases = []

    def add(scripts, name, *args, **kw):
        for script in (scripts,) if isinstance(scripts, str) else scripts:
            cases.append(Case(script, name, tuple(map(str, args)), **kw))

    # NaN and +/-inf for every float field
    for script in SCRIPTS:
        for name in float_fields(script):
            for value in ("nan", "inf", "-inf"):
                add(script, f"{name}={value}", flag(name), value)
    for script in ABLATIONS:
        for name in ("rho", "lam", "rd_high_threshold"):
            add(script, f"{name}=nan", flag(name), "nan")

    # out-of-range numbers
    add(SCRIPTS, "gamma=1.5", "--gamma", 1.5)
    add(SCRIPTS, "tau=0", "--tau", 0)
    add(SCRIPTS, "policy_lr=0", "--policy-lr", 0)
    add(SCRIPTS, "q_lr=-1", "--q-lr", -1)
    add(SCRIPTS, "alpha_lr=-1e-4", "--alpha-lr", -1e-4)
    add(VLM_SCRIPTS, "head_lr=0", "--head-lr", 0)
    add(VLM_SCRIPTS, "head_lr=-1", "--head-lr", -1)
    add(SCRIPTS, "target_entropy_scale=-1", "--target-entropy-scale", -1)
    add(VLM_SCRIPTS, "rho=-1", "--rho", -1)
    add(("sac_fudrl.py", *ABLATIONS), "lam=-1", "--lam", -1)
    for k in (0, 500, 1000):
        add(("sac_fudrl.py", *ABLATIONS), f"k={k}", "--k", k)
    add("sac_fudrl.py", "rd_high_threshold=2", "--rd-high-threshold", 2)
    add(VLM_SCRIPTS, "lag_gap=0", "--lag-gap", 0)
    add(VLM_SCRIPTS, "lag_gap=500", "--lag-gap", 500)
    add(SCRIPTS, "total_timesteps=0", "--total-timesteps", 0)
    add(SCRIPTS, "total_timesteps=-5", "--total-timesteps", -5)
    add(SCRIPTS, "learning_starts=total", "--total-timesteps", 1000, "--learning-starts", 1000)
    add(SCRIPTS, "learning_starts>total", "--total-timesteps", 1000, "--learning-starts", 5000)
    add(SCRIPTS, "learning_starts=-1", "--learning-starts", -1)
    add(SCRIPTS, "batch_size>buffer_size", "--buffer-size", 600, "--batch-size", 700)
    add(SCRIPTS, "batch_size=0", "--batch-size", 0)
    add(SCRIPTS, "buffer_size=0", "--buffer-size", 0)
    add(("sac_fudrl.py",), "buffer_size<episode+k", "--buffer-size", 502, "--batch-size", 32)
    add(SCRIPTS, "num_preload=0", "--num-preload", 0)
    add(SCRIPTS, "ras_window=0", "--ras-window", 0)
    add(SCRIPTS, "log_every=0", "--log-every", 0)
    add(SCRIPTS, "video_interval=0", "--video-interval", 0)
    add(SCRIPTS, "checkpoint_every=-1", "--checkpoint-every", -1)
    add(VLM_SCRIPTS, "stop_after_successes=0", "--stop-after-successes", 0)
    add(VLM_SCRIPTS, "ranking_buffer_size=0", "--ranking-buffer-size", 0)
    add(VLM_SCRIPTS, "relay_off_positives=0", "--relay-off-positives", 0)
    for script in SCRIPTS:  # these get past check_args: the VLM scripts need a VLM that loads offline
        vlm = TINY if script in VLM_SCRIPTS else ()
        add(script, "seed=-1", "--seed", -1, *vlm)
        add(script, "seed=2**32", "--seed", 2**32, *vlm)
        add(script, "buffer_size=1e11", "--buffer-size", 10**11, "--total-timesteps", 2, "--learning-starts", 1, *vlm)  # fmt: skip
        add(script, "track_without_wandb", "--track", "--total-timesteps", 2, "--learning-starts", 1, *vlm)  # fmt: skip

    # Literal choices: tyro's own message
    add(SCRIPTS, "task=bogus", "--task", "bogus", choice=True)
    add(VLM_SCRIPTS, "render_quality=bogus", "--render-quality", "bogus", choice=True)
    add(VLM_SCRIPTS, "vlm_dtype=bogus", "--vlm-dtype", "bogus", choice=True)
    add(VLM_SCRIPTS, "preload_rule=bogus", "--preload-rule", "bogus", choice=True)

    # names and folders
    add((*SCRIPTS, ABLATIONS[0]), "exp_name=escape", "--exp-name", "x/../../escaped")
    add((*SCRIPTS, ABLATIONS[0]), "exp_name=..", "--exp-name", "..")
    add(SCRIPTS, "exp_name=empty", "--exp-name", "")
    add(SCRIPTS, "output_dir=a_file", "--output-dir", "{inputs}/a_file")
    add(SCRIPTS, "output_dir=under_a_file", "--output-dir", "{inputs}/a_file/runs")
    add(SCRIPTS, "output_dir=read_only", "--output-dir", "{inputs}/read_only/runs")  # skipped as root
    add(VLM_SCRIPTS, "save_positives=a_folder", "--save-positives", "{inputs}/a_folder")
    add(VLM_SCRIPTS, "save_positives=under_a_file", "--save-positives", "{inputs}/a_file/positives.npz")
    add(VLM_SCRIPTS, "save_positives=read_only", "--save-positives", "{inputs}/read_only/positives.npz")  # as root: skip
    add(VLM_SCRIPTS, "save_positives=exists", "--save-positives", "{inputs}/existing.npz")
    add(SCRIPTS, "resume=missing", "--resume", "{inputs}/no_such_run")
    add(SCRIPTS, "resume=no_checkpoint", "--resume", "{inputs}/a_folder")
    add(SCRIPTS, "resume=not_a_checkpoint", "--resume", "{inputs}/bad_checkpoint_run")
    add(VLM_SCRIPTS, "resume=other_script", "--resume", "{inputs}/baseline_checkpoint_run")

    # VLM names
    add(VLM_SCRIPTS, "vlm=openclip_no_pretrained", "--vlm", "openclip:ViT-B-32")
    add(VLM_SCRIPTS, "vlm=openclip_no_such_model", "--vlm", "openclip:NoSuchModel:x")
    add(VLM_SCRIPTS, "vlm=openclip_no_such_tag", "--vlm", "openclip:ViT-B-32:nosuchtag")
    add(VLM_SCRIPTS, "vlm=bogus", "--vlm", "bogus")
    add(VLM_SCRIPTS, "vlm=random_with_checkpoint", "--vlm", "random:tiny", "--vlm-checkpoint", "{inputs}/ck_good.pt")
    add(ABLATIONS[1], "vlm=bogus", "--vlm", "bogus")

    # VLM checkpoint files (--vlm liv reads the architecture off the state dict: tiny_clip's weights load)
    add(VLM_SCRIPTS, "vlm_checkpoint=missing", "--vlm", "liv", "--vlm-checkpoint", "{inputs}/no_such.pt")
    add(VLM_SCRIPTS, "vlm_checkpoint=folder", "--vlm", "liv", "--vlm-checkpoint", "{inputs}/a_folder")
    add(VLM_SCRIPTS, "vlm_checkpoint=not_torch", "--vlm", "liv", "--vlm-checkpoint", "{inputs}/text.txt")
    add(VLM_SCRIPTS, "vlm_checkpoint=liv_list", "--vlm", "liv", "--vlm-checkpoint", "{inputs}/ck_liv_list.pt")
    add(VLM_SCRIPTS, "vlm_checkpoint=empty_dict", "--vlm", "liv", "--vlm-checkpoint", "{inputs}/ck_empty.pt")
    add(VLM_SCRIPTS, "vlm_checkpoint=a_tensor", "--vlm", "liv", "--vlm-checkpoint", "{inputs}/ck_tensor.pt")
    add(VLM_SCRIPTS, "vlm_checkpoint=wrong_shape_bn", "--vlm", "liv", "--vlm-checkpoint", "{inputs}/ck_shape_bn.pt")
    add(VLM_SCRIPTS, "vlm_checkpoint=missing_key", "--vlm", "liv", "--vlm-checkpoint", "{inputs}/ck_missing_key.pt")
    for what in ("grid", "context", "vocab"):
        add(VLM_SCRIPTS, f"vlm_checkpoint=wrong_shape_{what}", "--vlm", "liv", "--vlm-checkpoint",
            f"{{inputs}}/ck_shape_{what}.pt")  # fmt: skip
    add(VLM_SCRIPTS, "vlm_checkpoint=openclip_other_model", "--vlm", "openclip:RN50:openai", "--vlm-checkpoint",
        "{inputs}/ck_good.pt")  # fmt: skip

    # positives files
    for script in SCRIPTS:
        vlm = TINY if script in VLM_SCRIPTS else ()
        for name in ("missing", "not_npz", "foreign_format", "missing_keys", "meta_not_dict", "other_task",
                     "other_seed", "ends_disagree", "ends_not_500", "ends_2d", "too_few_for_num_preload"):  # fmt: skip
            extra = ("--num-preload", 5) if name == "too_few_for_num_preload" else ()
            add(script, f"positives={name}", "--preload-positives", f"{{inputs}}/pos_{name}.npz", *vlm, *extra)
        add(script, "positives=too_big_for_buffer", "--preload-positives", "{inputs}/pos_two_successes.npz", *vlm,
            "--buffer-size", 600, "--batch-size", 32)  # fmt: skip
    for script in VLM_SCRIPTS:
        for name in ("other_vlm", "emb_shape", "no_emb", "other_pipeline", "emb_dim", "fingerprint"):
            add(script, f"positives={name}", "--preload-positives", f"{{inputs}}/pos_{name}.npz", *TINY)
    add(ABLATIONS[0], "positives=fingerprint", "--preload-positives", "{inputs}/pos_fingerprint.npz", *TINY)
    return cases


CASES = build_cases()


def rewrite_npz(path: Path, **changes) -> Path:
    with np.load(path) as f:
        data = {k: f[k] for k in f.files}
    data.update(changes)
    with open(path, "wb") as f:
        np.savez(f, **data)
    return path


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> Path:
    """Every input file of the cases, made once."""
    import torch

    from fudrl_utils.weights import tiny_clip

    d = tmp_path_factory.mktemp("inputs")
    (d / "a_file").write_text("a file, not a folder\n")
    (d / "a_folder").mkdir()
    (d / "text.txt").write_text("not a torch file, not an npz\n")
    read_only = d / "read_only"
    read_only.mkdir()
    read_only.chmod(0o500)
    write_positives(d / "existing.npz")

    # --resume: a folder whose checkpoint.pt is not one, and a checkpoint of another script
    (d / "bad_checkpoint_run").mkdir()
    (d / "bad_checkpoint_run" / "checkpoint.pt").write_text("truncated\n")
    (d / "baseline_checkpoint_run").mkdir()
    torch.save({"script": "sac_baseline", "args": {}}, d / "baseline_checkpoint_run" / "checkpoint.pt")

    # VLM checkpoints: tiny_clip's weights, whole and spoiled
    with torch.random.fork_rng():
        torch.manual_seed(0)
        sd = tiny_clip().state_dict()
    torch.save(sd, d / "ck_good.pt")
    torch.save({"liv": [1, 2]}, d / "ck_liv_list.pt")
    torch.save({}, d / "ck_empty.pt")
    torch.save(torch.zeros(3), d / "ck_tensor.pt")
    spoiled = {
        "bn": ("visual.layer1.0.bn1.weight", lambda t: torch.zeros(t.shape[0] + 1)),  # strict load refuses it
        "grid": ("visual.attnpool.positional_embedding", lambda t: torch.zeros(37, t.shape[1])),  # a 6x6 grid: 192 px
        "context": ("positional_embedding", lambda t: torch.zeros(10, t.shape[1])),  # 10 tokens, not CLIP's 77
        "vocab": ("token_embedding.weight", lambda t: torch.zeros(100, t.shape[1])),  # 100 tokens, not 49,408
    }
    for what, (key, spoil) in spoiled.items():
        torch.save({**sd, key: spoil(sd[key])}, d / f"ck_shape_{what}.pt")
    torch.save({k: v for k, v in sd.items() if k != "visual.layer1.0.bn1.bias"}, d / "ck_missing_key.pt")

    # positives files: two episodes (one successful) unless said otherwise
    pos = lambda name, **kw: write_positives(d / f"pos_{name}.npz", **kw)  # noqa: E731
    pos("two_successes", successes=(True, True))
    (d / "pos_not_npz.npz").write_text("not an npz\n")
    pos("foreign_format", meta_update={"format": "other-format/1"})
    with open(d / "pos_missing_keys.npz", "wb") as f:
        np.savez(f, meta=json.dumps({"format": "fudrl-positives/1"}), obs=np.zeros((500, 39), np.float32))
    rewrite_npz(pos("meta_not_dict"), meta=np.array(json.dumps([1, 2])))
    pos("other_task", task="drawer-open")
    pos("other_seed", seed=1)
    pos("other_vlm", vlm="random:RN50", emb_dim=64)
    rewrite_npz(pos("ends_disagree"), episode_ends=np.array([500, 900], np.int64))
    rewrite_npz(pos("ends_not_500", steps=400), episode_ends=np.array([400, 800], np.int64))
    rewrite_npz(pos("ends_2d"), episode_ends=np.array([[500], [1000]], np.int64))
    pos("too_few_for_num_preload", successes=(True, False, True))  # 2 successful episodes, --num-preload 5
    rewrite_npz(pos("emb_shape", emb_dim=64), emb=np.zeros((1000, 32), np.float16))
    path = pos("no_emb", emb_dim=64)
    with np.load(path) as f:
        data = {k: f[k] for k in f.files if k not in ("emb", "reset_emb")}
    with open(path, "wb") as f:
        np.savez(f, **data)
    pos("other_pipeline", emb_dim=64, meta_update={"image": {**PIPELINE, "crop": [0, 192]}})
    pos("emb_dim", emb_dim=8, meta_update={"image": PIPELINE})  # random:tiny embeds in 64-d
    pos("fingerprint", emb_dim=64, meta_update={"vlm_fingerprint": "0" * 16, "image": PIPELINE})
    yield d
    read_only.chmod(0o700)


def tree(*roots) -> dict:
    """Every file and folder under the roots, with its size and modification time."""
    out = {}
    for root in roots:
        for p in [Path(root), *Path(root).rglob("*")] if Path(root).exists() else []:
            st = p.lstat()
            out[str(p)] = (p.is_dir(), st.st_size, st.st_mtime_ns)
    return out


def start(script: str, args: list, cwd: Path, timeout: float = 120) -> tuple:
    t0 = time.time()
    proc = subprocess.run([sys.executable, str(ROOT / script), *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, timeout=timeout, env=SUBPROCESS_ENV)  # fmt: skip
    return proc, time.time() - t0


def writable_as_read_only(inputs: Path) -> bool:
    return os.access(inputs / "read_only", os.W_OK)  # root: chmod 0o500 does not stop it


@dataclass
class Probe:
    proc: subprocess.CompletedProcess
    seconds: float
    out: Path
    wrote: list  # paths made, changed or removed by the failed start


def probe(case: Case, inputs: Path, folder: Path) -> Probe:
    """Start the case in `folder` (its working folder and --output-dir inside) and see what it left."""
    args = [a.format(inputs=inputs) for a in case.args]
    out = folder / "runs"
    if "--output-dir" not in args:
        args += ["--output-dir", str(out)]
    cwd = folder / "cwd"
    cwd.mkdir(parents=True)
    before = tree(folder, inputs)
    proc, seconds = start(case.script, args, cwd)
    after = tree(folder, inputs)
    wrote = sorted(k for k in before.keys() | after.keys() if before.get(k) != after.get(k))
    return Probe(proc, seconds, out, wrote)


@pytest.fixture(scope="module")
def probes(request, inputs, tmp_path_factory):
    """Every collected case of this module, started two at a time as soon as the module begins."""
    wanted = []
    for item in request.session.items:
        params = getattr(getattr(item, "callspec", None), "params", {})
        if getattr(item, "module", None) is request.module and "case" in params:
            wanted.append(params["case"])
    root = tmp_path_factory.mktemp("cases")
    skip_read_only = writable_as_read_only(inputs)
    pool = ThreadPoolExecutor(max_workers=2)
    futures = {c.id: pool.submit(probe, c, inputs, root / c.id.replace("*", "^"))
               for c in wanted if not ("read_only" in c.name and skip_read_only)}  # fmt: skip
    yield futures
    pool.shutdown(wait=True, cancel_futures=True)


def param(case: Case):
    marks = [pytest.mark.xfail(strict=True, reason=case.xfail)] if case.xfail else []
    if case.name == "track_without_wandb":
        import importlib.util

        if importlib.util.find_spec("wandb") is not None:
            marks = [pytest.mark.skip(reason="wandb is installed here: --track is not a bad input")]
    return pytest.param(case, id=case.id, marks=marks)


@pytest.mark.parametrize("case", [param(c) for c in CASES])
def test_bad_input_fails_in_one_line_and_writes_nothing(case: Case, inputs: Path, probes: dict):
    if "read_only" in case.name and writable_as_read_only(inputs):
        pytest.skip("a chmod 0o500 folder is writable here (root): the file-as-a-folder cases cover this")
    p = probes[case.id].result()
    proc = p.proc
    text = proc.stdout + proc.stderr
    assert "Traceback" not in text and "Exception ignored" not in text, text[-3000:]
    assert proc.returncode == 2, text[-3000:]
    if case.choice:
        assert "invalid choice" in proc.stderr.lower(), proc.stderr
    else:
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    assert not p.out.exists(), f"the failed start made {p.out}"
    assert p.wrote == [], f"the failed start wrote or changed {p.wrote}"
    assert p.seconds < 60, f"took {p.seconds:.0f} s"


@pytest.mark.parametrize("count", [len(CASES)], ids=[f"{len(CASES)}_cases_{sum(bool(c.xfail) for c in CASES)}_xfail"])
def test_case_count(count):
    assert count == EXPECTED_CASES and sum(bool(c.xfail) for c in CASES) == EXPECTED_XFAIL
    assert len({c.id for c in CASES}) == len(CASES), "two cases share an id"


# ---------------------------------------------------------------------------------------------------------------
# What the failing cases must not break: the valid neighbours


@pytest.fixture(scope="module")
def overwrite_runs(tmp_path_factory):
    """A short run per VLM script with --save-positives on an existing file and --overwrite (it saves nothing)."""
    made = {}

    def get(script: str):
        if script not in made:
            d = tmp_path_factory.mktemp(Path(script).stem)
            target = write_positives(d / "positives.npz")
            old = target.read_bytes()
            proc, _ = start(script, [*TINY, "--save-positives", target, "--overwrite", "--total-timesteps", 3,
                                     "--learning-starts", 1, "--no-cuda", "--output-dir", d / "runs"], cwd=d, timeout=300)  # fmt: skip
            made[script] = (proc, d, target, old)
        return made[script]

    return get


@pytest.mark.parametrize("script", VLM_SCRIPTS)
def test_overwrite_accepts_an_existing_save_positives_file(script, overwrite_runs):
    proc, d, target, _ = overwrite_runs(script)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "done: " in proc.stdout
    (run_dir,) = (d / "runs").iterdir()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["args"]["save_positives"] == str(target) and summary["positives_saved"] == 0


def test_overwrite_replaces_the_old_file_even_when_nothing_is_saved(overwrite_runs):
    proc, _, target, old = overwrite_runs("sac_furl.py")
    assert proc.returncode == 0
    assert not target.exists() or target.read_bytes() != old, "the old positives file is still there, unchanged"


def test_two_runs_started_in_the_same_second_get_two_folders(tmp_path):
    from fudrl_utils import checks

    name = "door-open__sac_fudrl__0__1700000000"
    first, second = checks.make_run_dir(str(tmp_path), name), checks.make_run_dir(str(tmp_path), name)
    assert first != second and first.is_dir() and second.is_dir()
    assert (first.name, second.name) == (name, f"{name}_1")

    # and at once, from several threads: every caller gets its own folder
    made, barrier = [], threading.Barrier(8)

    def make():
        barrier.wait()
        made.append(checks.make_run_dir(str(tmp_path / "together"), name))

    threads = [threading.Thread(target=make) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(set(made)) == 8 and all(p.is_dir() for p in made)
    assert sorted(p.name for p in (tmp_path / "together").iterdir()) == sorted(p.name for p in made)
