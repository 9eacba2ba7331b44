"""Image read/write through OpenImageIO (EXR float/half with metadata, PNG 8-bit).

Writes are atomic (:mod:`torchpt.io.atomic`): a crash never leaves a truncated EXR behind.
"""

from __future__ import annotations

import os
import tempfile
import warnings
from pathlib import Path

import numpy as np

from torchpt.errors import ShapeError, TorchptError
from torchpt.io.atomic import atomic_path
from torchpt.limits import DEFAULT_LIMITS, Limits, host_memory_available, over_limit

#: The largest finite half float; ``write_image(half=True)`` clips larger values to it.
HALF_MAX = 65504.0
FLOAT32_MAX = float(np.finfo(np.float32).max)

__all__ = ["read_image", "read_image_info", "write_image", "prepare_output_folder"]

_FLOAT_EXTS = {".exr", ".hdr", ".pfm", ".tif", ".tiff"}


def _oiio():
    try:
        import OpenImageIO as oiio
    except ImportError as e:  # pragma: no cover - dependency declared in pyproject
        raise TorchptError("OpenImageIO is required for image I/O (pip install OpenImageIO)") from e
    return oiio


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read an image as an H×W×C float32 array (8-bit formats scaled to [0, 1]).

    Raises:
        TorchptError: naming ``path`` if it is missing or cannot be decoded.
    """
    return read_image_info(path)[0]


def read_image_info(path: str | os.PathLike | bytes, limits: Limits | None = None) -> tuple[np.ndarray, bool]:
    """Like :func:`read_image`, plus whether the file stores floating-point pixels
    (EXR, HDR, float TIFF: linear data) rather than integers (PNG, JPEG: encoded).

    ``path`` may also be the bytes of an encoded image (one embedded in a GLB, say).
    The size in the file's header is checked against ``limits.max_texture_pixels`` and
    the memory this process may still use before any pixel is decoded.
    """
    limits = limits or DEFAULT_LIMITS
    if isinstance(path, (bytes, bytearray, memoryview)):
        return _read_image_bytes(bytes(path), limits)
    oiio = _oiio()
    p = Path(path)
    if not p.is_file():
        raise TorchptError(f"{p}: image file not found")
    inp = oiio.ImageInput.open(str(p))
    if inp is None:
        raise TorchptError(f"{p}: cannot open image: {oiio.geterror() or 'unknown format'}")
    try:
        spec = inp.spec()
        texels = int(spec.width) * int(spec.height)
        if texels > limits.max_texture_pixels:
            raise TorchptError(f"{p}: " + over_limit(f"the image's texel count ({spec.width}x{spec.height}, "
                                                     "from its header)", texels, limits.max_texture_pixels,
                                                     "max_texture_pixels"))
        # Decoded as float32 (H, W, C), then copied as (H, W, 3) float32 into the scene.
        need = texels * 4 * (max(int(spec.nchannels), 1) + 3)
        free = host_memory_available()
        if free is not None and need > free:
            raise TorchptError(f"{p}: the image is {spec.width}x{spec.height} with {spec.nchannels} channel(s) "
                               f"(from its header): {need / 2**30:.1f} GiB once decoded, and this process may use "
                               f"{free / 2**30:.1f} GiB more (free memory, address-space and cgroup limits)")
        is_float = str(spec.format).lower() in ("float", "half", "double")
        data = inp.read_image(0, 0, 0, spec.nchannels, "float")
        if data is None:
            raise TorchptError(f"{p}: cannot read pixels: {inp.geterror()}")
    finally:
        inp.close()
    arr = np.asarray(data, dtype=np.float32)
    if arr.ndim == 2:
        arr = arr[:, :, None]
    return np.ascontiguousarray(arr.reshape(spec.height, spec.width, spec.nchannels)), is_float


def _read_image_bytes(data: bytes, limits: Limits) -> tuple[np.ndarray, bool]:
    # OpenImageIO's Python binding reads files only, so the bytes go through a temporary
    # file; its readers identify the format from the content, whatever the suffix.
    fd, tmp = tempfile.mkstemp(prefix=".torchpt-image.", suffix=".img")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        try:
            return read_image_info(tmp, limits)
        except TorchptError as e:
            raise TorchptError(str(e).replace(tmp, f"<{len(data)} embedded bytes>")) from None
    finally:
        os.unlink(tmp)


def write_image(
    path: str | os.PathLike,
    array,
    metadata: dict | None = None,
    *,
    half: bool = False,
    finite: bool = True,
) -> Path:
    """Write an H×W×C (or H×W) image atomically.

    No file written holds a non-finite value: NaN is written as 0 and ±inf as the largest
    float32, with a warning (``finite=False`` writes them as given: for making test inputs).
    EXR (and other float formats) are written as float32, or half with ``half=True``;
    PNG/JPEG as 8-bit from values in [0, 1] (clipped, rounded; encode/tonemap first).
    ``metadata`` maps names to str/int/float attributes stored in the header.
    """
    oiio = _oiio()
    p = Path(path)
    a = np.asarray(array.detach().cpu().numpy() if hasattr(array, "detach") else array)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3 or a.shape[2] < 1:
        raise ShapeError(f"{p}: expected an H×W×C image, got shape {a.shape}")
    h, w, nc = a.shape
    ext = p.suffix.lower()
    if ext in _FLOAT_EXTS:
        fmt = "half" if half else "float"
        pix = np.ascontiguousarray(a, dtype=np.float32)
        bad = ~np.isfinite(pix)
        if finite and bad.any():
            # No output file holds inf or NaN (a viewer, a compositor or the denoiser would
            # spread it): NaN becomes 0, ±inf the largest float32.
            warnings.warn(f"{p}: {int(bad.sum())} non-finite value(s) written as finite ones (NaN as 0, "
                          "inf as the largest float32)", RuntimeWarning, stacklevel=2)
            pix = np.nan_to_num(pix, nan=0.0, posinf=FLOAT32_MAX, neginf=-FLOAT32_MAX).astype(np.float32)
        if half:
            # half floats end at 65504: a larger finite value would be stored as inf
            big = np.isfinite(pix) & (np.abs(pix) > HALF_MAX)
            if big.any():
                warnings.warn(f"{p}: {int(big.sum())} values beyond ±{HALF_MAX:g} (the largest half float) "
                              "written as ±65504; write float32 to keep them", RuntimeWarning, stacklevel=2)
                pix = np.where(big, np.sign(pix) * HALF_MAX, pix).astype(np.float32)
    else:
        fmt = "uint8"
        pix = np.ascontiguousarray(np.round(np.clip(np.nan_to_num(a.astype(np.float32)), 0.0, 1.0) * 255.0).astype(np.uint8))
    spec = oiio.ImageSpec(w, h, nc, fmt)
    if nc in (3, 4):
        spec.channelnames = ("R", "G", "B", "A")[:nc]
    for k, v in (metadata or {}).items():
        if isinstance(v, bool):
            v = int(v)
        if not isinstance(v, (str, int, float)):
            raise TorchptError(f"{p}: metadata {k!r} must be str, int or float, got {type(v).__name__}")
        spec.attribute(str(k), v)
    if p.is_dir():
        raise TorchptError(f"{p}: is a folder, not an image file")
    with atomic_path(p) as tmp:
        out = oiio.ImageOutput.create(str(tmp))
        if out is None:
            raise TorchptError(f"{p}: no writer for this format: {oiio.geterror()}")
        if not out.open(str(tmp), spec):
            raise TorchptError(f"{p}: cannot write: {out.geterror().replace(str(tmp), str(p))}")
        ok = out.write_image(pix)
        out.close()
        if not ok:
            raise TorchptError(f"{p}: cannot write pixels: {out.geterror().replace(str(tmp), str(p))}")
    return p


def prepare_output_folder(folder: str | os.PathLike, what: str = "--out") -> Path:
    """Create ``folder`` (and its parents) if needed and check that files can be created
    in it, so that a render fails before it starts rather than after.

    Raises:
        TorchptError: naming ``folder`` (and ``what``, the option that set it) when it is
        a file, cannot be created, or does not accept new files.
    """
    out = Path(folder).expanduser()
    if "\0" in str(out):  # (os calls raise a bare ValueError for it)
        raise TorchptError(f"{what} {str(out)!r}: a folder name cannot contain a NUL character")
    if out.exists() and not out.is_dir():
        raise TorchptError(f"{what} {out}: exists and is not a folder (it names the output folder)")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise TorchptError(f"{what} {out}: cannot create the output folder: {e.strerror}") from None
    try:
        fd, probe = tempfile.mkstemp(prefix=".torchpt-write-test.", dir=out)
    except OSError as e:
        raise TorchptError(f"{what} {out}: cannot create files there: {e.strerror}") from None
    os.close(fd)
    os.unlink(probe)
    return out
