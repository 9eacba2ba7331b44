"""The safetensors reader and writer: round trips, the reference package's bytes both
ways, and one hostile file per rule the reader checks."""

from __future__ import annotations

import json

import pytest
import torch

from torchpt.denoise.safetensors_file import (
    DTYPES,
    MAX_HEADER_BYTES,
    decode_safetensors,
    encode_safetensors,
    read_safetensors,
    write_safetensors,
)
from torchpt.errors import TensorFileError, TorchptError


def _all_dtypes() -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    out = {}
    for i, (name, dt) in enumerate(DTYPES.items()):
        raw = torch.randint(0, 256, (2, 3 + i % 3, 8 * dt.itemsize), generator=g, dtype=torch.uint8)
        t = raw.view(dt) if dt != torch.bool else raw % 2 == 1
        out[f"t.{name.lower()}"] = t
    return out


def _same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    """Equal names, dtypes, shapes and bytes (bytes, so NaNs of float8 compare too)."""
    return set(a) == set(b) and all(
        a[k].dtype == b[k].dtype and a[k].shape == b[k].shape
        and torch.equal(a[k].contiguous().reshape(-1).view(torch.uint8), b[k].contiguous().reshape(-1).view(torch.uint8))
        for k in a)


# ------------------------------------------------------------------- round trips
def test_roundtrip_of_every_dtype_and_odd_shapes(tmp_path):
    tensors = {**_all_dtypes(), "scalar": torch.tensor(2.5, dtype=torch.float64), "empty": torch.zeros(0, 4),
               "strided": torch.arange(24, dtype=torch.int32).view(4, 6).t(), "é \"quoted\"": torch.ones(1)}
    meta = {"z": "last given first", "a": "é\n\"\\ \u2028", "empty": ""}
    p = write_safetensors(tmp_path / "t.safetensors", tensors, meta)
    got = read_safetensors(p)
    assert _same(got.tensors, tensors) and got.metadata == meta
    assert got.tensors["strided"].is_contiguous() and got.tensors["scalar"].shape == ()
    assert _same(decode_safetensors(p.read_bytes()).tensors, tensors)
    # without metadata the header has no __metadata__ entry; with {} it has an empty one
    assert read_safetensors(write_safetensors(tmp_path / "n.safetensors", {"x": torch.ones(2)})).metadata == {}
    assert b'"__metadata__"' not in encode_safetensors({"x": torch.ones(2)})
    assert b'"__metadata__":{}' in encode_safetensors({"x": torch.ones(2)}, {})


def test_layout_is_the_documented_one():
    data = encode_safetensors({"b": torch.ones(3, dtype=torch.int16), "a": torch.full((2,), 0.5)}, {"k": "v"})
    n = int.from_bytes(data[:8], "little")
    assert n % 8 == 0 and len(data) == 8 + n + 6 + 8
    header = json.loads(data[8:8 + n])
    assert list(header) == ["__metadata__", "a", "b"]  # widest dtype first
    assert header["a"] == {"dtype": "F32", "shape": [2], "data_offsets": [0, 8]}
    assert header["b"] == {"dtype": "I16", "shape": [3], "data_offsets": [8, 14]}
    assert data[8 + n:8 + n + 4] == bytes.fromhex("0000003f")  # 0.5 as a little-endian float32


def test_writes_are_atomic_and_refuse_what_the_format_cannot_hold(tmp_path):
    p = tmp_path / "w.safetensors"
    write_safetensors(p, {"x": torch.ones(2)})
    before = p.read_bytes()
    for tensors, meta, message in (({"__metadata__": torch.ones(1)}, None, "__metadata__"),
                                   ({"c": torch.ones(2, dtype=torch.complex64)}, None, "tensor 'c'"),
                                   ({"x": [1.0]}, None, "tensor 'x'"),
                                   ({"x": torch.ones(1)}, {"k": 1}, "metadata 'k'")):
        with pytest.raises(TensorFileError, match=message) as e:
            write_safetensors(p, tensors, meta)
        assert str(e.value).startswith(str(p))
    assert p.read_bytes() == before  # a refused write leaves the old file
    with pytest.raises(TorchptError, match="does not exist"):
        write_safetensors(tmp_path / "no" / "w.safetensors", {"x": torch.ones(1)})
    assert sorted(q.name for q in tmp_path.iterdir()) == ["w.safetensors"]  # no temporary left


# ------------------------------------------------------------------- the reference package
def test_bytes_match_the_safetensors_package_both_ways(tmp_path):
    st = pytest.importorskip("safetensors.torch")
    from safetensors import safe_open

    tensors = {**_all_dtypes(), "scalar": torch.tensor(3.0), "empty": torch.zeros(0, 2, dtype=torch.int64)}
    for meta in (None, {"format": "pt"}):
        assert encode_safetensors(tensors, meta) == st.save(tensors, metadata=meta)
    # several metadata keys: the package orders them as it likes, so compare contents
    meta = {"format": "torchpt", "levels": "5", "note": "é \"x\""}
    ours = write_safetensors(tmp_path / "ours.safetensors", tensors, meta)
    assert _same(st.load_file(str(ours)), tensors)
    with safe_open(str(ours), "pt") as f:
        assert f.metadata() == meta
    theirs = tmp_path / "theirs.safetensors"
    st.save_file(tensors, str(theirs), metadata=meta)
    got = read_safetensors(theirs)
    assert _same(got.tensors, tensors) and got.metadata == meta


# ------------------------------------------------------------------- hostile files
def _raw(header: bytes | dict, data: bytes = b"", length: int | None = None) -> bytes:
    text = header if isinstance(header, bytes) else json.dumps(header).encode()
    return (len(text) if length is None else length).to_bytes(8, "little") + text + data


def _tensor(dtype="F32", shape=(2,), offsets=(0, 8)) -> dict:
    return {"dtype": dtype, "shape": list(shape), "data_offsets": list(offsets)}


GOOD = encode_safetensors({"w": torch.ones(2, 3), "b": torch.zeros(3)}, {"format": "x"})

HOSTILE = {
    "truncated": (GOOD[:5], "truncated: 5 bytes"),
    "header_over_the_limit": (_raw({}, length=MAX_HEADER_BYTES + 1), "over the limit"),
    "header_past_the_end": (_raw(b"{}", length=4096), "header length is 4096 bytes but only 2 follow"),
    "cut_data": (GOOD[:-4], "tensor 'w': data_offsets end at byte 36, past the 32 bytes"),
    "not_json": (_raw(b'{"w": {"dtype": F32}}'), "not valid JSON"),
    "nan": (_raw(b'{"w": {"dtype": "F32", "shape": [NaN], "data_offsets": [0, 0]}}'), "NaN"),
    "not_utf8": (_raw(b'{"\xff": 1}'), "not UTF-8"),
    "not_an_object": (_raw(b"[1, 2]"), "not a JSON object"),
    "leading_space": (_raw(b" {}"), "not a JSON object"),
    "duplicate": (_raw(b'{"w": {}, "w": {}}'), "names 'w' twice"),
    "metadata_type": (_raw({"__metadata__": {"k": 1}}), "metadata 'k'"),
    "metadata_list": (_raw({"__metadata__": ["k"]}), "__metadata__"),
    "fields": (_raw({"w": {"dtype": "F32", "shape": [0]}}), "tensor 'w': needs exactly the fields"),
    "extra_field": (_raw({"w": {**_tensor(shape=(0,), offsets=(0, 0)), "x": 1}}), "tensor 'w': needs exactly"),
    "bad_dtype": (_raw({"w": _tensor(dtype="F31")}, bytes(8)), "tensor 'w': dtype is not one of"),
    "negative_shape": (_raw({"w": _tensor(shape=(-2,))}, bytes(8)), "tensor 'w': shape"),
    "float_shape": (_raw({"w": _tensor(shape=(2.0,))}, bytes(8)), "tensor 'w': shape"),
    "bool_shape": (_raw({"w": _tensor(shape=(True, 2))}, bytes(8)), "tensor 'w': shape"),
    "too_many_dims": (_raw({"w": _tensor(shape=(1,) * 65, offsets=(0, 4))}, bytes(4)), "tensor 'w': shape"),
    "reversed_offsets": (_raw({"w": _tensor(offsets=(8, 0))}, bytes(8)), "tensor 'w': data_offsets must be"),
    "three_offsets": (_raw({"w": {**_tensor(), "data_offsets": [0, 4, 8]}}, bytes(8)), "data_offsets must be"),
    "out_of_bounds": (_raw({"w": _tensor(offsets=(4, 12))}, bytes(8)), "tensor 'w': data_offsets end at byte 12"),
    "wrong_byte_count": (_raw({"w": _tensor(shape=(3,))}, bytes(8)), "span 8 bytes; 3 elements of F32 need 12"),
    "huge_shape": (_raw({"w": _tensor(shape=(2**62, 2**62))}, bytes(8)), "need more than 2\\*\\*63"),
    "overlap": (_raw({"a": _tensor(), "b": _tensor(offsets=(4, 12))}, bytes(12)), "'b': its bytes 4..12 overlap"),
    "same_bytes": (_raw({"a": _tensor(), "b": _tensor()}, bytes(8)), "overlap those of tensor 'a'"),
    "gap": (_raw({"a": _tensor(), "b": _tensor(offsets=(12, 20))}, bytes(20)), "bytes 8..12 of the data belong to no"),
    "trailing": (_raw({"a": _tensor()}, bytes(9)), "the last 1 bytes of the data belong to no tensor"),
    "bool_byte": (_raw({"m": _tensor(dtype="BOOL", shape=(2,), offsets=(0, 2))}, b"\x01\x02"), "'m': BOOL bytes"),
}


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_hostile_files_are_refused_naming_the_file(tmp_path, case):
    data, message = HOSTILE[case]
    p = tmp_path / f"{case}.safetensors"
    p.write_bytes(data)
    with pytest.raises(TensorFileError, match=message) as e:
        read_safetensors(p)
    text = str(e.value)
    assert text.startswith(f"{p}: ") and "\n" not in text and "Traceback" not in text
    assert e.value.__cause__ is None and (e.value.__context__ is None or e.value.__suppress_context__)
    with pytest.raises(TensorFileError, match=message):  # the bytes reader applies the same rules
        decode_safetensors(data, name=str(p))


def test_messages_do_not_echo_the_file():
    secret = "x" * 500
    data = _raw({"w" * 300: {"dtype": secret, "shape": [1], "data_offsets": [0, 4]}}, bytes(4))
    with pytest.raises(TensorFileError) as e:
        decode_safetensors(data, name="f.safetensors")
    assert secret[:20] not in str(e.value) and len(str(e.value)) < 300  # the key shortened, the value not shown


def test_missing_and_unreadable_files(tmp_path):
    with pytest.raises(TensorFileError, match="nope.safetensors: file not found"):
        read_safetensors(tmp_path / "nope.safetensors")
    with pytest.raises(TensorFileError, match="is a folder"):
        read_safetensors(tmp_path)
    small = tmp_path / "small.safetensors"
    small.write_bytes(GOOD)
    with pytest.raises(TensorFileError, match="over the limit of 16"):
        read_safetensors(small, max_header_bytes=16)
    assert _same(read_safetensors(small).tensors, {"w": torch.ones(2, 3), "b": torch.zeros(3)})
