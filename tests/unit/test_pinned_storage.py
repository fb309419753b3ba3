"""Behaviours of the storage and machine modules (safe_storage, weights' download path, checkpoint's agent.pt, the
positives file's writer, hardware, tasks, scripts, tower) that mutation testing (`make mutants`, setup.cfg) found
unpinned, or that no fast test pinned, each worked out by hand in its docstring or the comments next to it."""
import io
import pickle
import re
import socket
from dataclasses import asdict, dataclass

import numpy as np
import pytest
import torch

from conftest import one_error_line
from fudrl_utils import checkpoint, positives_file, records, safe_storage, weights
from fudrl_utils.errors import UsageError

# ---------------------------------------------------------------------------------------------------------------
# safe_storage.safe_load_refusal

# The words torch.load(weights_only=True) wraps a refusal in (torch/serialization.py): a preamble, then
# "WeightsUnpickler error:", the unpickler's own message, and a closing pointer to the documentation.
PREAMBLE = "Weights only load failed. Re-running `torch.load` with `weights_only` set to `False` will likely succeed."
DOCS = "Check the documentation of torch.load to learn more about types accepted by default with weights_only."


def refusal_of(raw: bytes) -> Exception:
    """The error torch.load(weights_only=True) raises for the pickle stream `raw`."""
    with pytest.raises(Exception) as caught:
        torch.load(io.BytesIO(raw), weights_only=True)
    return caught.value


def wrapped(message: str) -> pickle.UnpicklingError:
    """An UnpicklingError worded as torch wraps the unpickler's `message`."""
    return pickle.UnpicklingError(f"{PREAMBLE}\nWeightsUnpickler error: \n\n{message}\n\n{DOCS}")


def test_a_refused_global_is_named():
    """A file naming a class outside torch's allowlist (fractions.Fraction, pickled by torch.save) is refused at its
    GLOBAL opcode: the refusal says "it names fractions.Fraction", the module and class the file names."""
    import fractions

    buffer = io.BytesIO()
    torch.save(fractions.Fraction(1, 3), buffer)
    error = refusal_of(buffer.getvalue())
    assert safe_storage.safe_load_refusal(error) == "it names fractions.Fraction"


@pytest.mark.parametrize(
    "raw, words",
    [
        # EMPTY_DICT EMPTY_TUPLE REDUCE: a call of the dict {} with no arguments
        (b"\x80\x02})R.", "Trying to call reduce for unrecognized function {}"),
        # EMPTY_DICT BININT1(1) APPEND: an append to a dict
        (b"\x80\x02}K\x01a.", "Can only append to lists, but got <class 'dict'>"),
        # EMPTY_LIST EMPTY_DICT BUILD: a __setstate__ of a list
        (b"\x80\x02]}b.", "Can only build Tensor, Parameter, OrderedDict or types allowlisted via `add_safe_globals`, "
                          "but got <class 'list'>"),
    ],
)  # fmt: skip
def test_a_refused_operation_is_the_unpicklers_own_first_line(raw, words):
    """A refusal of an operation (a reduce of an unknown function, an append to a dict, a build of a list: the
    unpickler's "unrecognized function" and "Can only" messages) is the unpickler's own message, the first line after
    "WeightsUnpickler error:", without torch's preamble or its closing pointer to the documentation. The expected words
    are torch's messages for these opcodes (torch/_weights_only_unpickler.py)."""
    error = refusal_of(raw)
    assert isinstance(error, pickle.UnpicklingError)
    assert safe_storage.safe_load_refusal(error) == words


def test_a_pickle_the_weights_only_unpickler_cannot_parse_is_not_a_refusal():
    """An opcode the weights-only unpickler does not know (SHORT_BINUNICODE, 140) is wrapped as "Weights only load
    failed" too, but names no global, function or "Can only": the file is not one of ours, and the answer is None.
    So are a truncated stream (struct.error), another kind of error with the same words, and an UnpicklingError that
    names a GLOBAL without torch's "Weights only load failed"."""
    operand = refusal_of(b"\x80\x02}\x8c\x011K\x01s.")
    assert isinstance(operand, pickle.UnpicklingError) and "Weights only load failed" in str(operand)
    assert safe_storage.safe_load_refusal(operand) is None
    assert safe_storage.safe_load_refusal(refusal_of(b"\x80\x02X")) is None
    assert safe_storage.safe_load_refusal(RuntimeError(f"{PREAMBLE} GLOBAL os.system")) is None
    assert safe_storage.safe_load_refusal(pickle.UnpicklingError("Unsupported global: GLOBAL os.system")) is None


def test_refusal_words_come_without_terminal_colours_from_the_last_marker_and_at_most_160_characters():
    """The words after "WeightsUnpickler error:" lose terminal colour codes (ESC [ ... m), come from after its last
    occurrence (a message quoting another refusal ends with the innermost one), and are cut to 160 characters."""
    coloured = wrapped("\x1b[1mCan only build <class 'list'>\x1b[0m")
    assert safe_storage.safe_load_refusal(coloured) == "Can only build <class 'list'>"
    nested = pickle.UnpicklingError(f"{PREAMBLE} WeightsUnpickler error: while reading\nWeightsUnpickler error: "
                                    "Can only append to lists")
    assert safe_storage.safe_load_refusal(nested) == "Can only append to lists"
    long = wrapped("Can only build " + "x" * 300)
    assert safe_storage.safe_load_refusal(long) == ("Can only build " + "x" * 300)[:160]
    assert len(safe_storage.safe_load_refusal(long)) == 160


def test_a_refusal_without_the_unpicklers_words_says_objects_of_types_it_does_not_build():
    """A refusal with no "WeightsUnpickler error:" marker, or with nothing after it, is said as "objects of types it
    does not build" (not the preamble's first line)."""
    unmarked = pickle.UnpicklingError(f"{PREAMBLE} Can only build <class 'list'>")
    assert safe_storage.safe_load_refusal(unmarked) == "objects of types it does not build"
    empty = pickle.UnpicklingError(f"{PREAMBLE} Can only\nWeightsUnpickler error: \n \n")
    assert safe_storage.safe_load_refusal(empty) == "objects of types it does not build"


def float32_entry(**changes) -> dict:
    """The tagged entry of np.array([1.0, 2.0], np.float32) as encode writes it, with `changes`: little-endian
    float32 "<f4", 8 bytes (0x3f800000 and 0x40000000 stored low byte first)."""
    entry = {"__numpy__": "array", "dtype": "<f4", "shape": [2],
             "bytes": torch.tensor([0, 0, 0x80, 0x3F, 0, 0, 0, 0x40], dtype=torch.uint8)}
    entry.update(changes)
    return entry


def test_a_tagged_entry_decodes_to_its_array_or_scalar():
    """A well-formed entry: "array" gives the array (a copy: changing the file's bytes later does not change it),
    "scalar" the NumPy scalar of its 0-d shape; a shape with a 0 and no bytes is an empty array of that shape."""
    entry = float32_entry()
    array = safe_storage.decode(entry)
    assert array.dtype == np.float32 and array.tolist() == [1.0, 2.0]
    entry["bytes"][3] = 0  # the first value's high byte
    assert array.tolist() == [1.0, 2.0]
    scalar = safe_storage.decode(float32_entry(__numpy__="scalar", shape=[], bytes=torch.tensor(
        [0, 0, 0x20, 0x40], dtype=torch.uint8)))  # 0x40200000 = 2.5
    assert type(scalar) is np.float32 and scalar == 2.5
    empty = safe_storage.decode(float32_entry(shape=[0, 3], bytes=torch.zeros(0, dtype=torch.uint8)))
    assert empty.shape == (0, 3) and empty.dtype == np.float32


@pytest.mark.parametrize(
    "changes, kind",
    [({"__numpy__": "matrix"}, "'matrix'"), ({"__numpy__": None}, "None"),
     ({"bytes": [0] * 8}, "'array'"), ({"bytes": torch.zeros(8, dtype=torch.int8)}, "'array'"),
     ({"shape": (2,)}, "'array'"), ({"shape": [-2]}, "'array'"), ({"shape": [2.0]}, "'array'"),
     ({"shape": [True, 2]}, "'array'")],
)  # fmt: skip
def test_a_malformed_numpy_entry_is_a_value_error_naming_its_kind(changes, kind):
    """An entry whose kind is not "array" or "scalar", whose bytes are not a uint8 tensor, or whose shape is not a
    list of non-negative ints (a bool is not an int here) is "a malformed NumPy entry (KIND)", KIND as repr shows it."""
    with pytest.raises(ValueError, match=rf"^a malformed NumPy entry \({re.escape(kind)}\)$"):
        safe_storage.decode({"state": [float32_entry(**changes)]})


def test_a_numpy_entry_of_the_wrong_size_says_its_bytes_shape_and_dtype():
    """The bytes must be itemsize x the product of the shape: 7 bytes for shape [2] of float32 (8 needed), or 8 for
    shape [2, 2] (16 needed), are refused with the count, the shape and the dtype."""
    with pytest.raises(ValueError, match=r"^a NumPy entry of 7 bytes for shape \[2\] of float32$"):
        safe_storage.decode(float32_entry(bytes=torch.zeros(7, dtype=torch.uint8)))
    with pytest.raises(ValueError, match=r"^a NumPy entry of 8 bytes for shape \[2, 2\] of float32$"):
        safe_storage.decode(float32_entry(shape=[2, 2]))


def test_atomic_save_writes_through_name_tmp_and_returns_the_seconds_it_took(tmp_path, monkeypatch):
    """atomic_save writes PATH.tmp, then renames it onto PATH: a write that fails part way (a lambda, which pickle
    refuses) leaves PATH as it was and the partial as "c.pt.tmp". It returns the seconds from its start to the rename:
    with the clock at 100 s and the save taking 2.5 s, 2.5."""
    from conftest import Clock

    path = tmp_path / "c.pt"
    safe_storage.atomic_save({"step": 1}, path)
    with pytest.raises(Exception):
        safe_storage.atomic_save({"step": 2, "code": lambda: None}, path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.pt", "c.pt.tmp"]
    assert torch.load(path, weights_only=True) == {"step": 1}

    clock, save = Clock(100.0), torch.save

    def slow_save(obj, target):
        save(obj, target)
        clock.now += 2.5

    monkeypatch.setattr(safe_storage, "time", clock)
    monkeypatch.setattr(torch, "save", slow_save)
    assert safe_storage.atomic_save({"step": 3}, path) == 2.5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.pt"]  # the same temporary name, renamed
    assert torch.load(path, weights_only=True) == {"step": 3}


# ---------------------------------------------------------------------------------------------------------------
# weights.hub_reachable


class Connections:
    """Stands in for socket.create_connection: records (address, timeout), fails when `refuse`."""

    def __init__(self, refuse: bool = False):
        self.calls, self.closed, self.refuse = [], 0, refuse

    def __call__(self, address, timeout=None):
        self.calls.append((address, timeout))
        if self.refuse:
            raise ConnectionRefusedError("refused")
        outer = self

        class Socket:
            def close(self):
                outer.closed += 1

        return Socket()


@pytest.fixture
def connections(monkeypatch):
    fake = Connections()
    monkeypatch.setattr(socket, "create_connection", fake)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.delenv("HF_ENDPOINT", raising=False)
    return fake


def test_the_hub_is_huggingface_co_on_port_443_tried_for_three_seconds(connections):
    """With neither HF_HUB_OFFLINE nor HF_ENDPOINT set, one TCP connect to huggingface.co:443 (https's port) with the
    default timeout of 3 s, closed at once; it succeeding means reachable. A timeout passed in is the connect's."""
    assert weights.hub_reachable() is True
    assert connections.calls == [(("huggingface.co", 443), 3.0)] and connections.closed == 1
    assert weights.hub_reachable(0.5) is True
    assert connections.calls[-1] == (("huggingface.co", 443), 0.5)


def test_hf_endpoint_names_the_host_and_port_tried(connections, monkeypatch):
    """HF_ENDPOINT (a mirror) replaces the hub: its host, and its port when the URL has one (443 when not)."""
    monkeypatch.setenv("HF_ENDPOINT", "http://mirror.example:8080/hf")
    assert weights.hub_reachable() is True
    monkeypatch.setenv("HF_ENDPOINT", "https://hf.mirror.example")
    assert weights.hub_reachable() is True
    assert [address for address, _ in connections.calls] == [("mirror.example", 8080), ("hf.mirror.example", 443)]


def test_a_refused_connect_is_not_reachable(monkeypatch):
    """An OSError from the connect (refused, no route, timed out) means not reachable: False, not an error."""
    fake = Connections(refuse=True)
    monkeypatch.setattr(socket, "create_connection", fake)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    assert weights.hub_reachable() is False and len(fake.calls) == 1


@pytest.mark.parametrize("value", ["0", "", "false", "False"])
def test_hf_hub_offline_off_values_still_try_the_hub(connections, monkeypatch, value):
    """HF_HUB_OFFLINE set to "0", "", "false" or "False" (huggingface_hub's off values) is not offline: the hub is
    tried."""
    monkeypatch.setenv("HF_HUB_OFFLINE", value)
    assert weights.hub_reachable() is True and len(connections.calls) == 1


@pytest.mark.parametrize("value", ["1", "true", "FALSE"])
def test_hf_hub_offline_means_unreachable_without_a_connect(connections, monkeypatch, value):
    """Any other HF_HUB_OFFLINE value ("1", "true", even "FALSE", which is not one of the four off values) is
    offline: False at once, with no connect tried."""
    monkeypatch.setenv("HF_HUB_OFFLINE", value)
    assert weights.hub_reachable() is False and connections.calls == []


# ---------------------------------------------------------------------------------------------------------------
# weights.download_liv


class HubDownloads:
    """Stands in for huggingface_hub.hf_hub_download: records each call; the cache holds LIV's file when `cached`;
    a network download returns its path, or raises `error`."""

    def __init__(self, cached: bool, error: Exception = None):
        self.calls, self.cached, self.error = [], cached, error

    def __call__(self, *args, **kwargs):
        self.calls.append((args, kwargs))
        if (args, kwargs) == (("jasonyma/LIV", "model.pt"), {"local_files_only": True}):
            if self.cached:
                return "/cache/liv/model.pt"
            raise FileNotFoundError("not in the cache")
        if (args, kwargs) == (("jasonyma/LIV", "model.pt"), {}):
            if self.error is not None:
                raise self.error
            return "/downloaded/liv/model.pt"
        raise AssertionError(f"an unexpected download {args} {kwargs}")


@pytest.fixture
def hub(monkeypatch):
    import huggingface_hub

    def install(cached: bool, reachable: bool, error: Exception = None) -> HubDownloads:
        fake = HubDownloads(cached, error)
        monkeypatch.setattr(huggingface_hub, "hf_hub_download", fake)
        monkeypatch.setattr(weights, "hub_reachable", lambda *a, **k: reachable)
        return fake

    return install


def test_liv_weights_in_the_cache_are_used_without_the_network(hub):
    """LIV's model.pt already in huggingface_hub's cache: one cache-only look-up of (jasonyma/LIV, model.pt), its path
    returned, no download."""
    fake = hub(cached=True, reachable=False)
    assert weights.download_liv() == "/cache/liv/model.pt"
    assert fake.calls == [(("jasonyma/LIV", "model.pt"), {"local_files_only": True})]


def test_liv_weights_are_downloaded_when_not_cached_and_the_hub_is_reachable(hub):
    """Not in the cache, the hub reachable: the cache-only look-up, then a download of (jasonyma/LIV, model.pt)."""
    fake = hub(cached=False, reachable=True)
    assert weights.download_liv() == "/downloaded/liv/model.pt"
    liv = ("jasonyma/LIV", "model.pt")
    assert fake.calls == [(liv, {"local_files_only": True}), (liv, {})]


LIV_ADVICE = ("cannot get the LIV weights (jasonyma/LIV, model.pt) from Hugging Face{}. Either download them on a "
              "machine with internet (`hf download jasonyma/LIV model.pt --local-dir .`), copy model.pt here and pass "
              "--vlm-checkpoint model.pt, or run an offline demo with --vlm random:tiny (random weights: meaningless "
              "reward)")


def test_an_unreachable_hub_says_so_and_what_to_do(hub, capsys):
    """Not in the cache, the hub unreachable: no download is tried; one error line says the hub is not reachable and
    the three ways on (the `hf download` command, --vlm-checkpoint, --vlm random:tiny), exit status 2."""
    fake = hub(cached=False, reachable=False)
    with pytest.raises(UsageError) as caught:
        weights.download_liv()
    assert str(caught.value) == LIV_ADVICE.format(": the hub is not reachable from this machine")
    assert caught.value.code == 2 and len(fake.calls) == 1
    assert capsys.readouterr().err == f"error: {caught.value}\n"


def test_a_failed_download_names_its_error_kind(hub):
    """Not in the cache, the hub reachable, the download failing (here a ConnectionError): the same advice, with the
    error's kind in parentheses where the unreachable case says why."""
    hub(cached=False, reachable=True, error=ConnectionError("reset by peer"))
    with pytest.raises(UsageError) as caught:
        weights.download_liv()
    assert str(caught.value) == LIV_ADVICE.format(" (ConnectionError)")


# ---------------------------------------------------------------------------------------------------------------
# checkpoint.save_agent


@dataclass
class AgentArgs:
    seed: int = 3
    exp_name: str = "pinned"


class Holding:
    """An object of the loop whose state dict holds `value` under "w"."""

    def __init__(self, value):
        self.value = value

    def state_dict(self):
        return {"w": self.value}


def test_agent_pt_holds_what_rebuilds_the_nets_under_their_names(tmp_path):
    """agent.pt (read weights-only, as tools/evaluate.py reads it): format "fudrl-agent/1", the script, the args as a
    dict, obs_dim, act_dim, emb_dim, global_step, and each net's state dict under its name; a net given as None (no
    reward head) is left out."""
    actor = torch.nn.Linear(39, 4)
    path = checkpoint.save_agent(tmp_path, "sac_fudrl.py", AgentArgs(), 39, 4, 120, 8, {"actor": actor, "head": None})
    assert path == tmp_path / "agent.pt"
    agent = torch.load(path, weights_only=True)
    assert set(agent) == {"format", "script", "args", "obs_dim", "act_dim", "emb_dim", "global_step", "actor"}
    assert agent["format"] == "fudrl-agent/1" and agent["script"] == "sac_fudrl.py"
    assert agent["args"] == {"seed": 3, "exp_name": "pinned"} == asdict(AgentArgs())
    assert (agent["obs_dim"], agent["act_dim"], agent["emb_dim"], agent["global_step"]) == (39, 4, 8, 120)
    assert torch.equal(agent["actor"]["weight"], actor.weight)


def test_agent_pt_refuses_numpy_values_and_unstorable_objects_before_writing(tmp_path):
    """agent.pt is written as it is (no NumPy encoding): a NumPy value in the args is a TypeError that says "agent.pt
    would hold NumPy values"; an object a weights-only load would refuse is a TypeError naming where it is, from
    agent.pt down ("agent.pt['actor']['w']"). Nothing is written in either case."""
    with pytest.raises(TypeError, match=r"^agent\.pt would hold NumPy values$"):
        checkpoint.save_agent(tmp_path, "s.py", AgentArgs(seed=np.int64(3)), 39, 4, 0, None, {})
    with pytest.raises(TypeError, match=r"^agent\.pt\['actor'\]\['w'\]: a \S*Holding cannot be stored safely$"):
        checkpoint.save_agent(tmp_path, "s.py", AgentArgs(), 39, 4, 0, None, {"actor": Holding(Holding(1))})
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------------------------------------------
# positives_file.Writer.write


def episode(steps: int, obs_dim: int = 39, emb_dim: int = 4):
    """One episode as Writer keeps it: (obs, actions, next_obs, success, frame embeddings, reset embedding)."""
    return (np.zeros((steps, obs_dim), np.float32), np.zeros((steps, 4), np.float32),
            np.zeros((steps, obs_dim), np.float32), np.ones(steps, bool), np.zeros((steps, emb_dim), np.float16),
            np.zeros(emb_dim, np.float16))  # fmt: skip


def test_a_failed_rewrite_leaves_the_file_and_its_partial_next_to_it_as_name_tmp(tmp_path):
    """Writer.write writes NAME.tmp and renames it onto NAME: a write that fails part way (here episodes of 39- and
    38-dimensional observations, which do not concatenate) leaves the file as it was, and the partial as
    "pos.npz.tmp" beside it; the next write goes through the same name and leaves no temporary file."""
    path = tmp_path / "pos.npz"
    writer = positives_file.Writer(str(path), {"task": "door-open"}, [episode(3)])
    writer.write()
    before = path.read_bytes()
    writer.episodes.append(episode(2, obs_dim=38))
    with pytest.raises(ValueError):
        writer.write()
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pos.npz", "pos.npz.tmp"]
    writer.episodes[-1] = episode(2)
    writer.write()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pos.npz"]
    assert np.load(path)["episode_ends"].tolist() == [3, 5]


# ---------------------------------------------------------------------------------------------------------------
# hardware


def cpuinfo(monkeypatch, text):
    """hardware reads `text` as /proc/cpuinfo (None: the file cannot be opened)."""
    from fudrl_utils import hardware

    def fake_open(path, *args, **kwargs):
        assert path == "/proc/cpuinfo"
        if text is None:
            raise FileNotFoundError(path)
        return io.StringIO(text)

    monkeypatch.setattr(hardware, "open", fake_open, raising=False)
    monkeypatch.delenv("ONEDNN_MAX_CPU_ISA", raising=False)
    return hardware


XEON = "processor\t: 0\nmodel name\t: Intel(R) Xeon(R) Platinum 8480+\nflags\t\t: fpu sse2 avx512f {} avx2\n\n"


@pytest.mark.parametrize("flag, native", [("avx512_bf16", True), ("amx_bf16", True), ("avx512_vnni", False),
                                          ("avx512_bf16x", False)])
def test_native_bf16_is_an_avx512_bf16_or_amx_bf16_flag(monkeypatch, flag, native):
    """Native bfloat16: the cpuinfo flags line holds avx512_bf16 or amx_bf16 as a whole word (not as part of
    another)."""
    hardware = cpuinfo(monkeypatch, XEON.format(flag))
    assert hardware.cpu_has_bf16() is native


def test_native_bf16_is_no_without_cpuinfo_or_under_an_isa_cap_in_any_case(monkeypatch):
    """No /proc/cpuinfo (or no flags line) means no native bfloat16; so does ONEDNN_MAX_CPU_ISA set to a cap below
    AVX512_CORE_BF16, whatever its case and surrounding spaces (" avx2 "), even on a CPU with the flag."""
    hardware = cpuinfo(monkeypatch, None)
    assert hardware.cpu_has_bf16() is False
    hardware = cpuinfo(monkeypatch, "processor\t: 0\n")
    assert hardware.cpu_has_bf16() is False
    hardware = cpuinfo(monkeypatch, XEON.format("amx_bf16"))
    for cap in (" avx2 ", "Avx512_Core_Vnni", "SSE41"):
        monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", cap)
        assert hardware.cpu_has_bf16() is False, cap
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "avx512_core_amx")  # above the bfloat16 cap: the CPU's own answer
    assert hardware.cpu_has_bf16() is True


def test_device_name_is_the_cpus_model_name_or_the_gpus_name(monkeypatch):
    """A CPU is "CPU: " and its cpuinfo model name (everything after the first colon, stripped: a name may hold a
    colon); without cpuinfo, the platform's processor, or its machine when that is empty. A CUDA device is the name
    torch gives it."""
    import platform

    hardware = cpuinfo(monkeypatch, "processor\t: 0\nmodel name\t:  AMD EPYC: 7B13 \nflags\t: fpu\n")
    assert hardware.device_name(torch.device("cpu")) == "CPU: AMD EPYC: 7B13"
    hardware = cpuinfo(monkeypatch, None)
    monkeypatch.setattr(platform, "processor", lambda: "")
    monkeypatch.setattr(platform, "machine", lambda: "x86_64")
    assert hardware.device_name(torch.device("cpu")) == "CPU: x86_64"
    monkeypatch.setattr(platform, "processor", lambda: "i386")
    assert hardware.device_name(torch.device("cpu")) == "CPU: i386"
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda device: f"NVIDIA H100 ({device})")
    assert hardware.device_name(torch.device("cuda")) == "NVIDIA H100 (cuda)"


def test_cuda_is_picked_only_when_asked_for_and_usable(monkeypatch):
    """pick_device: CUDA when --cuda and torch sees a GPU; the CPU when either is missing."""
    from fudrl_utils import hardware

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert hardware.pick_device(True) == torch.device("cuda")
    assert hardware.pick_device(False) == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert hardware.pick_device(True) == torch.device("cpu")


# ---------------------------------------------------------------------------------------------------------------
# tasks


def test_a_text_of_77_tokens_fits_and_one_of_78_is_refused_with_its_count():
    """CLIP's context is 77 tokens, start and end included: 75 words "a" (one BPE token each) make 77 and pass; 76
    make 78 and are refused, the message quoting the text's first 40 characters (20 times "a ")."""
    from fudrl_utils import tasks

    tasks.check_text_length(" ".join(["a"] * 75), "--goal-text")
    with pytest.raises(UsageError) as caught:
        tasks.check_text_length(" ".join(["a"] * 76), "--baseline-text")
    assert str(caught.value) == ("--baseline-text: " + repr("a " * 20) + "... is 78 tokens long, over the VLM's "
                                 "context of 77 (start and end included); the tokenizer would cut it: shorten it")


def test_a_task_name_close_to_none_lists_all_the_tasks():
    """An unknown task with no name near it (difflib ratio under 0.6) lists MetaWorld's 50 v3 tasks in alphabetical
    order, from assembly to window-open; a whitespace-only text is as empty as an empty one."""
    from fudrl_utils import tasks

    with pytest.raises(UsageError) as caught:
        tasks.resolve_task("qqqq")
    message = str(caught.value)
    assert message.startswith("unknown task 'qqqq': not a MetaWorld v3 task (the 50: assembly, basketball, ")
    assert message.endswith(", window-close, window-open)")
    with pytest.raises(UsageError, match=r"^--goal-text must not be empty$"):
        tasks.task_text(" \t", "open a drawer", "drawer-open", "--goal-text")


# ---------------------------------------------------------------------------------------------------------------
# scripts.load_script


def test_load_script_names_registers_and_unregisters_a_failed_module(tmp_path, monkeypatch):
    """A script is loaded under its file's stem, or the name given; `register` puts it in sys.modules under that name
    (only then); a script whose top level raises is taken out of sys.modules again and the error comes through. The
    repository root is put first on sys.path when missing."""
    import sys

    from fudrl_utils import scripts

    good = tmp_path / "pinned_good_script.py"
    good.write_text("import sys\nVALUE = 7\nSEEN = __name__ in sys.modules\n")
    bad = tmp_path / "pinned_bad_script.py"
    bad.write_text("import sys\nSEEN = __name__ in sys.modules\nraise RuntimeError('top level')\n")
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p != str(scripts.ROOT)])

    module = scripts.load_script(good)
    assert module.__name__ == "pinned_good_script" and module.VALUE == 7 and module.SEEN is False
    assert "pinned_good_script" not in sys.modules
    assert sys.path[0] == str(scripts.ROOT)

    module = scripts.load_script(str(good), name="pinned_other", register=True)
    try:
        assert module.__name__ == "pinned_other" and module.SEEN is True and sys.modules["pinned_other"] is module
    finally:
        sys.modules.pop("pinned_other", None)

    with pytest.raises(RuntimeError, match="top level"):
        scripts.load_script(bad, register=True)
    assert "pinned_bad_script" not in sys.modules


def test_load_script_reads_a_relative_path_from_the_repository_root(monkeypatch, tmp_path):
    """A relative path is the repository root's, not the working directory's."""
    from fudrl_utils import scripts

    monkeypatch.chdir(tmp_path)
    module = scripts.load_script("fudrl_utils/errors.py", name="pinned_errors")
    assert module.__file__ == str(scripts.ROOT / "fudrl_utils" / "errors.py")


# ---------------------------------------------------------------------------------------------------------------
# tower


@pytest.mark.parametrize(
    "tower_type, dtype, native, fuses",
    [("ModifiedResNet", torch.float32, False, True), ("ModifiedResNet", torch.bfloat16, True, True),
     ("ModifiedResNet", torch.bfloat16, False, False), ("ModifiedResNet", torch.float16, True, False),
     ("VisionTransformer", torch.float32, True, False), ("VisionTransformer", torch.bfloat16, True, False)],
)  # fmt: skip
def test_onednn_graph_fuses_resnet_towers_in_float32_and_in_native_bfloat16(monkeypatch, tower_type, dtype, native,
                                                                            fuses):
    """fuses_on_cpu: open_clip's ResNet towers (class ModifiedResNet) fuse in float32 on any CPU and in bfloat16 only
    where the CPU has native bfloat16; float16 and ViT towers never."""
    from fudrl_utils import hardware, tower

    monkeypatch.setattr(hardware, "cpu_has_bf16", lambda: native)
    visual = type(tower_type, (), {})()
    assert tower.fuses_on_cpu(visual, dtype) is fuses


@pytest.mark.parametrize(
    "device, dtype, native, warned",
    [("cpu", torch.bfloat16, False, True), ("cpu", torch.bfloat16, True, False), ("cpu", torch.float32, False, False),
     ("cpu", torch.float16, False, False), ("cuda", torch.bfloat16, False, False)],
)  # fmt: skip
def test_emulated_bfloat16_is_warned_only_on_a_cpu_without_it(monkeypatch, capsys, device, dtype, native, warned):
    """emulated_bf16_warning: one WARNING line, naming the emulation, the slowdown and `--vlm-dtype auto`, exactly
    for bfloat16 on a CPU without native bfloat16; nothing otherwise (another dtype, a CPU with it, a GPU)."""
    from fudrl_utils import hardware, tower

    monkeypatch.setattr(hardware, "cpu_has_bf16", lambda: native)
    tower.emulated_bf16_warning(torch.device(device), dtype)
    out = capsys.readouterr().out
    if warned:
        assert out.startswith("WARNING: --vlm-dtype bfloat16 on a CPU without native bfloat16 is emulated")
        assert "many times slower than in float32" in out and "--vlm-dtype auto picks float32" in out
        assert out.count("\n") == 1
    else:
        assert out == ""


# ---------------------------------------------------------------------------------------------------------------
# checkpoint: the rings' row files, the objects' states, the RNG states, Checkpointer.save / restore


class Rows:
    """A ring of `size` slots whose row c holds the value c in each field (x: float32, `dtype` for the field y):
    the state dict of a ring (size, count, rows: the filled slots in slot order)."""

    def __init__(self, size: int, dtype=torch.float32, fields=("x",)):
        self.size, self.count, self.fields = size, 0, fields
        self.data = {f: torch.full((size,), -1, dtype=torch.float32 if f == "x" else dtype) for f in fields}

    def add(self, n: int) -> None:
        rows = torch.arange(self.count, self.count + n)
        for value in self.data.values():
            value[rows % self.size] = rows.to(value.dtype)
        self.count += n

    def state_dict(self) -> dict:
        return {"size": self.size, "count": self.count,
                "rows": {f: v[: min(self.count, self.size)] for f, v in self.data.items()}}

    def load_state_dict(self, state: dict) -> None:
        self.count = state["count"]
        for f, v in state["rows"].items():
            self.data[f][: len(v)] = v


@dataclass
class CheckpointArgs:  # what a checkpoint records of a run's arguments
    seed: int = 0
    save_model: bool = True
    keep_checkpoint: bool = False


def write_ckpt(run_dir, rows, serial: int, **rings) -> tuple:
    return checkpoint.write_checkpoint(run_dir, rows, serial, checkpoint.capture(rings), "sac_x", CheckpointArgs(),
                                       {"loop": {"global_step": serial}})


def test_a_run_that_ends_at_the_rings_last_slot_is_one_run_of_slots():
    """Rows 2-5 of a ring of 6 slots fill slots 2-5 and end at its last slot: one run (2, 6, 0), no wrap; rows 4-7
    wrap: slots 4-5 then slots 0-1 from the run's third row, [(4, 6, 0), (0, 2, 2)]."""
    assert checkpoint._pieces(2, 6, 6) == [(2, 6, 0)]
    assert checkpoint._pieces(4, 8, 6) == [(4, 6, 0), (0, 2, 2)]


class OnTheGpu:
    """A ring field as a CUDA tensor looks to checkpoint._slots: its device type, slicing, and .cpu() (here a copy of
    the CPU tensor it wraps, where CUDA would copy from the card)."""
    device = torch.device("cuda")

    def __init__(self, rows: torch.Tensor):
        self.rows = rows

    def __getitem__(self, index):
        return OnTheGpu(self.rows[index])

    def cpu(self) -> torch.Tensor:
        return self.rows.clone()


def test_a_gpu_rings_rows_are_copied_to_the_cpu_in_their_slots_order():
    """Rows 2-4 of a GPU ring of 10 slots (slot c holds 10 c) lie in one run of slots: 20, 30, 40, copied off the
    card into a tensor of their own."""
    rows = checkpoint._slots(OnTheGpu(torch.arange(10) * 10), 2, 5, 10)
    assert isinstance(rows, torch.Tensor) and rows.tolist() == [20, 30, 40]


def test_a_row_file_holds_only_its_rows_in_storage_of_their_own_also_in_bfloat16(tmp_path):
    """A ring of 1000 float32 slots with 10 rows added since the last checkpoint: the row file's tensor owns a
    storage of 10 x 4 = 40 bytes, not the ring's 4000 (torch.save of a slice writes the whole storage). A bfloat16
    field (NumPy has none) comes back with its dtype and values (rows 0-3: 0, 1, 2, 3, exact in bfloat16), and an
    int64 field read back stays int64 (the rows are not turned into float32)."""
    big, rows = Rows(1000), checkpoint.RingRows(tmp_path)
    big.add(1000)
    rows.listed = {"big": {"fields": ["x"], "files": [{"file": "old", "first": 0, "end": 990}]}}
    listing, nbytes = rows.write("big", big.state_dict(), 2)
    assert nbytes == 40 and listing["files"][-1] == {"file": "big.000002.pt", "first": 990, "end": 1000}
    part = torch.load(tmp_path / checkpoint.ROWS / "big.000002.pt", weights_only=True)
    assert part["rows"]["x"].untyped_storage().nbytes() == 40

    for dtype in (torch.bfloat16, torch.int64):
        ring, rows = Rows(6, dtype, fields=("x", "y")), checkpoint.RingRows(tmp_path / str(dtype))
        (tmp_path / str(dtype)).mkdir()
        ring.add(4)
        listing, _ = rows.write("ring", ring.state_dict(), 1)
        back = checkpoint.RingRows(tmp_path / str(dtype), {"ring": listing}).read("ring", ring.state_dict())
        assert back["y"].dtype == dtype and back["y"].tolist() == [0, 1, 2, 3], dtype
        assert back["x"].dtype == torch.float32


def test_a_checkpoint_returns_the_bytes_of_all_new_rows_and_keeps_the_rows_out_of_checkpoint_pt(tmp_path):
    """Two rings of float32 rows, 4 and 3 new rows: 4 x 4 + 3 x 4 = 28 bytes written, in seconds between 0 and a
    minute. checkpoint.pt holds each ring's state dict without its rows (those are in the row files). A second
    checkpoint with no new row writes 0 bytes. A file whose rows are all overwritten goes: a ring of 6 slots with rows
    0-3 in a first file and rows 4-9 in a second has slots 4, 5, 0-3 = rows 4-9 (count - size = 4 = the first file's
    end), so only the second file is listed."""
    a, b, rows = Rows(6), Rows(6), checkpoint.RingRows(tmp_path)
    a.add(4)
    b.add(3)
    seconds, nbytes = write_ckpt(tmp_path, rows, 1, a=a, b=b)
    assert nbytes == 28 and 0 <= seconds < 60
    ckpt = checkpoint.load(str(tmp_path), "sac_x")
    assert ckpt["objects"]["a"] == {"size": 6, "count": 4} and ckpt["objects"]["b"] == {"size": 6, "count": 3}
    assert write_ckpt(tmp_path, rows, 2, a=a, b=b)[1] == 0
    assert rows.write("a", a.state_dict(), 3)[1] == 0
    a.add(6)
    write_ckpt(tmp_path, rows, 4, a=a, b=b)
    assert checkpoint.load(str(tmp_path), "sac_x")["rows"]["a"]["files"] == [
        {"file": "a.000004.pt", "first": 4, "end": 10}]


def test_row_files_holding_more_rows_than_the_ring_are_a_value_error_with_both_counts(tmp_path):
    """Files listed up to row 8 for a ring of 5 rows: "ring: the files hold 8 rows, the ring 5"."""
    ring = Rows(6)
    ring.add(5)
    rows = checkpoint.RingRows(tmp_path, {"ring": {"fields": ["x"], "files": [{"file": "f", "first": 0, "end": 8}]}})
    with pytest.raises(ValueError, match=r"^ring: the files hold 8 rows, the ring 5$"):
        rows.write("ring", ring.state_dict(), 2)


def listed_rows(tmp_path, files, count: int, size: int = 10):
    """RingRows.read of a ring of `size` slots and `count` rows, listed as the files (first, end)."""
    listing = {"fields": ["x"], "files": [{"file": f"ring.{i:06d}.pt", "first": s, "end": e}
                                          for i, (s, e) in enumerate(files, 1)]}
    return checkpoint.RingRows(tmp_path, {"ring": listing}).read("ring", {"size": size, "count": count})


@pytest.mark.parametrize("files, count", [
    ([(1, 4)], 4),  # row 0 of the 4 rows is in no file
    ([(0, 4), (5, 7)], 7),  # row 4 is in no file
    ([(0, 4), (4, 6)], 7),  # row 6 is in no file
    ([], 3),  # no file for 3 rows
])  # fmt: skip
def test_row_files_that_do_not_hold_every_row_of_the_ring_are_one_line(tmp_path, capsys, files, count):
    """A listing that leaves a row out (before its first file, between two files, after its last, or no file at all)
    is refused before any file is read: "lists row files of ring that do not hold its N rows"."""
    with pytest.raises(SystemExit):
        listed_rows(tmp_path, files, count)
    assert one_error_line(capsys.readouterr().err) == (
        f"error: --resume: checkpoint.pt lists row files of ring that do not hold its {count} rows")


def test_a_row_file_that_is_not_the_one_listed_is_one_line(tmp_path, capsys):
    """A row file whose header names other rows (first row 1, not 0), or whose header is right but which holds no
    rows, or which cannot be read: each one line naming checkpoint-rows/ring.000001.pt."""
    folder = tmp_path / checkpoint.ROWS
    folder.mkdir()
    for content, words in [({"ring": "ring", "first": 1, "end": 4, "rows": {"x": torch.zeros(3)}}, "is not the file"),
                           ({"ring": "ring", "first": 0, "end": 4}, "is not the file")]:
        torch.save(content, folder / "ring.000001.pt")
        with pytest.raises(SystemExit):
            listed_rows(tmp_path, [(0, 4)], 4)
        assert one_error_line(capsys.readouterr().err) == (
            "error: --resume: checkpoint-rows/ring.000001.pt is not the file checkpoint.pt lists")
    (folder / "ring.000001.pt").write_bytes(b"not a torch file")
    with pytest.raises(SystemExit):
        listed_rows(tmp_path, [(0, 4)], 4)
    assert one_error_line(capsys.readouterr().err).startswith(
        "error: --resume: cannot read checkpoint-rows/ring.000001.pt (")


def test_row_files_are_read_memory_mapped(tmp_path, monkeypatch):
    """A resume reads each row file memory-mapped (torch.load's mmap=True): a replay buffer's 1.2 GB of rows are not
    held in memory a second time beside the ring they are copied into."""
    ring, rows = Rows(6), checkpoint.RingRows(tmp_path)
    ring.add(4)
    listing, _ = rows.write("ring", ring.state_dict(), 1)
    real, seen = torch.load, []
    monkeypatch.setattr(torch, "load", lambda *a, **k: seen.append(k.get("mmap")) or real(*a, **k))
    checkpoint.RingRows(tmp_path, {"ring": listing}).read("ring", ring.state_dict())
    assert seen == [True]


def test_every_object_that_differs_is_named_in_the_one_line(capsys):
    """Objects none (absent from the run), a and b; the checkpoint holds no part a and b without its `count`: the line
    names both, in order, "a is missing, b.count is missing" (an absent object is skipped, not the end of the
    check)."""
    b = Rows(6).state_dict()
    del b["count"]
    with pytest.raises(SystemExit):
        checkpoint.refuse_other_states({"none": None, "a": Rows(6), "b": Rows(6)}, {"b": checkpoint._entries(b)})
    assert one_error_line(capsys.readouterr().err) == (
        "error: --resume: the checkpoint's a is missing, b.count is missing: it was written by another version of the "
        "code, which this one cannot resume")


def test_the_cuda_generators_are_saved_and_put_back_only_where_there_is_cuda(monkeypatch):
    """rng_state holds CUDA's generators where CUDA is available, None where not; set_rng_state puts them back only
    where the state holds some and CUDA is available (a CPU run's checkpoint resumed on a GPU, or a GPU run's on a
    CPU, leaves CUDA's generators alone). CUDA is stood in for by a list of one state, "S"."""
    put = []
    monkeypatch.setattr(torch.cuda, "get_rng_state_all", lambda: ["S"])
    monkeypatch.setattr(torch.cuda, "set_rng_state_all", put.append)
    for available in (False, True):
        monkeypatch.setattr(torch.cuda, "is_available", lambda: available)
        state = checkpoint.rng_state()
        assert state["cuda"] == (["S"] if available else None)
        for cuda in (None, ["S"]):
            checkpoint.set_rng_state({**state, "cuda": cuda})
    assert put == [["S"]]


class Stdout(io.StringIO):
    """sys.stdout that records whether each write was flushed."""

    def __init__(self):
        super().__init__()
        self.flushed = []

    def flush(self):
        self.flushed.append(self.getvalue())


def test_checkpointer_numbers_its_checkpoints_says_each_at_once_and_resumes(tmp_path, monkeypatch, capsys):
    """Two checkpoints of a run: serials 1 and 2 (row files ring.000001.pt of rows 0-3 and ring.000002.pt of the
    375,000 rows added since), each announced in a line flushed at once: "checkpoint at step 1,000 (..., 0 MB of new
    rows)" then, 375,000 float32 rows = 1,500,000 bytes = 1.5 MB, rounded to "2 MB"; agent.pt holds the step of the
    last one. A restore puts the ring back and says "resumed at step 2,000 (episode 4)". (MuJoCo's state is stood in
    for: no env here.)"""
    monkeypatch.setattr(checkpoint, "env_state", lambda env: {"mj": np.zeros(2)})
    monkeypatch.setattr(checkpoint, "set_env_state", lambda env, state: None)
    ring = Rows(400_000)
    args = CheckpointArgs()
    agent = {"actor": torch.nn.Linear(2, 1)}
    saver = checkpoint.Checkpointer(tmp_path, "scripts/sac_x.py", args, None, {"ring": ring}, agent, (2, 1, None))
    out = Stdout()
    monkeypatch.setattr("sys.stdout", out)
    ring.add(4)
    saver.save(1000, {"log_rows": 2})
    ring.add(375_000)
    saver.save(2000, {"log_rows": 4})
    monkeypatch.undo()
    lines = out.getvalue().splitlines()
    assert [re.sub(r"\(\d+\.\d s, ", "(S s, ", line) for line in lines] == [
        "checkpoint at step 1,000 (S s, 0 MB of new rows)", "checkpoint at step 2,000 (S s, 2 MB of new rows)"]
    assert out.flushed[-1] == out.getvalue() and lines[0] + "\n" in out.flushed
    ckpt = checkpoint.load(str(tmp_path), "sac_x")
    assert ckpt["serial"] == 2 and [f["file"] for f in ckpt["rows"]["ring"]["files"]] == [
        "ring.000001.pt", "ring.000002.pt"]
    assert torch.load(tmp_path / "agent.pt", weights_only=True)["global_step"] == 2000

    monkeypatch.setattr(checkpoint, "set_env_state", lambda env, state: None)
    fresh = Rows(400_000)
    capsys.readouterr()
    loop = checkpoint.Checkpointer(tmp_path, "scripts/sac_x.py", args, None, {"ring": fresh}, agent,
                                   (2, 1, None)).restore(ckpt)
    assert loop == {"log_rows": 4, "global_step": 2000} and fresh.count == 375_004
    assert torch.equal(fresh.data["x"], ring.data["x"])
    assert capsys.readouterr().out == "resumed at step 2,000 (episode 4)\n"


# ---------------------------------------------------------------------------------------------------------------
# weights.clip_from_openai_state_dict, weights.check_runs


def open_clip_state_dict(vision: dict) -> dict:
    """The state dict of a small open_clip CLIP with QuickGELU (OpenAI's layout, key for key): the image tower
    `vision`, a one-layer text transformer of width 64 over 8 tokens of a 100-token vocabulary, 32-d embeddings."""
    from open_clip.model import CLIP, CLIPTextCfg, CLIPVisionCfg

    torch.manual_seed(0)
    text = CLIPTextCfg(context_length=8, vocab_size=100, width=64, heads=1, layers=1)
    return CLIP(embed_dim=32, vision_cfg=CLIPVisionCfg(**vision), text_cfg=text, quick_gelu=True).state_dict()


@pytest.mark.parametrize("vision", [
    dict(layers=(1, 2, 3, 4), width=8, image_size=32),  # a ResNet tower whose four stages all differ, on 32 px
    dict(layers=1, width=64, patch_size=32, image_size=32),  # a ViT of one 32-px patch
])  # fmt: skip
def test_the_architecture_is_read_off_the_state_dict_down_to_a_grid_of_one(vision):
    """The model built from a state dict has the architecture the state dict was written by: each ResNet stage its
    own number of blocks (1, 2, 3, 4), and an image size of 32 px from a positional embedding of 1 x 1 + 1 = 2 rows
    (a grid of one: ResNet's 32-px stride, or one 32-px patch), so every weight loads strictly, shape for shape."""
    sd = open_clip_state_dict(vision)
    model = weights.clip_from_openai_state_dict(sd)
    assert {k: v.shape for k, v in model.state_dict().items()} == {k: v.shape for k, v in sd.items()}
    size = model.visual.image_size
    assert (size if isinstance(size, tuple) else (size, size)) == (32, 32)


class Probe:
    """A model for check_runs: no preprocess_cfg on its image tower; records what it is given, and raises `error`
    on the image."""

    def __init__(self, error=None):
        self.visual, self.seen, self.error = object(), [], error

    def eval(self):
        return self

    def encode_text(self, tokens):
        self.seen.append(("text", tokens))

    def encode_image(self, images):
        self.seen.append(("image", tuple(images.shape)))
        if self.error is not None:
            raise self.error


def test_the_probe_is_one_image_of_224_px_without_a_preprocess_size():
    """An image tower that names no preprocessing size is probed with one 3 x 224 x 224 image (CLIP's default
    size), after one text."""
    probe = Probe()
    weights.check_runs(probe, lambda texts: texts, "w.pt")
    assert probe.seen[0][0] == "text" and probe.seen[1] == ("image", (1, 3, 224, 224))


@pytest.mark.parametrize("error, shown", [
    (RuntimeError("size mismatch for the grid\nsecond line"), "RuntimeError: size mismatch for the grid"),
    (RuntimeError(), "RuntimeError: RuntimeError"),  # no message: its kind
    (ValueError("x" * 250), "ValueError: " + "x" * 200),  # the first 200 characters
])  # fmt: skip
def test_weights_that_load_but_do_not_run_are_one_line_with_the_errors_first_line(error, shown, capsys):
    """The probe's error is shown as its kind and the first line of its message, at most 200 characters (the kind
    again where it has no message)."""
    with pytest.raises(SystemExit):
        weights.check_runs(Probe(error), lambda texts: texts, "w.pt")
    assert one_error_line(capsys.readouterr().err) == (
        f"error: --vlm-checkpoint: the weights of 'w.pt' load but do not run ({shown})")


# ---------------------------------------------------------------------------------------------------------------
# records.save_gif


def test_each_gif_frame_is_its_fast_octree_palette_not_the_median_cut(tmp_path):
    """Each frame of the GIF is the frame as PIL's fast octree quantizes it to 256 colours (the documented palette,
    ~1 ms a frame), pixel for pixel, not GIF's default median cut (which, on noise, gives other colours)."""
    from PIL import Image

    frames = [np.random.default_rng(t).integers(0, 256, (24, 32, 3), dtype=np.uint8) for t in range(2)]
    records.save_gif(frames, tmp_path / "a.gif")

    def quantized(frame, method):
        return np.asarray(Image.fromarray(frame).quantize(method=method).convert("RGB"))

    with Image.open(tmp_path / "a.gif") as gif:
        got = np.asarray(gif.convert("RGB"))
    assert np.array_equal(got, quantized(frames[0], Image.Quantize.FASTOCTREE))
    assert not np.array_equal(got, quantized(frames[0], Image.Quantize.MEDIANCUT))


# ---------------------------------------------------------------------------------------------------------------
# checkpoint.load: what a resume refuses, and how every file is read


def saved_checkpoint(run_dir, **entries):
    """checkpoint.pt of a run of sac_x in this code's format, with `entries` over the usual ones."""
    run_dir.mkdir(exist_ok=True)
    torch.save({"format": checkpoint.FORMAT, "script": "sac_x", "args": {"seed": 0}, "rows": {}, **entries},
               run_dir / checkpoint.CHECKPOINT)
    return str(run_dir)


def refusal(capsys, run_dir: str) -> str:
    with pytest.raises(SystemExit):
        checkpoint.load(run_dir, "sac_x")
    return one_error_line(capsys.readouterr().err).removeprefix(f"error: --resume {run_dir!r}: ")


def test_a_checkpoint_without_arguments_or_of_another_format_or_missing_row_files_is_one_line(tmp_path, capsys):
    """checkpoint.pt with no run's arguments; in a format of a later code (fudrl-checkpoint/3: the line names it);
    listing two row files that are gone (both named, "are" not there)."""
    run_dir = tmp_path / "run"
    torch.save({"format": checkpoint.FORMAT, "script": "sac_x"}, run_dir.mkdir() or run_dir / "checkpoint.pt")
    assert refusal(capsys, str(run_dir)) == "cannot read checkpoint.pt (it holds no run's arguments)"
    assert refusal(capsys, saved_checkpoint(run_dir, format="fudrl-checkpoint/3")) == (
        "checkpoint.pt is in the format fudrl-checkpoint/3, which this code does not resume (it writes "
        "fudrl-checkpoint/2); finish the run with the version of the code that wrote it, or start it again")
    listing = {name: {"fields": ["x"], "files": [{"file": f"{name}.000001.pt", "first": 0, "end": 1}]}
               for name in ("a", "b")}
    assert refusal(capsys, saved_checkpoint(run_dir, rows=listing)) == (
        "checkpoint.pt needs checkpoint-rows/a.000001.pt, checkpoint-rows/b.000001.pt, which are not there")


def test_an_error_reading_a_file_is_its_kind_and_the_first_200_characters_of_its_message(tmp_path, monkeypatch,
                                                                                         capsys):
    """A row file whose read raises RuntimeError("y" * 250), and a checkpoint.pt whose decode raises
    ValueError("z" * 250): each line says the kind and the message's first 200 characters."""
    run_dir = saved_checkpoint(tmp_path / "run")
    monkeypatch.setattr(checkpoint, "decode", lambda obj: (_ for _ in ()).throw(ValueError("z" * 250)))
    assert refusal(capsys, run_dir) == f"cannot read checkpoint.pt (ValueError: {'z' * 200})"
    monkeypatch.setattr(torch, "load", lambda *a, **k: (_ for _ in ()).throw(RuntimeError("y" * 250)))
    with pytest.raises(SystemExit):
        listed_rows(tmp_path, [(0, 4)], 4)
    assert one_error_line(capsys.readouterr().err) == (
        f"error: --resume: cannot read checkpoint-rows/ring.000001.pt (RuntimeError: {'y' * 200})")


def test_every_file_is_loaded_weights_only_onto_the_cpu_even_where_torch_would_default_otherwise(
        tmp_path, monkeypatch, capsys):
    """checkpoint.pt and the row files are loaded with weights_only=True even under
    TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1 (which turns off torch's own default, weights-only, where a call does not say
    it): a checkpoint.pt whose pickle would run a command is refused, the command not run. And onto the CPU
    (map_location="cpu"): a GPU run's checkpoint resumes on a machine without one."""
    from conftest import Payload

    monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    marker = tmp_path / "MARKER"
    run_dir = saved_checkpoint(tmp_path / "run", evil=Payload(marker))
    assert refusal(capsys, run_dir).startswith("checkpoint.pt holds objects a safe load refuses")
    assert not marker.exists()
    real, seen = torch.load, []
    monkeypatch.setattr(torch, "load", lambda *a, **k: seen.append(k.get("map_location")) or real(*a, **k))
    checkpoint.load(saved_checkpoint(tmp_path / "good"), "sac_x")
    ring, rows = Rows(6), checkpoint.RingRows(tmp_path)
    ring.add(2)
    listing, _ = rows.write("ring", ring.state_dict(), 1)
    checkpoint.RingRows(tmp_path, {"ring": listing}).read("ring", ring.state_dict())
    assert seen == ["cpu", "cpu"]


def test_a_checkpoint_that_cannot_be_stored_safely_names_checkpoint_pt(tmp_path):
    """A state holding a NumPy array of Python objects is refused at the save, the error naming where in checkpoint.pt:
    checkpoint.pt['loop']['bad']."""
    state = {"loop": {"bad": np.array([object()], dtype=object)}}
    with pytest.raises(TypeError, match=r"^checkpoint\.pt\['loop'\]\['bad'\]: a NumPy array of Python objects cannot be stored safely"):
        checkpoint.save_checkpoint(tmp_path, "sac_x", CheckpointArgs(), state)
