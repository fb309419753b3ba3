"""Behaviours of fudrl_utils.weights (the tiny CLIP's sizes, reading a checkpoint weights-only onto the CPU, the one
error line of a state dict that does not fit) and of fudrl_utils.tower (the traced one-frame tower) that mutation
testing (`make mutants`, setup.cfg) found unpinned, each worked out by hand in its docstring or the comments next to
it. (Loading end to end: test_vlm_loading.py; the rest of weights: test_weights.py, test_pinned_storage.py.)"""
import argparse
import re
import warnings

import pytest
import torch

from conftest import one_error_line
from fudrl_utils import tower, weights
from test_vlm_loading import OPENAI_ARCHS, openai_clip_module

CPU = torch.device("cpu")


# ---------------------------------------------------------------------------------------------------------------
# weights.tiny_clip


def test_tiny_clip_is_openais_resnet_clip_as_small_as_it_goes_on_64_pixel_images():
    """tiny_clip: the ResNet CLIP of OpenAI's layout with one block per stage and stem width 8 (the smallest tower of
    the family: test_vlm_loading's `resnet` architecture) on 64x64 images, a 1-layer 1-head text transformer of width
    64 over CLIP's 77 tokens and 49408-token vocabulary, 64-d embeddings: the same keys and shapes as OpenAI's own
    model code builds from those numbers; and open_clip's record of the tower's input size says 64x64."""
    model = weights.tiny_clip()
    openai = openai_clip_module().CLIP(
        embed_dim=64, image_resolution=64, context_length=77, vocab_size=49408,
        transformer_width=64, transformer_heads=1, transformer_layers=1, **OPENAI_ARCHS["resnet"],
    )  # fmt: skip
    want = {k: tuple(v.shape) for k, v in openai.state_dict().items()}
    assert {k: tuple(v.shape) for k, v in model.state_dict().items()} == want
    # by hand: one block in each of the four stages, a 3 -> 4 -> 4 -> 8 stem, 2x2 positions (+1) of 8 * 32 channels
    assert [len({k.split(".")[2] for k in want if k.startswith(f"visual.layer{b}.")}) for b in (1, 2, 3, 4)] == [1] * 4
    assert want["visual.conv1.weight"] == (4, 3, 3, 3) and want["visual.attnpool.positional_embedding"] == (5, 256)
    assert tuple(model.visual.image_size) == (64, 64)
    assert model.visual.preprocess_cfg["size"] == (64, 64)
    assert model.transformer.resblocks[0].attn.num_heads == 1  # the heads split no weight: not in the shapes
    from open_clip.transformer import QuickGELU

    assert isinstance(model.transformer.resblocks[0].mlp.gelu, QuickGELU)  # OpenAI's activation, as LIV's RN50


# ---------------------------------------------------------------------------------------------------------------
# weights.clip_state_dict, read_checkpoint, load_clip_weights


def test_clip_state_dict_without_a_path_names_an_empty_one(capsys):
    """clip_state_dict's path is only for its message: left out, the message shows it as ''."""
    with pytest.raises(SystemExit, match=r"^--vlm-checkpoint: '' holds no state dict \(found list\)$"):
        weights.clip_state_dict({"liv": [1, 2]})
    one_error_line(capsys.readouterr().err)


def test_a_checkpoint_written_on_a_gpu_is_read_onto_the_cpu(tmp_path, monkeypatch):
    """read_checkpoint maps every tensor to the CPU: a file whose tensors were saved from `cuda:0` (torch.save
    records each storage's device as its location tag; here the tag is set to 'cuda:0' while saving) loads with its
    tensors on the CPU, on a machine with or without CUDA."""
    import torch.serialization

    path = tmp_path / "model.pt"
    monkeypatch.setattr(torch.serialization, "location_tag", lambda storage: "cuda:0")
    torch.save({"liv": {"module.model.logit_scale": torch.tensor([4.6052])}}, path)
    monkeypatch.undo()
    checkpoint = weights.read_checkpoint(str(path))
    value = checkpoint["liv"]["module.model.logit_scale"]
    assert value.device == CPU and torch.equal(value, torch.tensor([4.6052]))


@pytest.mark.parametrize("force_no_weights_only", [False, True])
def test_a_checkpoint_holding_a_python_object_is_refused_by_the_weights_only_load(tmp_path, monkeypatch, capsys,
                                                                                  force_no_weights_only):
    """read_checkpoint loads weights-only, always: a model.pt that also holds an argparse.Namespace (a training
    script's args: a pickled Python object, which torch.load's weights-only unpickler does not build) is refused with
    the exception's type, pickle.UnpicklingError (what torch.load raises for a weights-only refusal), even where the
    environment asks torch for non-weights-only loads by default (TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1, which only
    applies where the caller leaves weights_only unset)."""
    path = tmp_path / "model.pt"
    torch.save({"liv": {"module.model.logit_scale": torch.ones(1)}, "args": argparse.Namespace(lr=1e-4)}, path)
    if force_no_weights_only:
        monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    with pytest.raises(SystemExit) as exc:
        weights.read_checkpoint(str(path))
    assert str(exc.value) == f"--vlm-checkpoint: cannot read {str(path)!r} as a torch checkpoint (UnpicklingError)"
    assert one_error_line(capsys.readouterr().err) == f"error: {exc.value}"


def test_an_unreadable_checkpoint_names_the_exception_type(tmp_path):
    """A file that is not a torch checkpoint at all (an HTML page saved in place of the weights): torch.load's
    weights-only unpickler fails on its first byte ('<' is no pickle opcode it takes) and says so as a
    pickle.UnpicklingError, the type named in the message."""
    path = tmp_path / "model.pt"
    path.write_text("<html>not a torch file</html>")
    with pytest.raises(SystemExit, match=r"as a torch checkpoint \(UnpicklingError\)$"):
        weights.read_checkpoint(str(path))


def tiny_clip_build(sd):
    """How load_clip loads an `openclip:MODEL` state dict: into a freshly built model, strictly."""
    return weights.tiny_clip().load_state_dict(sd, strict=True)


def load_error(tmp_path, sd, build=tiny_clip_build) -> str:
    path = tmp_path / "state_dict.pt"
    torch.save(sd, path)
    with pytest.raises(SystemExit) as exc:
        weights.load_clip_weights(str(path), build)
    prefix = f"--vlm-checkpoint: {str(path)!r} does not hold the CLIP weights this --vlm needs ("
    assert str(exc.value).startswith(prefix) and str(exc.value).endswith(")")
    return str(exc.value)[len(prefix) : -1]


def test_a_wrong_shape_is_named_by_its_size_mismatch_line(tmp_path):
    """load_state_dict's error is a header line ("Error(s) in loading state_dict for CLIP:") then one line a problem;
    the message quotes the first 'size mismatch' line, which torch words as below (torch/nn/modules/module.py)."""
    sd = weights.tiny_clip().state_dict()
    sd["visual.attnpool.c_proj.bias"] = torch.zeros(63)  # 64 in the model
    assert load_error(tmp_path, sd) == (
        "RuntimeError: size mismatch for visual.attnpool.c_proj.bias: copying a param with shape torch.Size([63]) "
        "from checkpoint, the shape in current model is torch.Size([64]).")  # fmt: skip


def test_missing_keys_are_named_by_their_line_cut_at_200_characters(tmp_path):
    """Keys left out: the message quotes the 'Missing key(s)' line, torch's `Missing key(s) in state_dict: "k1",
    "k2", ... .` over the model's keys in its order, cut at 200 characters (the text tower's 20 keys make it longer)."""
    model_keys = list(weights.tiny_clip().state_dict())
    sd = {k: v for k, v in weights.tiny_clip().state_dict().items() if not k.startswith("transformer.")}
    missing = [k for k in model_keys if k.startswith("transformer.")]
    line = "Missing key(s) in state_dict: " + ", ".join(f'"{k}"' for k in missing) + "."
    assert len(line) > 201
    assert load_error(tmp_path, sd) == "RuntimeError: " + line[:200]


def test_an_error_without_a_message_is_named_by_its_type(tmp_path):
    """A build that fails with an exception carrying no text: its type stands for the text too."""

    def build(sd):
        raise ZeroDivisionError

    assert load_error(tmp_path, weights.tiny_clip().state_dict(), build) == "ZeroDivisionError: ZeroDivisionError"


# ---------------------------------------------------------------------------------------------------------------
# weights.load_clip, fingerprint


def test_random_rn50_is_open_clips_rn50_with_quickgelu():
    """--vlm random:RN50 builds open_clip's RN50-quickgelu (LIV's architecture: OpenAI's RN50 with its QuickGELU
    text activation), not the tiny CLIP: stages of 3, 4, 6 and 3 bottlenecks, 224x224 images, 1024-d embeddings."""
    from open_clip.transformer import QuickGELU

    model, _, _ = weights.load_clip("random:RN50", None, 0)
    assert [len(getattr(model.visual, f"layer{b}")) for b in (1, 2, 3, 4)] == [3, 4, 6, 3]
    assert tuple(model.visual.image_size) == (224, 224) and model.text_projection.shape == (512, 1024)
    assert isinstance(model.transformer.resblocks[0].mlp.gelu, QuickGELU)


def test_random_weights_come_with_a_banner_of_three_lines(capsys):
    """The banner of random weights: a row of 100 '=', the warning, and the same row again."""
    weights.load_clip("random:tiny", None, 0)
    rule = "=" * 100
    warning = ("WARNING: --vlm random:tiny has RANDOM WEIGHTS: the VLM reward is meaningless (tests, timing, demos "
               "only).")
    assert capsys.readouterr().out.splitlines() == [rule, warning, rule]


def open_clip_building(monkeypatch, build, hub: bool = True) -> list:
    """open_clip.create_model replaced by `build(name, pretrained)`, with the hub reachable or not (`hub`); the
    (name, pretrained) of every call are kept in the returned list."""
    import open_clip

    made = []

    def create_model(name, pretrained=None, **kwargs):
        made.append((name, pretrained))
        return build(name, pretrained)

    monkeypatch.setattr(weights, "hub_reachable", lambda: hub)
    monkeypatch.setattr(open_clip, "create_model", create_model)
    return made


def test_an_openclip_checkpoint_silences_only_open_clips_no_weights_warning(tmp_path, monkeypatch, caplog):
    """`openclip:MODEL` with a --vlm-checkpoint builds the model without weights, and open_clip's factory then warns
    that none were loaded, which is untrue: they load next. That one logger is silenced for the build alone: a
    warning of another logger during the build, and the factory's own after it, still reach the log."""
    import logging

    path = tmp_path / "state_dict.pt"
    torch.save(weights.tiny_clip().state_dict(), path)

    def build(name, pretrained):
        logging.getLogger("open_clip.factory").warning("No pretrained weights loaded for model 'RN50'.")
        logging.getLogger("another").warning("another logger's warning")
        return weights.tiny_clip()

    open_clip_building(monkeypatch, build)
    caplog.set_level(logging.WARNING)
    weights.load_clip("openclip:RN50", str(path), 0)
    logging.getLogger("open_clip.factory").warning("after the build")
    assert [(r.name, r.getMessage()) for r in caplog.records] == [("another", "another logger's warning"),
                                                                  ("open_clip.factory", "after the build")]


def test_openclip_weights_without_a_network_are_one_line_and_nothing_built(monkeypatch, capsys):
    """`openclip:MODEL:PRETRAINED` with no checkpoint where the hub cannot be reached: this one error line, and no
    model is built (a build would try the download)."""
    made = open_clip_building(monkeypatch, lambda name, pretrained: weights.tiny_clip(), hub=False)
    with pytest.raises(SystemExit) as exc:
        weights.load_clip("openclip:RN50:openai", None, 0)
    assert str(exc.value) == ("cannot download open_clip weights RN50:openai: no network. Pass --vlm-checkpoint PATH "
                              "(an open_clip state dict), or --vlm random:tiny for an offline demo")
    assert made == []
    one_error_line(capsys.readouterr().err)


@pytest.mark.parametrize("name, message", [
    ("openclip:RN50", "--vlm 'openclip:RN50' names no pretrained weights: use openclip:RN50:TAG (tags: none) or pass "
                      "--vlm-checkpoint"),
    ("openclip:RN50:openai", "--vlm 'openclip:RN50:openai': open_clip has no pretrained weights 'openai' for RN50 "
                             "(tags: none)"),
])  # fmt: skip
def test_a_model_open_clip_lists_no_weights_for_says_tags_none(name, message, monkeypatch, capsys):
    """A model for which open_clip lists no pretrained weights (its list of tags is empty): the refusal says
    `tags: none`."""
    import open_clip

    monkeypatch.setattr(open_clip, "list_pretrained_tags_by_model", lambda model: [])
    with pytest.raises(SystemExit) as exc:
        weights.check_vlm_name(name, None)
    assert str(exc.value) == message
    one_error_line(capsys.readouterr().err)


def test_openclip_weights_from_the_hub_are_open_clips_pretrained_model(monkeypatch):
    """`openclip:RN50:openai` without a checkpoint: open_clip builds RN50 with the `openai` weights (its download),
    and that model is the VLM; a tower that records no preprocessing is resized bicubic (open_clip's default)."""
    built = weights.tiny_clip()
    del built.visual.preprocess_cfg
    made = open_clip_building(monkeypatch, lambda name, pretrained: built)
    model, _, resize = weights.load_clip("openclip:RN50:openai", None, 0)
    assert made == [("RN50", "openai")] and model is built and resize == "bicubic"


def test_a_failed_download_is_one_line_with_the_error_cut_at_200_characters(monkeypatch, capsys):
    """open_clip failing to fetch the weights: one line naming the weights, the error's type and its text's first
    200 characters."""

    def build(name, pretrained):
        raise RuntimeError("x" * 300)

    open_clip_building(monkeypatch, build)
    with pytest.raises(SystemExit) as exc:
        weights.load_clip("openclip:RN50:openai", None, 0)
    assert str(exc.value) == "cannot load open_clip weights RN50:openai (RuntimeError: " + "x" * 200 + ")"
    one_error_line(capsys.readouterr().err)


def test_an_openclip_checkpoint_is_loaded_strictly(tmp_path, monkeypatch):
    """`openclip:MODEL` with a checkpoint that lacks one of the model's weights (logit_scale): refused with torch's
    'Missing key(s)' line, not loaded with that weight left as built."""
    sd = weights.tiny_clip().state_dict()
    del sd["logit_scale"]
    path = tmp_path / "state_dict.pt"
    torch.save(sd, path)
    open_clip_building(monkeypatch, lambda name, pretrained: weights.tiny_clip())
    with pytest.raises(SystemExit, match=r'\(RuntimeError: Missing key\(s\) in state_dict: "logit_scale"\.\)$'):
        weights.load_clip("openclip:RN50", str(path), 0)


class DeviceTensor:
    """A weight on an accelerator, as torch has it: .numpy() refuses it until .to() is given the CPU."""

    def __init__(self, value: torch.Tensor):
        self.value = value

    def detach(self):
        return self

    def to(self, *args, **kwargs):
        device = kwargs.get("device", args[0] if args and not isinstance(args[0], torch.dtype) else None)
        dtype = kwargs.get("dtype", next((a for a in args if isinstance(a, torch.dtype)), None))
        moved = self.value.to(dtype)
        return moved if device is not None and torch.device(device) == CPU else DeviceTensor(moved)

    def contiguous(self):
        return self

    def numpy(self):
        raise TypeError("can't convert cuda:0 device type tensor to numpy. Use Tensor.cpu() to copy the tensor to "
                        "host memory first.")


def test_a_model_on_an_accelerator_is_fingerprinted_as_its_cpu_copy():
    """fingerprint reads every weight through the CPU in float32: a model whose weights sit on a GPU (stood in for
    by DeviceTensor, which refuses numpy off the CPU as torch does) has the fingerprint of the same model on the
    CPU."""
    model = weights.tiny_clip()
    on_device = {k: DeviceTensor(v) for k, v in model.state_dict().items()}
    stand_in = argparse.Namespace(state_dict=lambda: on_device)
    assert weights.fingerprint(stand_in) == weights.fingerprint(model)


# ---------------------------------------------------------------------------------------------------------------
# tower.ImageTower's traced one-frame tower


def tiny_visual(seed: int = 0):
    """The tiny CLIP's image tower, eval mode, with noise on every weight (so that no residual branch stays at
    open_clip's zero init and every weight matters)."""
    torch.manual_seed(seed)
    visual = weights.tiny_clip().visual.eval()
    with torch.no_grad():
        for p in visual.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return visual


def a_frame(seed: int = 1) -> torch.Tensor:
    torch.manual_seed(seed)
    return torch.randn(1, 3, 64, 64)


def test_the_float32_frame_tower_gives_the_eager_towers_embedding_of_a_frame():
    """One frame through the traced, frozen tower: a (1, 64) float32 embedding, the eager tower's to float32
    rounding (1e-5 of the largest entry)."""
    visual = tiny_visual()
    image_tower = tower.ImageTower(visual, (64, 64), CPU, torch.float32)
    assert isinstance(image_tower.frame, torch.jit.ScriptModule)
    x = a_frame()
    with torch.no_grad():
        want = visual(x)
    got = image_tower(x)
    assert got.shape == (1, 64) and got.dtype == torch.float32
    assert (got - want).abs().max().item() <= 1e-5 * want.abs().max().item()


def test_the_float16_frame_tower_runs_in_float16_not_in_cpu_autocasts_default_bfloat16():
    """--vlm-dtype float16 on a CPU: the frame tower is traced under autocast in float16, the dtype asked for, not
    in bfloat16 (CPU autocast's default). Its embedding is that of the eager tower under float16 autocast, several
    times closer to it than to the eager tower under bfloat16 (float16 keeps 3 more mantissa bits)."""
    visual = tiny_visual()
    x = a_frame()
    with torch.no_grad():
        eager = {}
        for dtype in (torch.float16, torch.bfloat16):
            try:
                with torch.autocast("cpu", dtype=dtype):
                    eager[dtype] = visual(x.contiguous(memory_format=torch.channels_last)).float()
            except RuntimeError as e:  # float16 autocast needs kernels a CPU build may lack
                pytest.skip(f"{dtype} autocast on this CPU: {e}")
    got = tower.ImageTower(visual, (64, 64), CPU, torch.float16)(x)
    to_float16 = (got - eager[torch.float16]).abs().max().item()
    to_bfloat16 = (got - eager[torch.bfloat16]).abs().max().item()
    assert to_float16 * 3 < to_bfloat16


def test_building_a_float32_tower_warns_nothing():
    """float32 on a CPU traces without autocast: no 'CPU autocast ... target dtype is not supported' warning (what
    torch.autocast says for float32 on a CPU), nor any other."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        tower.ImageTower(tiny_visual(), (64, 64), CPU, torch.float32)
    assert [str(w.message) for w in caught] == []


def test_the_float32_frame_tower_holds_its_weights_in_channels_last():
    """The frozen frame tower's weights are its graph's constants, in channels_last (the layout its input comes in),
    while the eager tower keeps its NCHW weights: the 3x3 convolutions' constants are channels_last, not NCHW."""
    visual = tiny_visual()
    image_tower = tower.ImageTower(visual, (64, 64), CPU, torch.float32)
    constants = [n.t("value") for n in image_tower.frame.graph.findAllNodes("prim::Constant")
                 if n.output().type().kind() == "TensorType"]  # fmt: skip
    convolutions = [c for c in constants if c.dim() == 4 and c.shape[-1] == 3]
    assert len(convolutions) >= 3  # the stem's three, at least
    assert all(c.is_contiguous(memory_format=torch.channels_last) and not c.is_contiguous() for c in convolutions)
    assert all(p.is_contiguous() for p in visual.parameters())


def test_building_the_frame_tower_runs_the_python_tower_once():
    """The trace is the tower's one Python run at build (no second trace to check it: the tower has no
    data-dependent branch); the warm-up calls run the frozen graph. Counted with a forward hook on the tower
    (which the float32 copy that is traced carries too)."""
    visual = tiny_visual()
    runs = []
    visual.register_forward_hook(lambda module, args, output: runs.append(1))
    tower.ImageTower(visual, (64, 64), CPU, torch.float32)
    assert len(runs) == 1


def test_a_fuser_switched_on_before_is_left_on():
    """TorchScript's oneDNN fusion switch is global: building the tower sets it for its trace, then back to what it
    was, on as well as off."""
    torch.jit.enable_onednn_fusion(True)
    try:
        tower.ImageTower(tiny_visual(), (64, 64), CPU, torch.float32)
        assert torch.jit.onednn_fusion_enabled()
        tower.ImageTower(tiny_visual(), (64, 64), CPU, torch.bfloat16)  # fused only where bfloat16 is native
        assert torch.jit.onednn_fusion_enabled()
    finally:
        torch.jit.enable_onednn_fusion(False)


def test_the_fused_graph_is_specialised_to_one_frame_at_build():
    """The build's warm-up calls are of one (1, 3, 64, 64) frame, the training loop's case: TorchScript's executor
    specialises the fused graph to the input shapes it profiled there, so the graph a frame then runs is that of one
    frame (every input type of the tower's shape in it has batch size 1), not one of another batch size behind a
    failed shape guard."""
    image_tower = tower.ImageTower(tiny_visual(), (64, 64), CPU, torch.float32)
    image_tower(a_frame())
    graph = str(torch.jit.last_executed_optimized_graph())
    assert image_tower.fused and set(re.findall(r"Float\((\d+), 3, 64, 64\b", graph)) == {"1"}


def test_bfloat16_on_a_cpu_without_it_is_said_in_this_line(monkeypatch, capsys):
    """The emulated-bfloat16 warning, word for word."""
    from fudrl_utils import hardware

    monkeypatch.setattr(hardware, "cpu_has_bf16", lambda: False)
    tower.emulated_bf16_warning(CPU, torch.bfloat16)
    assert capsys.readouterr().out == (
        "WARNING: --vlm-dtype bfloat16 on a CPU without native bfloat16 is emulated: the image tower runs many times "
        "slower than in float32; --vlm-dtype auto picks float32 on such a CPU\n")


def test_a_half_tower_runs_batches_in_channels_last():
    """In bfloat16 or float16 the batch tower is the module in channels_last (autocast's convolutions are fastest in
    that layout): its 4-d weights are channels_last, not NCHW."""
    image_tower = tower.ImageTower(tiny_visual(), (64, 64), CPU, torch.bfloat16)
    convolutions = [p for p in image_tower.batch.parameters() if p.dim() == 4 and p.shape[-1] == 3]
    assert convolutions and all(c.is_contiguous(memory_format=torch.channels_last) and not c.is_contiguous()
                                for c in convolutions)  # fmt: skip


def test_a_gpu_tower_traces_nothing():
    """On a GPU the tower runs the eager module under autocast, frames and batches alike: no one-frame graph is
    traced (so nothing is placed on the device at build: this runs on a machine without one), none is fused, and
    building took no time."""
    image_tower = tower.ImageTower(tiny_visual(), (64, 64), torch.device("cuda"), torch.float16)
    assert image_tower.frame is None and not image_tower.fused and image_tower.build_seconds == 0.0


def test_the_build_seconds_are_those_of_the_trace():
    """build_seconds is the time the trace took: above 0 and within the wall time of building the tower."""
    import time

    t0 = time.time()
    image_tower = tower.ImageTower(tiny_visual(), (64, 64), CPU, torch.float32)
    wall = time.time() - t0
    assert 0 < image_tower.build_seconds <= wall
