"""VLM loading (fudrl_utils.weights, and the scripts' VLM / load_vlm, shared by sac_furl.py, sac_fudrl.py and the
ablations): LIV's checkpoint layout, the image pipeline (resize, autocast dtype), the random VLMs, and the clear
errors when weights cannot be had.

LIV's model.pt is OpenAI's CLIP RN50 in OpenAI's `clip/model.py` layout, wrapped as {"liv": DataParallel state dict,
CLIP under `module.model.`}. The tests build small random models with OpenAI's own model code (PyPI package
clip-anytorch; its `clip/__init__.py` imports pkg_resources, so `clip/model.py` is loaded on its own), wrap them the
same way and check that the script's loader gives the same embeddings as the model they came from.
"""
import importlib.machinery
import socket
import threading

import numpy as np
import pytest
import torch

import sac_furl as sf
from conftest import load_script, run_script, start_process
from fudrl_utils import hardware, weights

CPU = torch.device("cpu")
TEXTS = ["open a door with a revolving joint", "closed door with a revolving joint"]
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


def openai_clip_module():
    return load_script(importlib.machinery.PathFinder.find_spec("clip").submodule_search_locations[0] + "/model.py")


OPENAI_ARCHS = {
    # LIV's family (ModifiedResNet image tower), as small as it goes
    "resnet": dict(vision_layers=(1, 1, 1, 1), vision_width=8, vision_patch_size=None),
    # a one-layer ViT with 32-px patches: the other branch of the loader
    "vit": dict(vision_layers=1, vision_width=64, vision_patch_size=32),
}


def openai_clip(arch: str, seed: int = 0):
    """A random OpenAI-layout CLIP, float32, eval mode. Noise on every weight, so that none stays at OpenAI's zero
    init (the last BatchNorm of each residual block) and every key of the checkpoint matters."""
    torch.manual_seed(seed)
    model = openai_clip_module().CLIP(
        embed_dim=64, image_resolution=224, context_length=77, vocab_size=49408,
        transformer_width=64, transformer_heads=1, transformer_layers=1, **OPENAI_ARCHS[arch],
    )  # fmt: skip
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return model.float().eval()


def save_liv_layout(model, path):
    """The wrapping of LIV's model.pt: DataParallel prefix `module.`, CLIP as `.model`, plus LIV's own parameters."""
    sd = {"module.model." + k: v for k, v in model.state_dict().items()}
    sd["module.some_other_param"] = torch.randn(4)  # not CLIP's: must be dropped
    torch.save({"liv": sd}, path)
    return path


def preprocessed_images(n: int = 2):
    torch.manual_seed(1)
    return torch.randn(n, 3, 224, 224)


@pytest.mark.parametrize("arch", list(OPENAI_ARCHS))
def test_liv_checkpoint_gives_the_same_embeddings(arch, tmp_path):
    import open_clip

    reference = openai_clip(arch)
    vlm = sf.load_vlm("liv", str(save_liv_layout(reference, tmp_path / "model.pt")), 0, CPU)
    assert vlm.dim == 64 and vlm.id == "liv"

    x = preprocessed_images()
    with torch.no_grad():
        want_images = reference.encode_image(x)
        want_texts = reference.encode_text(open_clip.tokenize(TEXTS))
        got_images = vlm.model.encode_image(x)
    got_texts = vlm.encode_texts(TEXTS)
    assert got_images.shape == (2, 64) and got_texts.shape == (2, 64)
    assert (got_images - want_images).abs().max().item() < 1e-5
    assert (got_texts - want_texts).abs().max().item() < 1e-5
    # the inputs really differ, by more than the tolerance
    assert (want_texts[0] - want_texts[1]).abs().max() > 1e-3 and (want_images[0] - want_images[1]).abs().max() > 1e-4


def test_liv_checkpoint_preprocessing_of_a_flat_frame(tmp_path):
    # A frame of one colour stays that colour through the resize 192 -> 224, so the VLM's input is, per channel,
    # (value / 255 - CLIP mean) / CLIP std, a tensor the reference model can be given directly. (The ViT, whose
    # random image embeddings depend on their input much more than the small ResNet's.)
    reference = openai_clip("vit")
    vlm = sf.load_vlm("liv", str(save_liv_layout(reference, tmp_path / "model.pt")), 0, CPU, dtype="float32")

    def normalised(rgb):
        x = (torch.tensor(rgb / 255.0) - torch.tensor(CLIP_MEAN)) / torch.tensor(CLIP_STD)
        return x.float().view(1, 3, 1, 1).expand(1, 3, 224, 224)

    rgb = np.array([200, 30, 90], dtype=np.uint8)
    frames = np.broadcast_to(rgb, (1, 192, 192, 3)).copy()
    with torch.no_grad():
        want = reference.encode_image(normalised(rgb))
        want_if_bgr = reference.encode_image(normalised(rgb[::-1].copy()))
    got = vlm.encode_images(frames)
    assert got.shape == (1, 64) and got.dtype == torch.float32
    assert (got - want).abs().max().item() < 1e-4
    assert (got - want_if_bgr).abs().max().item() > 1e-2  # RGB, not BGR, would be told apart


def random_frames(n: int = 2, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, 192, 192, 3), dtype=np.uint8)


def reference_input(frames: np.ndarray, interpolation, size: int = 224) -> torch.Tensor:
    """The frames as the image tower must get them, through torchvision's own transforms: uint8 RGB -> [0, 1], Resize
    to `size` on a tensor (antialiased, as LIV's `transforms.Resize(224)`), clipped to [0, 1] (the pixel range that
    PIL-based pipelines round to), then CLIP's mean / std."""
    from torchvision import transforms

    x = torch.tensor(frames).permute(0, 3, 1, 2).float() / 255
    x = transforms.Resize(size, interpolation=interpolation, antialias=True)(x).clamp(0, 1)
    return transforms.Normalize(CLIP_MEAN, CLIP_STD)(x)


def test_liv_resize_is_torchvisions_bilinear_resize_of_a_tensor(tmp_path):
    from torchvision.transforms import InterpolationMode

    reference = openai_clip("vit")
    vlm = sf.load_vlm("liv", str(save_liv_layout(reference, tmp_path / "model.pt")), 0, CPU, dtype="float32")
    assert vlm.resize == "bilinear" and vlm.image_size == (224, 224)
    frames = random_frames()  # noise: every interpolation gives another picture
    with torch.no_grad():
        want = reference.encode_image(reference_input(frames, InterpolationMode.BILINEAR))
        if_bicubic = reference.encode_image(reference_input(frames, InterpolationMode.BICUBIC))
    got = vlm.encode_images(frames)
    assert (got - want).abs().max().item() < 1e-4
    assert (got - if_bicubic).abs().max().item() > 1e-3  # a bicubic resize would be told apart


def test_random_vlms_resize_bilinearly():
    assert sf.load_vlm("random:tiny", None, 0, CPU).resize == "bilinear"


def fake_open_clip_model(interpolation):
    """What open_clip.create_model returns, small: a CLIP whose image tower carries open_clip's preprocess config (the
    tiny tower's 64x64 input)."""
    model = weights.tiny_clip()
    if interpolation is not None:
        model.visual.preprocess_cfg = {"size": (64, 64), "mode": "RGB", "mean": CLIP_MEAN, "std": CLIP_STD,
                                       "interpolation": interpolation, "resize_mode": "shortest", "fill_color": 0}  # fmt: skip
    return model


@pytest.mark.parametrize("interpolation, want", [("bicubic", "bicubic"), ("bilinear", "bilinear"), (None, "bicubic")])
def test_openclip_uses_open_clips_own_interpolation(interpolation, want, monkeypatch, tmp_path):
    """`openclip:MODEL` with a local state dict: the weights of the file, and the resize open_clip configures for the
    model (bicubic when it says nothing, open_clip's default). open_clip.create_model is replaced by a small CLIP so
    the test needs neither RN50's 100 MB nor the network."""
    import open_clip
    from torchvision.transforms import InterpolationMode

    torch.manual_seed(5)
    source = weights.tiny_clip().eval()
    path = tmp_path / "state_dict.pt"
    torch.save(source.state_dict(), path)
    made = []

    def create_model(name, pretrained=None, **kwargs):
        made.append((name, pretrained))
        torch.manual_seed(6)  # other random weights, which the file's must replace
        return fake_open_clip_model(interpolation)

    monkeypatch.setattr(open_clip, "create_model", create_model)
    vlm = sf.load_vlm("openclip:RN50", str(path), 0, CPU, dtype="float32")
    assert made == [("RN50", None)]  # built without any download
    assert vlm.resize == want and vlm.id == "openclip:RN50"
    frames = random_frames()
    with torch.no_grad():
        expected = source.encode_image(reference_input(frames, InterpolationMode(want), size=64))
    assert (vlm.encode_images(frames) - expected).abs().max().item() < 1e-4


# ---------------------------------------------------------------------------------------------------------------
# --vlm-dtype: the image tower under autocast; the weights, the text side and the returned embeddings stay float32


def test_image_tower_dtype_is_a_choice_of_load_vlm():
    for dtype in ("float32", "bfloat16", "float16"):
        assert sf.load_vlm("random:tiny", None, 0, CPU, dtype=dtype).dtype == getattr(torch, dtype)


@pytest.mark.parametrize("dtype", ["bfloat16", "float16"])
def test_half_precision_embeddings_agree_with_float32(dtype):
    frames = random_frames(4)
    full = sf.load_vlm("random:tiny", None, 0, CPU, dtype="float32")
    half = sf.load_vlm("random:tiny", None, 0, CPU, dtype=dtype)
    want = full.encode_images(frames)
    try:
        got = half.encode_images(frames)
    except RuntimeError as e:  # float16 autocast needs kernels a CPU build may lack
        pytest.skip(f"{dtype} autocast on this CPU: {e}")
    assert got.dtype == torch.float32 and got.shape == want.shape == (4, 64)
    assert all(p.dtype == torch.float32 for p in half.model.parameters())  # the weights stay float32
    cosine = torch.nn.functional.cosine_similarity(got, want, dim=-1)
    assert cosine.min().item() > 0.99
    assert not torch.equal(got, want)  # the tower really ran in half precision
    assert torch.equal(half.encode_texts(TEXTS), full.encode_texts(TEXTS))  # text embeddings: float32, once a run


@pytest.mark.parametrize("native_bf16, want", [(True, torch.bfloat16), (False, torch.float32)])
def test_auto_dtype_on_the_cpu(native_bf16, want, monkeypatch):
    """auto: float16 on CUDA; on a CPU, bfloat16 where it is native (AVX512-BF16 or AMX), float32 elsewhere."""
    monkeypatch.setattr(hardware, "cpu_has_bf16", lambda: native_bf16)
    assert sf.load_vlm("random:tiny", None, 0, CPU).dtype == want  # dtype="auto" is the default
    assert sf.load_vlm("random:tiny", None, 0, CPU, dtype="auto").dtype == want
    assert sf.load_vlm("random:tiny", None, 0, CPU, dtype="float32").dtype == torch.float32  # a choice is kept


def test_vlm_dtype_default_of_the_scripts_is_auto():
    assert sf.Args().vlm_dtype == "auto"


def test_checkpoint_without_clip_weights_is_a_one_line_error(tmp_path, capsys):
    path = tmp_path / "not_clip.pt"
    torch.save({"foo": torch.zeros(3)}, path)
    with pytest.raises(SystemExit, match="--vlm-checkpoint") as exc:
        sf.load_vlm("liv", str(path), 0, CPU)
    assert exc.value.code == 2
    assert capsys.readouterr().err.splitlines() == [f"error: {exc.value}"]


def test_unreadable_checkpoint_is_a_clear_one_line_error(tmp_path, capsys):
    path = tmp_path / "model.pt"
    path.write_text("<html>not a torch file</html>")  # say, an error page saved in place of the weights
    with pytest.raises(SystemExit, match="^--vlm-checkpoint: cannot read .*model.pt") as exc:
        sf.load_vlm("liv", str(path), 0, CPU)
    assert exc.value.code == 2 and "\n" not in str(exc.value)
    assert capsys.readouterr().err.splitlines() == [f"error: {exc.value}"]


# ---------------------------------------------------------------------------------------------------------------
# No weights, no network: one clear line, in seconds


def offline_env(tmp_path, **extra):
    return {"HF_HUB_OFFLINE": "1", "HF_HOME": str(tmp_path / "hf_home"), **extra}


@pytest.fixture(scope="module")
def weightless_starts(tmp_path_factory):
    """sac_furl.py started three ways that cannot get weights, each in a fresh interpreter as a user starts it, all
    three at once (each is seconds of imports, so the tests below wait for the slowest of them, not for their sum):
    {case: (its ScriptProcess, its output dir)}, and the connections made to a stand-in hub under "reached".
    - "offline": LIV offline by flag, the hub's address a socket of the test's that counts the connections made to it
      (each closed at once, so that a client that calls fails fast);
    - "unreachable": LIV not offline by flag, but the hub's address refuses connections (port 9): the quick probe;
    - "openclip": open_clip weights, offline."""
    hub, reached = socket.create_server(("127.0.0.1", 0)), []

    def answer():
        while True:
            try:
                connection, _ = hub.accept()
            except OSError:  # closed at the end of the module
                return
            reached.append(1)
            connection.close()

    threading.Thread(target=answer, daemon=True).start()
    root = tmp_path_factory.mktemp("weightless")
    cases = {
        "offline": ((), offline_env(root / "offline", HF_ENDPOINT=f"http://127.0.0.1:{hub.getsockname()[1]}")),
        "unreachable": ((), {"HF_HOME": str(root / "unreachable" / "hf_home"), "HF_ENDPOINT": "http://127.0.0.1:9",
                             "HF_HUB_OFFLINE": "0"}),
        "openclip": (("--vlm", "openclip:ViT-B-32:laion2b_s34b_b79k"), offline_env(root / "openclip")),
    }  # fmt: skip
    starts = {}
    for case, (flags, env) in cases.items():
        out = root / case / "runs"
        starts[case] = (start_process("sac_furl.py", "--task", "door-open", *flags, "--output-dir", out, fresh=True,
                                      env=env), out)  # fmt: skip
    yield {**starts, "reached": reached}
    for process, _ in starts.values():
        process.kill()  # a start whose test did not run or failed before its end (one that ended is left alone)
    hub.close()


def weightless_error(weightless_starts, case: str) -> str:
    """The one stderr line of the case's start, which failed and printed no traceback."""
    process, _ = weightless_starts[case]
    proc = process.completed(timeout=60)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode != 0 and len(lines) == 1, proc.stderr
    assert lines[0].startswith("error: ") and "Traceback" not in proc.stdout + proc.stderr
    return lines[0]


@pytest.mark.slow
def test_liv_without_checkpoint_offline_is_one_clear_line(weightless_starts):
    """Offline: one line, no attempt to reach the hub, seconds of CPU (mostly imports), and no run folder."""
    line = weightless_error(weightless_starts, "offline")
    assert "--vlm-checkpoint" in line and "random:tiny" in line
    assert not weightless_starts["reached"], f"an offline start tried the hub {len(weightless_starts['reached'])} times"
    process, out = weightless_starts["offline"]
    assert process.cpu_seconds < 30  # CPU-s, whatever the machine's load: imports, not a download or a model build
    assert not out.exists()  # nothing written for a run that cannot start


@pytest.mark.slow
def test_liv_without_checkpoint_unreachable_hub_is_one_clear_line(weightless_starts):
    line = weightless_error(weightless_starts, "unreachable")
    assert "not reachable" in line and "--vlm-checkpoint" in line and "random:tiny" in line


@pytest.mark.slow
def test_openclip_without_network_is_one_clear_line(weightless_starts):
    line = weightless_error(weightless_starts, "openclip")
    assert "--vlm-checkpoint" in line and "random:tiny" in line


# ---------------------------------------------------------------------------------------------------------------
# Random VLMs


def test_random_tiny_warns_loudly(capsys):
    vlm = sf.load_vlm("random:tiny", None, 0, CPU)
    out = capsys.readouterr().out
    assert "WARNING" in out and "RANDOM WEIGHTS" in out and "random:tiny" in out
    assert vlm.dim == 64


def test_random_vlm_is_the_same_for_the_same_seed():
    frames = np.random.default_rng(0).integers(0, 256, (2, 192, 192, 3), dtype=np.uint8)
    a, b, c = (sf.load_vlm("random:tiny", None, seed, CPU) for seed in (0, 0, 1))
    assert torch.equal(a.encode_images(frames), b.encode_images(frames))
    assert torch.equal(a.encode_texts(TEXTS), b.encode_texts(TEXTS))
    assert not torch.allclose(a.encode_texts(TEXTS), c.encode_texts(TEXTS))


def test_random_vlm_leaves_the_global_rng_alone():
    torch.manual_seed(123)
    want = torch.rand(3)
    torch.manual_seed(123)
    sf.load_vlm("random:tiny", None, 7, CPU)
    assert torch.equal(torch.rand(3), want)


# ---------------------------------------------------------------------------------------------------------------
# Bad --vlm arguments: one line, before anything is built or written


def check_fails(tmp_path, message, **fields):
    args = sf.Args(output_dir=str(tmp_path / "runs"), **fields)
    with pytest.raises(SystemExit, match=message) as exc:
        sf.main(args)
    assert exc.value.code == 2 and "\n" not in str(exc.value)
    assert not (tmp_path / "runs").exists()


def test_unknown_vlm_is_one_line(tmp_path):
    check_fails(tmp_path, "unknown --vlm 'foo'.*random:tiny", vlm="foo")
    check_fails(tmp_path, "unknown --vlm 'openclip:'", vlm="openclip:")


def test_random_vlm_takes_no_checkpoint(tmp_path):
    ckpt = tmp_path / "x.pt"
    ckpt.write_bytes(b"")
    check_fails(tmp_path, "takes no --vlm-checkpoint", vlm="random:tiny", vlm_checkpoint=str(ckpt))
    check_fails(tmp_path, "no such file", vlm="random:tiny", vlm_checkpoint=str(tmp_path / "missing.pt"))


@pytest.mark.slow
def test_bad_vlm_on_the_command_line_is_one_line(tmp_path):
    proc = run_script("sac_furl.py", "--vlm", "foo", "--output-dir", tmp_path / "runs", check=False, timeout=60)
    assert proc.returncode != 0
    assert proc.stderr.strip().splitlines() == [
        "error: unknown --vlm 'foo'; use liv, openclip:MODEL:PRETRAINED, random:tiny or random:RN50"
    ]


# ---------------------------------------------------------------------------------------------------------------
# The image tower's fast path: channels_last under autocast, and on a CPU the one-frame tower traced and frozen


def plain_tower_input(vlm, frames):
    """The tower's input, computed here as the docstring of encode_images says (resize, clamp, mean/std)."""
    x = torch.as_tensor(frames).permute(0, 3, 1, 2).float() / 255
    x = torch.nn.functional.interpolate(x, size=vlm.image_size, mode=vlm.resize, align_corners=False,
                                        antialias=True).clamp(0, 1)
    return (x - vlm.mean) / vlm.std


def eager_embeddings(vlm, frames):
    with torch.no_grad():
        return vlm.model.encode_image(plain_tower_input(vlm, frames))


def test_float32_batches_are_the_model_as_built():
    """--vlm-dtype float32: a batch runs open_clip's own encode_image of the preprocessed frames, bit for bit, and the
    model's tower is left as built (NCHW weights: the traced one-frame tower works on its own copy)."""
    frames = random_frames(2)
    vlm = sf.load_vlm("random:tiny", None, 0, CPU, dtype="float32")
    assert torch.equal(vlm.encode_images(frames), eager_embeddings(vlm, frames))
    assert vlm.tower.eager is vlm.model.visual
    assert all(p.is_contiguous() for p in vlm.model.visual.parameters())


@pytest.mark.parametrize("name", ["random:tiny", pytest.param("random:RN50", marks=pytest.mark.slow)])
def test_float32_cpu_frame_tower_agrees_with_the_eager_tower(name):
    """On a CPU the float32 one-frame tower is traced, frozen and fused (another kernel order, the same function):
    one frame and a batch within cosine 0.99999 of open_clip's eager tower, max abs difference at float32 rounding
    (measured: 3e-8 on RN50); it really is another graph, not the eager module."""
    frames = random_frames(3)
    vlm = sf.load_vlm(name, None, 0, CPU, dtype="float32")
    assert isinstance(vlm.tower.frame, torch.jit.ScriptModule) and vlm.tower.build_seconds > 0
    want = eager_embeddings(vlm, frames)
    one = torch.cat([vlm.encode_images(frames[i : i + 1]) for i in range(3)])
    batch = vlm.encode_images(frames)
    for got in (one, batch):
        assert got.dtype == torch.float32 and got.shape == want.shape
        assert torch.nn.functional.cosine_similarity(got, want, dim=-1).min().item() >= 0.99999
        diff = (got - want).abs().max().item()
        print(f"{name}: max abs difference to the eager tower {diff:.1e} (embeddings up to {want.abs().max():.2f})")
        assert diff <= 1e-5 * want.abs().max().item()


def onednn_fusion_groups(vlm, frames) -> list:
    vlm.encode_images(frames)
    return torch.jit.last_executed_optimized_graph().findAllNodes("prim::oneDNNFusionGroup")


def test_float32_cpu_frame_tower_is_run_fused_by_onednn_graph():
    """In float32, on every x86 CPU, the one-frame ResNet tower is executed by oneDNN Graph from the very first frame
    (load_vlm pays the executor's profiling call and the fusion), and TorchScript's global switch is left as it was."""
    vlm = sf.load_vlm("random:tiny", None, 0, CPU, dtype="float32")
    assert vlm.tower.fused and not torch.jit.onednn_fusion_enabled()
    assert onednn_fusion_groups(vlm, random_frames(1))


@pytest.mark.skipif(not hardware.cpu_has_bf16(), reason="this CPU has no native bfloat16 (or ONEDNN_MAX_CPU_ISA caps "
                    "it): oneDNN builds no bfloat16 fusion groups here; the bfloat16 tower is traced, not fused")
def test_bfloat16_cpu_frame_tower_is_run_fused_on_a_cpu_with_native_bf16():
    vlm = sf.load_vlm("random:tiny", None, 0, CPU, dtype="bfloat16")
    assert vlm.tower.fused and not torch.jit.onednn_fusion_enabled()
    assert onednn_fusion_groups(vlm, random_frames(1))


def test_bfloat16_without_native_bf16_is_traced_not_fused_and_said(monkeypatch, capsys):
    """The path a CPU without native bfloat16 takes when bfloat16 is asked for: no fusion attempted, and one line at
    start that it is emulated and slower than float32, pointing at auto."""
    monkeypatch.setattr(hardware, "cpu_has_bf16", lambda: False)
    vlm = sf.load_vlm("random:tiny", None, 0, CPU, dtype="bfloat16")
    assert not vlm.tower.fused and isinstance(vlm.tower.frame, torch.jit.ScriptModule)
    lines = [line for line in capsys.readouterr().out.splitlines() if "emulated" in line]
    assert len(lines) == 1 and "slower than in float32" in lines[0] and "--vlm-dtype auto" in lines[0]
    assert not onednn_fusion_groups(vlm, random_frames(1))


@pytest.mark.parametrize("cap, native", [("AVX2", False), ("avx512_core", False), ("AVX512_CORE_BF16", None),
                                         ("", None)])
def test_native_bf16_honours_onednns_isa_cap(cap, native, monkeypatch):
    """ONEDNN_MAX_CPU_ISA below AVX512_CORE_BF16 takes native bfloat16 away from oneDNN, so the code's question says
    no; a cap at or above it (or none) leaves the CPU's own answer (its flags)."""
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", cap)
    flags = next(line for line in open("/proc/cpuinfo") if line.startswith("flags")).split()
    own = "avx512_bf16" in flags or "amx_bf16" in flags
    assert hardware.cpu_has_bf16() == (own if native is None else native)


# RN50 in emulated bfloat16 takes about 1.3 s a frame: where the CPU has no native bfloat16 the tiny tower checks that
# path (the one such a CPU takes only when bfloat16 is asked for) and RN50's is left to a CPU that has it
RN50_BF16 = pytest.param("random:RN50", marks=[pytest.mark.slow, pytest.mark.skipif(
    not hardware.cpu_has_bf16(), reason="no native bfloat16 here: RN50 emulated takes ~1.3 s a frame; tiny covers it")])


@pytest.mark.parametrize("name", ["random:tiny", RN50_BF16])
def test_fast_tower_agrees_with_float32_one_frame_and_a_batch(name):
    """bfloat16 on the CPU: one frame through the traced, frozen tower, a batch through the channels_last tower;
    both within cosine 0.999 of float32 (measured: 0.999995), and the weights stay float32."""
    frames = random_frames(3)
    full = sf.load_vlm(name, None, 0, CPU, dtype="float32")
    fast = sf.load_vlm(name, None, 0, CPU, dtype="bfloat16")
    assert isinstance(fast.tower.frame, torch.jit.ScriptModule) and fast.tower.build_seconds > 0
    want = full.encode_images(frames)
    one = torch.cat([fast.encode_images(frames[i : i + 1]) for i in range(3)])
    batch = fast.encode_images(frames)
    for got in (one, batch):
        assert got.dtype == torch.float32 and got.shape == want.shape
        assert torch.nn.functional.cosine_similarity(got, want, dim=-1).min().item() >= 0.999
        assert not torch.equal(got, want)  # it really ran in bfloat16
    torch.testing.assert_close(one, batch, rtol=0, atol=1e-2 * want.abs().max().item())  # two paths, one tower
    assert all(p.dtype == torch.float32 for p in fast.model.parameters())
