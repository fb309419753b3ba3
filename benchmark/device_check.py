"""The Python steps of benchmark/device_check.sh (run from there; each prints Markdown list items).

    python benchmark/device_check.py info --device cuda
    python benchmark/device_check.py check-run --runs DIR --exp-name NAME --learning-starts 1000
    python benchmark/device_check.py embeddings --device cuda --vlm random:RN50

info        versions (python, torch, CUDA, the packages the scripts import), the device, the git commit;
            fails when --device cuda finds no GPU or a package does not import
check-run   the newest run folder door-open__NAME__0__* of a smoke run: summary.json, episodes.csv, and
            TensorBoard `losses/` scalars logged after learning_starts (so updates ran); fails otherwise
embeddings  sac_fudrl.load_vlm(VLM, None, 0, device, dtype) for float32 and the low precision of the device
            (float16 on cuda, bfloat16 on cpu) on one batch of 8 random 192x192 frames: min cosine similarity
            and max abs difference of the two; fails below a cosine of MIN_COSINE or on a non-finite value
"""
import argparse
import csv
import importlib
import importlib.metadata
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))  # so that `import sac_fudrl` finds the repo's script

PACKAGES = {  # distribution -> module the scripts import
    "mujoco": "mujoco", "metaworld": "metaworld", "gymnasium": "gymnasium", "open_clip_torch": "open_clip",
    "tyro": "tyro", "tensorboard": "tensorboard", "numpy": "numpy",
}  # fmt: skip
MIN_COSINE = 0.99


def info(opts) -> int:
    failed = []
    print(f"- python: {sys.version.split()[0]} ({sys.executable})")
    try:
        import torch
    except ImportError as e:
        print(f"- torch: does not import ({e})")
        return 1
    cuda = f"CUDA {torch.version.cuda}, cuDNN {torch.backends.cudnn.version()}" if torch.version.cuda else "no CUDA"
    print(f"- torch: {torch.__version__} ({cuda}), {torch.get_num_threads()} CPU threads")
    if opts.device == "cuda":
        if torch.cuda.is_available():
            props = torch.cuda.get_device_properties(0)
            print(f"- torch.cuda device 0: {torch.cuda.get_device_name(0)}, {props.total_memory / 2**30:.1f} GiB, "
                  f"{props.multi_processor_count} SMs, compute capability {props.major}.{props.minor}")  # fmt: skip
        else:
            print("- torch.cuda.is_available(): False (--device cuda needs a GPU)")
            failed.append("cuda")
    for dist, module in PACKAGES.items():
        try:
            version = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            version = "not installed"
        try:
            where = Path(importlib.import_module(module).__file__).parent.parent
        except Exception as e:  # noqa: BLE001 (any import error is the finding)
            where = f"does not import: {type(e).__name__}: {e}"
            failed.append(dist)
        print(f"- {dist}: {version} ({where})")
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                                timeout=10).stdout.strip()  # fmt: skip
        dirty = subprocess.run(["git", "status", "--porcelain"], cwd=ROOT, capture_output=True, text=True,
                               timeout=10).stdout.strip()  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        commit, dirty = "", ""
    print(f"- git commit: {commit + (' (uncommitted changes)' if dirty else '') if commit else 'unknown (no git)'}")
    for var in ("MUJOCO_GL", "OMP_NUM_THREADS", "PYTHONPATH"):
        print(f"- {var}={os.environ.get(var, '')}")
    if failed:
        print(f"- FAILED: {', '.join(failed)}")
    return 1 if failed else 0


def unix_time(run_dir: Path) -> int:
    suffix = run_dir.name.rsplit("__", 1)[-1]
    return int(suffix) if suffix.isdigit() else 0


def check_run(opts) -> int:
    runs = sorted(Path(opts.runs).glob(f"{opts.task}__{opts.exp_name}__{opts.seed}__*"), key=unix_time)
    if not runs:
        print(f"- no run folder {opts.task}__{opts.exp_name}__{opts.seed}__* under {opts.runs}")
        return 1
    run = runs[-1]
    print(f"- run folder: {run}")
    summary = json.loads((run / "summary.json").read_text()) if (run / "summary.json").is_file() else None
    rows = list(csv.DictReader(open(run / "episodes.csv"))) if (run / "episodes.csv").is_file() else []
    sps = f", SPS {summary['sps']:.1f}" if summary and isinstance(summary.get("sps"), (int, float)) else ""
    print(f"- summary.json: {'written' + sps if summary else 'MISSING'}; episodes.csv: {len(rows)} finished episode(s)")

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run))
    acc.Reload()
    tags = [t for t in acc.Tags()["scalars"] if t.startswith("losses/")]
    steps = sorted({s.step for t in tags for s in acc.Scalars(t)})
    crossed = bool(steps) and max(steps) > opts.learning_starts
    print(f"- TensorBoard losses/: {len(tags)} tags ({', '.join(t[len('losses/'):] for t in tags[:6])}"
          f"{', ...' if len(tags) > 6 else ''}) logged at steps {steps}")  # fmt: skip
    verdict = "crossed learning_starts" if crossed else "did NOT cross learning_starts"
    print(f"- {verdict} ({opts.learning_starts}): updates {'ran' if crossed else 'were not logged'}")
    return 0 if summary is not None and rows and crossed else 1


def embeddings(opts) -> int:
    import numpy as np
    import torch
    import torch.nn.functional as F

    import sac_fudrl

    device = torch.device(opts.device)
    low = "float16" if device.type == "cuda" else "bfloat16"
    frames = np.random.default_rng(0).integers(0, 256, (8, 192, 192, 3), dtype=np.uint8)
    out = {}
    for dtype in ("float32", low):
        try:
            vlm = sac_fudrl.load_vlm(opts.vlm, None, 0, device, dtype)
            how = f"load_vlm(..., dtype={dtype!r})"
        except TypeError:  # a load_vlm without the dtype argument (scripts before --vlm-dtype): cast it here
            vlm = sac_fudrl.load_vlm(opts.vlm, None, 0, device)
            vlm.dtype = getattr(torch, dtype)
            vlm.model.to(vlm.dtype)
            how = f"load_vlm(...) without dtype, its model cast to {dtype} here"
        vlm.encode_images(frames[:1])  # warm-up (cuDNN's algorithm search)
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        out[dtype] = vlm.encode_images(frames).float()
        if device.type == "cuda":
            torch.cuda.synchronize()
        ms = 1000 * (time.perf_counter() - t0)
        print(f"- {dtype}: {how}: {tuple(out[dtype].shape)} embeddings of 8 frames in {ms:.1f} ms")
        del vlm
    a, b = out["float32"], out[low]
    cos = F.cosine_similarity(a, b, dim=1)
    diff = (a - b).abs().max().item()
    finite = bool(torch.isfinite(b).all())
    ok = finite and cos.min().item() >= MIN_COSINE
    print(f"- {opts.vlm} on {device.type}, {low} against float32: min cosine similarity {cos.min().item():.6f}, "
          f"max abs diff {diff:.4g} (max |float32| {a.abs().max().item():.4g}), all finite: {finite}")
    print(f"- agreement {'ok' if ok else 'TOO LOW'} (min cosine >= {MIN_COSINE} and finite)")
    return 0 if ok else 1


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)  # fmt: skip
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("info", help="versions and the device")
    p.add_argument("--device", choices=("cuda", "cpu"), default="cuda")
    p = sub.add_parser("check-run", help="did a smoke run finish and cross learning_starts?")
    p.add_argument("--runs", required=True, help="the smoke runs' --output-dir")
    p.add_argument("--exp-name", required=True)
    p.add_argument("--task", default="door-open")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--learning-starts", type=int, required=True)
    p = sub.add_parser("embeddings", help="low-precision VLM embeddings against float32")
    p.add_argument("--device", choices=("cuda", "cpu"), default="cuda")
    p.add_argument("--vlm", default="random:RN50")
    opts = parser.parse_args(argv)
    return {"info": info, "check-run": check_run, "embeddings": embeddings}[opts.cmd](opts)


if __name__ == "__main__":
    sys.exit(main())
