"""A strict reader and writer of the safetensors format, in plain Python and torch.

The learned denoiser's weights ship in this format because reading it runs no code from
the file (unlike a pickle) and needs no package beyond torch. A file is

* 8 bytes: N, the header's length, an unsigned little-endian 64-bit integer;
* N bytes: the header, a UTF-8 JSON object (padded with spaces to a multiple of 8)
  mapping each tensor's name to ``{"dtype": "F32", "shape": [2, 3],
  "data_offsets": [begin, end]}``, plus an optional ``"__metadata__"`` object of
  string → string;
* the data: each tensor's bytes, row-major and little-endian, at ``[begin, end)`` of
  this buffer.

:func:`decode_safetensors` accepts a file only when everything in it is consistent: the
header length lies within the file and :data:`MAX_HEADER_BYTES`, the header is one JSON
object without duplicate keys, each dtype is one of :data:`DTYPES`, each shape a list of
non-negative integers, each byte range holds exactly dtype size × elements bytes, and the
ranges tile the data with no overlap, gap or trailing byte. Anything else raises a
:class:`~torchpt.errors.TensorFileError` naming the file, the tensor or key and the
problem; the file's text is never echoed beyond the offending key's name.

:func:`encode_safetensors` writes what the reference implementation (the ``safetensors``
package) writes for the same tensors, byte for byte: tensors ordered by dtype (widest
first, then by name), compact JSON, the header padded with spaces to a multiple of 8
(its metadata in the order given; the package's own order of several metadata keys is
not fixed).
"""

from __future__ import annotations

import json
import math
import os
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import torch

from torchpt.errors import TensorFileError

__all__ = ["DTYPES", "MAX_DIMS", "MAX_HEADER_BYTES", "TensorFile", "decode_safetensors", "encode_safetensors",
           "read_safetensors", "write_safetensors"]

#: The header's dtype names and their torch dtypes, in the reference implementation's
#: order of dtypes (a file lists the later ones first).
DTYPES: dict[str, torch.dtype] = {
    "BOOL": torch.bool, "U8": torch.uint8, "I8": torch.int8, "F8_E5M2": torch.float8_e5m2,
    "F8_E4M3": torch.float8_e4m3fn, "I16": torch.int16, "U16": torch.uint16, "F16": torch.float16,
    "BF16": torch.bfloat16, "I32": torch.int32, "U32": torch.uint32, "F32": torch.float32,
    "F64": torch.float64, "I64": torch.int64, "U64": torch.uint64,
}
_NAMES = {dt: name for name, dt in DTYPES.items()}
_RANK = {name: i for i, name in enumerate(DTYPES)}
#: The largest header accepted (the reference implementation's bound), so that a
#: corrupt length cannot make the reader allocate gigabytes before failing.
MAX_HEADER_BYTES = 100_000_000
#: The most dimensions a tensor may have (torch's own bound for most operations).
MAX_DIMS = 64
_METADATA = "__metadata__"
_FIELDS = {"dtype", "shape", "data_offsets"}


@dataclass(frozen=True)
class TensorFile:
    """What a safetensors file holds.

    Attributes:
        tensors: name → tensor on the CPU, of the file's dtype and shape (each owns its
            memory), in the order of the tensors' bytes in the file.
        metadata: the header's ``__metadata__`` (str → str); empty when it has none.
    """

    tensors: dict[str, torch.Tensor]
    metadata: dict[str, str]


def _key(name: str) -> str:
    """A key from a file, quoted and shortened for a message."""
    return repr(name if len(name) <= 64 else name[:64] + "…")


def _little_endian(raw: torch.Tensor, itemsize: int) -> torch.Tensor:
    """The bytes ``raw`` (uint8, whole elements of ``itemsize`` bytes) in little-endian
    order; on a big-endian machine each element's bytes are reversed (an involution, so
    the same call serves reading and writing)."""
    if sys.byteorder == "little" or itemsize == 1:
        return raw
    return raw.view(-1, itemsize).flip(1).reshape(-1)


# ---------------------------------------------------------------------------- writing
def encode_safetensors(tensors: Mapping[str, torch.Tensor], metadata: Mapping[str, str] | None = None,
                       *, name: str = "<tensors>") -> bytes:
    """The safetensors bytes of ``tensors`` (any device; written from the CPU) and
    ``metadata`` (None: no ``__metadata__`` entry). ``name`` labels errors: a non-string
    name or metadata entry, the reserved name ``__metadata__``, or a dtype outside
    :data:`DTYPES` raise :class:`~torchpt.errors.TensorFileError`."""
    entries = []
    for key, t in tensors.items():
        if not isinstance(key, str) or key == _METADATA:
            raise TensorFileError(f"{name}: tensor name {key!r}: a string other than {_METADATA!r} is needed")
        if not isinstance(t, torch.Tensor) or t.is_sparse or t.dtype not in _NAMES:
            what = t.dtype if isinstance(t, torch.Tensor) else type(t).__name__
            raise TensorFileError(f"{name}: tensor {key!r}: a dense tensor of one of the dtypes "
                                  f"{', '.join(map(str, _NAMES))} is needed, got {what}")
        entries.append((key, t))
    entries.sort(key=lambda e: (-_RANK[_NAMES[e[1].dtype]], e[0]))
    header: dict[str, object] = {}
    if metadata is not None:
        bad = [k for k, v in metadata.items() if not (isinstance(k, str) and isinstance(v, str))]
        if bad:
            raise TensorFileError(f"{name}: metadata {bad[0]!r}: keys and values must be strings")
        header[_METADATA] = dict(metadata)
    chunks, offset = [], 0
    for key, t in entries:
        t = t.detach().to("cpu").resolve_neg().contiguous()
        raw = _little_endian(t.reshape(-1).view(torch.uint8), t.element_size())
        data = raw.numpy().tobytes()
        header[key] = {"dtype": _NAMES[t.dtype], "shape": list(t.shape), "data_offsets": [offset, offset + len(data)]}
        chunks.append(data)
        offset += len(data)
    text = json.dumps(header, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
    text += b" " * (-len(text) % 8)
    return len(text).to_bytes(8, "little") + text + b"".join(chunks)


def write_safetensors(path: str | os.PathLike, tensors: Mapping[str, torch.Tensor],
                      metadata: Mapping[str, str] | None = None) -> Path:
    """Write :func:`encode_safetensors` of ``tensors`` and ``metadata`` to ``path``
    atomically (the folder must exist); returns the path."""
    from torchpt.io.atomic import atomic_path

    p = Path(path)
    data = encode_safetensors(tensors, metadata, name=str(p))
    with atomic_path(p) as tmp:
        tmp.write_bytes(data)
    return p


# ---------------------------------------------------------------------------- reading
class _Duplicate(ValueError):
    def __init__(self, key: str) -> None:
        super().__init__(key)
        self.key = key


def _no_duplicates(pairs: list[tuple[str, object]]) -> dict[str, object]:
    out: dict[str, object] = {}
    for k, v in pairs:
        if k in out:
            raise _Duplicate(k)
        out[k] = v
    return out


class _Constant(ValueError):
    """NaN, Infinity or -Infinity, which Python's parser accepts and JSON does not."""


def _reject_constant(token: str) -> None:
    raise _Constant(token)


def _int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 2**63


def _num(v: int) -> str:
    """An integer for a message, however large (a product of shape entries may be)."""
    return str(v) if v < 2**63 else "more than 2**63"


def _parse_header(header: bytes, data_bytes: int, name: str) -> tuple[dict[str, tuple[str, list[int], int, int]],
                                                                       dict[str, str]]:
    """The checked header of a file whose data are ``data_bytes`` long: name → (dtype,
    shape, begin, end) in the order of the bytes, and the metadata."""
    if not header.startswith(b"{"):
        raise TensorFileError(f"{name}: not a safetensors file: the header is not a JSON object")
    try:
        text = header.decode("utf-8")
    except UnicodeDecodeError as e:
        raise TensorFileError(f"{name}: the header is not UTF-8 (byte {8 + e.start})") from None
    try:
        doc = json.loads(text, object_pairs_hook=_no_duplicates, parse_constant=_reject_constant)
    except _Duplicate as e:
        raise TensorFileError(f"{name}: the header names {_key(e.key)} twice") from None
    except _Constant as e:
        raise TensorFileError(f"{name}: the header is not valid JSON ({e} is not a JSON number)") from None
    except json.JSONDecodeError as e:
        raise TensorFileError(f"{name}: the header is not valid JSON ({e.msg} at byte {8 + e.pos})") from None
    except (ValueError, RecursionError) as e:
        raise TensorFileError(f"{name}: the header is not valid JSON ({type(e).__name__})") from None
    if not isinstance(doc, dict):
        raise TensorFileError(f"{name}: the header is not a JSON object")
    metadata = doc.pop(_METADATA, {})
    if not isinstance(metadata, dict):
        raise TensorFileError(f"{name}: {_METADATA!r} must be an object of strings")
    for k, v in metadata.items():
        if not isinstance(v, str):
            raise TensorFileError(f"{name}: metadata {_key(k)}: the value must be a string")
    infos = {}
    for key, info in doc.items():
        where = f"{name}: tensor {_key(key)}"
        if not isinstance(info, dict) or set(info) != _FIELDS:
            raise TensorFileError(f"{where}: needs exactly the fields dtype, shape and data_offsets")
        dtype, shape, offsets = info["dtype"], info["shape"], info["data_offsets"]
        if not isinstance(dtype, str) or dtype not in DTYPES:
            raise TensorFileError(f"{where}: dtype is not one of {', '.join(DTYPES)}")
        if not isinstance(shape, list) or len(shape) > MAX_DIMS or not all(_int(s) for s in shape):
            raise TensorFileError(f"{where}: shape must be a list of at most {MAX_DIMS} integers in [0, 2**63)")
        if not (isinstance(offsets, list) and len(offsets) == 2 and all(_int(o) for o in offsets)
                and offsets[0] <= offsets[1]):
            raise TensorFileError(f"{where}: data_offsets must be [begin, end] with 0 <= begin <= end < 2**63")
        begin, end = offsets
        if end > data_bytes:
            raise TensorFileError(f"{where}: data_offsets end at byte {end}, past the {data_bytes} bytes of data")
        numel = math.prod(shape)
        want = numel * DTYPES[dtype].itemsize
        if end - begin != want:
            raise TensorFileError(f"{where}: data_offsets span {end - begin} bytes; {_num(numel)} elements of "
                                  f"{dtype} need {_num(want)}")
        infos[key] = (dtype, shape, begin, end)
    ordered = dict(sorted(infos.items(), key=lambda kv: (kv[1][2], kv[1][3])))
    at, last = 0, None
    for key, (_, _, begin, end) in ordered.items():
        if begin < at:
            raise TensorFileError(f"{name}: tensor {_key(key)}: its bytes {begin}..{end} overlap those of "
                                  f"tensor {_key(last)}")
        if begin > at:
            raise TensorFileError(f"{name}: bytes {at}..{begin} of the data belong to no tensor (before "
                                  f"tensor {_key(key)})")
        at, last = end, key
    if at != data_bytes:
        raise TensorFileError(f"{name}: the last {data_bytes - at} bytes of the data belong to no tensor")
    return ordered, metadata


def decode_safetensors(data: bytes, *, name: str = "<bytes>", max_header_bytes: int = MAX_HEADER_BYTES) -> TensorFile:
    """The tensors and metadata of the safetensors bytes ``data`` (``name`` labels errors),
    checked as the module doc describes."""
    header, payload = _split(data, name, max_header_bytes)
    return _tensors(*_parse_header(header, len(payload), name), payload, name)


def _split(data: bytes, name: str, max_header_bytes: int = MAX_HEADER_BYTES) -> tuple[bytes, bytes]:
    """``data`` cut into (header, data), the header length checked."""
    n = _header_length(data[:8], len(data), name, max_header_bytes)
    return data[8:8 + n], data[8 + n:]


def _header_length(first: bytes, size: int, name: str, max_header_bytes: int = MAX_HEADER_BYTES) -> int:
    """The header length the first 8 bytes of a ``size``-byte file give, checked."""
    if size < 8:
        raise TensorFileError(f"{name}: truncated: {size} bytes, not even the 8-byte header length")
    n = int.from_bytes(first, "little")
    if n > max_header_bytes:
        raise TensorFileError(f"{name}: not a safetensors file: a header length of {n} bytes is over the "
                              f"limit of {max_header_bytes}")
    if n > size - 8:
        raise TensorFileError(f"{name}: truncated: the header length is {n} bytes but only {size - 8} follow")
    return n


def _tensors(infos: dict[str, tuple[str, list[int], int, int]], metadata: dict[str, str], payload: bytes,
             name: str) -> TensorFile:
    """The tensors of the data ``payload`` that the checked header ``infos`` describes."""
    out = {}
    for key, (dtype, shape, begin, end) in infos.items():
        dt = DTYPES[dtype]
        if begin == end:
            out[key] = torch.empty(shape, dtype=dt)
            continue
        raw = _little_endian(torch.frombuffer(bytearray(payload[begin:end]), dtype=torch.uint8), dt.itemsize)
        if dt == torch.bool and bool((raw > 1).any()):
            raise TensorFileError(f"{name}: tensor {_key(key)}: BOOL bytes must be 0 or 1")
        out[key] = raw.view(dt).reshape(shape)
    return TensorFile(tensors=out, metadata=metadata)


def read_safetensors(path: str | os.PathLike, *, max_header_bytes: int = MAX_HEADER_BYTES) -> TensorFile:
    """The tensors and metadata of the safetensors file ``path`` (checked as the module
    doc describes: the header before any data is read). A missing or unreadable file
    raises :class:`~torchpt.errors.TensorFileError` too."""
    p = Path(path)
    name = str(p)
    try:
        with open(p, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            n = _header_length(f.read(8), size, name, max_header_bytes)
            header = f.read(n)
            if len(header) != n:
                raise TensorFileError(f"{name}: truncated while reading (the file changed)")
            infos, metadata = _parse_header(header, size - 8 - n, name)  # before reading the data
            payload = f.read()
    except FileNotFoundError:
        raise TensorFileError(f"{name}: file not found") from None
    except IsADirectoryError:
        raise TensorFileError(f"{name}: is a folder, not a file") from None
    except OSError as e:
        raise TensorFileError(f"{name}: cannot read: {e.strerror}") from None
    if len(payload) != size - 8 - n:
        raise TensorFileError(f"{name}: truncated while reading (the file changed)")
    return _tensors(infos, metadata, payload, name)
