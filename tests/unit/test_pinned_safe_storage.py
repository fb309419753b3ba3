"""fudrl_utils/safe_storage.py's encode and decode, beyond tests/unit/test_pinned_storage.py: the bytes encode
writes, what it refuses and in which words, state-dict metadata, zero-byte dtypes, and containers kept as they are.
Every expected value is worked out by hand (IEEE 754 bit patterns, the module's messages as its docstrings state)."""
from collections import OrderedDict
from fractions import Fraction

import numpy as np
import pytest
import torch

from fudrl_utils import safe_storage


def test_an_array_and_a_scalar_are_stored_as_their_bytes_in_one_flat_uint8_tensor():
    """encode writes the bytes of any array, whatever its number of dimensions, as one 1-D uint8 tensor: a 2 x 3
    int16 array 0..5 is 12 bytes, each value low byte first (0,0, 1,0, ..., 5,0); a float32 scalar 2.5 (0x40200000)
    is the 4 bytes 00 00 20 40 under the tag "scalar" with shape []. Both decode back (the line that flattens the
    array before its byte view)."""
    array = np.arange(6, dtype=np.int16).reshape(2, 3)
    entry = safe_storage.encode(array)
    assert entry["__numpy__"] == "array" and entry["dtype"] == "<i2" and entry["shape"] == [2, 3]
    assert entry["bytes"].dtype == torch.uint8 and tuple(entry["bytes"].shape) == (12,)
    assert entry["bytes"].tolist() == [0, 0, 1, 0, 2, 0, 3, 0, 4, 0, 5, 0]
    assert np.array_equal(safe_storage.decode(entry), array)

    scalar = safe_storage.encode(np.float32(2.5))
    assert scalar["__numpy__"] == "scalar" and scalar["dtype"] == "<f4" and scalar["shape"] == []
    assert tuple(scalar["bytes"].shape) == (4,) and scalar["bytes"].tolist() == [0, 0, 0x20, 0x40]
    back = safe_storage.decode(scalar)
    assert type(back) is np.float32 and back == 2.5


def test_a_zero_byte_dtype_decodes_to_an_empty_buffer_array_of_its_shape_and_dtype():
    """A structured dtype with no fields (np.dtype([]), itemsize 0) has no bytes at all: 3 of them encode to 0 bytes
    with shape [3], and decode gives back an array of shape (3,) of that same dtype, not float64 and not an error
    from viewing 0 bytes as it (the line `... if dtype.itemsize else np.empty(shape, dtype)`)."""
    empty_dtype = np.dtype([])
    entry = safe_storage.encode(np.zeros(3, empty_dtype))
    assert entry["shape"] == [3] and entry["bytes"].numel() == 0
    back = safe_storage.decode(entry)
    assert isinstance(back, np.ndarray) and back.shape == (3,) and back.dtype == empty_dtype
    scalar = safe_storage.decode({"__numpy__": "scalar", "dtype": [], "shape": [],
                                  "bytes": torch.zeros(0, dtype=torch.uint8)})
    assert type(scalar) is np.void and scalar.dtype == empty_dtype


def test_a_scalar_entry_is_a_numpy_scalar_even_with_a_shape_of_one_element():
    """The tag decides: a "scalar" entry whose shape is [1] or [1, 1] (one value, as a file from elsewhere may write
    it) still decodes to the NumPy scalar, not to an array: float32 0x40200000 is 2.5 (the line
    `array.reshape(())[()]`)."""
    for shape in ([1], [1, 1]):
        got = safe_storage.decode({"__numpy__": "scalar", "dtype": "<f4", "shape": shape,
                                   "bytes": torch.tensor([0, 0, 0x20, 0x40], dtype=torch.uint8)})
        assert type(got) is np.float32 and got == 2.5, shape


def test_a_state_dicts_metadata_is_kept_through_encode_and_decode():
    """An OrderedDict with `_metadata` (what nn.Module.state_dict returns, the version per submodule) that holds a
    NumPy value is rebuilt by encode and by decode: the new OrderedDict carries the same `_metadata`."""
    state = OrderedDict([("w", torch.ones(2)), ("rng", np.arange(3, dtype=np.int64))])
    state._metadata = OrderedDict([("", {"version": 1}), ("fc", {"version": 2})])
    encoded = safe_storage.encode(state)
    assert type(encoded) is OrderedDict and encoded is not state
    assert encoded._metadata == {"": {"version": 1}, "fc": {"version": 2}}
    decoded = safe_storage.decode(encoded)
    assert type(decoded) is OrderedDict and decoded._metadata == {"": {"version": 1}, "fc": {"version": 2}}
    assert decoded["rng"].tolist() == [0, 1, 2] and decoded["w"] is state["w"]
    plain = safe_storage.encode({"a": np.int8(1)})
    assert type(plain) is dict and not hasattr(plain, "_metadata")


def test_containers_without_numpy_values_are_returned_as_they_are():
    """encode's docstring: containers whose contents need no change are returned as they are; decode likewise: a
    list, a tuple, a dict and an OrderedDict of tensors, numbers and strings come back as the same objects (`is`)."""
    items = [[1, "a", torch.zeros(1)], (2.0, None), {"k": [3]}, OrderedDict([("x", (4,))])]
    for obj in items:
        assert safe_storage.encode(obj) is obj, obj
        assert safe_storage.decode(obj) is obj, obj
    nested = {"outer": [1, 2], "t": (3,)}
    back = safe_storage.decode(nested)
    assert back is nested and back["outer"] is nested["outer"] and back["t"] is nested["t"]


def test_a_list_with_a_numpy_value_is_rebuilt_as_its_own_type():
    """A list or tuple holding a NumPy value is a new list or tuple (the original is left as it was)."""
    original = [np.float64(1.5), 2]
    encoded = safe_storage.encode(original)
    assert type(encoded) is list and encoded is not original and type(original[0]) is np.float64
    assert type(safe_storage.encode((np.int32(1),))) is tuple


@pytest.mark.parametrize("key, name", [((1, 2), "tuple"), (frozenset(), "frozenset"), (Fraction(1, 2), "Fraction")])
def test_a_dict_key_that_is_not_an_atom_is_refused_naming_its_type(key, name):
    """A dict key must be an atom (bool, int, float, complex, str, bytes, None, a torch dtype or device): a tuple,
    frozenset or Fraction key is a TypeError "WHERE: a dict key of type NAME", WHERE the path from the top."""
    with pytest.raises(TypeError) as caught:
        safe_storage.encode({"args": {key: 1}}, "checkpoint.pt")
    assert str(caught.value) == f"checkpoint.pt['args']: a dict key of type {name}"


def test_an_object_that_is_not_storable_is_named_by_its_module_and_class():
    """Anything else is a TypeError "WHERE: a MODULE.QUALNAME cannot be stored safely": a Fraction at index 1 of the
    list under "loop" is "state['loop'][1]: a fractions.Fraction ..."; a set is "builtins.set"."""
    with pytest.raises(TypeError) as caught:
        safe_storage.encode({"loop": [0, Fraction(1, 3)]})
    assert str(caught.value) == "state['loop'][1]: a fractions.Fraction cannot be stored safely"
    with pytest.raises(TypeError) as caught:
        safe_storage.encode({1}, "x")
    assert str(caught.value) == "x: a builtins.set cannot be stored safely"
