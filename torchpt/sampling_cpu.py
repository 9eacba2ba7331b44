"""The CPU fast path of the sampler's integer work: ``sampling_cpu.c`` through ctypes
(:class:`torchpt.native.CLibrary`), the same numbers bit for bit as the torch reference
in :mod:`torchpt.sampling`.

Eager torch spends ~30 whole-array integer passes on a hash and ~100 on a set of
stratified pairs; here each row's numbers are computed in registers, on row ranges in
parallel threads. :data:`FUNCTIONS` is a :class:`~torchpt.sampling.SampleFunctions` for
a tracer on the CPU; calls it cannot take (other devices or dtypes) go to the reference.
Where no C compiler works, :func:`available` is False (one warning) and the tracer keeps
:data:`torchpt.sampling.EAGER`.
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import torch

from torchpt import sampling
from torchpt.native import CLibrary, run_row_ranges

__all__ = ["available", "unavailable_reason", "uniform_from_key", "stratified_pixel_pairs", "FUNCTIONS"]

SOURCE = Path(__file__).with_name("sampling_cpu.c")
# Rows per thread below which a call stays on the calling thread (a hand-off costs tens
# of microseconds, about what this many rows take).
MIN_ROWS_PER_THREAD = 1 << 14
_FLOATS = (torch.float32, torch.float64)


def _declare(lib: ctypes.CDLL) -> None:
    i64, p = ctypes.c_int64, ctypes.c_void_p
    lib.uniform_rows.argtypes = [i64, i64, p, p, p, ctypes.c_int, ctypes.c_int, p]
    lib.pairs_rows.argtypes = [i64, i64, p, p, p, p, ctypes.c_int, p, ctypes.c_int, p]
    lib.uniform_rows.restype = lib.pairs_rows.restype = ctypes.c_int


_LIBRARY = CLibrary(SOURCE, "sampling", "the sampler's C kernel library",
                    "the torch reference computes the random numbers on the CPU instead, more slowly", _declare)


def available() -> bool:
    """Whether the C kernels run here (built on the first call; else one warning)."""
    return _LIBRARY.available()


def unavailable_reason() -> str | None:
    """Why :func:`available` is False (None when it is True)."""
    return _LIBRARY.unavailable_reason()


def _takes(dtype: torch.dtype, *tensors: torch.Tensor) -> bool:
    return dtype in _FLOATS and all(t.device.type == "cpu" for t in tensors) and _LIBRARY.lib() is not None


def uniform_from_key(key: torch.Tensor, salt: torch.Tensor, dim_salts: torch.Tensor,
                     dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """:func:`torchpt.sampling.uniform_from_key`, in C on the CPU."""
    if not _takes(dtype, key, salt, dim_salts):
        return sampling.uniform_from_key(key, salt, dim_salts, dtype)
    lib = _LIBRARY.lib()
    key = key.to(torch.int32).contiguous()
    dims = dim_salts.to(torch.int32).contiguous()
    s = salt.to(torch.int32).contiguous()
    out = torch.empty(key.shape[0], dims.shape[0], dtype=dtype)
    f64 = int(dtype == torch.float64)
    run_row_ranges(lambda r0, r1: lib.uniform_rows(r0, r1, key.data_ptr(), s.data_ptr(), dims.data_ptr(),
                                                   dims.shape[0], f64, out.data_ptr()), key.shape[0],
                   MIN_ROWS_PER_THREAD)
    return out


def stratified_pixel_pairs(sample: torch.Tensor, pixel: torch.Tensor, seed_bits: torch.Tensor,
                           salt_bits: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """:func:`torchpt.sampling.stratified_pixel_pairs`, in C on the CPU."""
    if not _takes(dtype, sample, pixel, seed_bits, salt_bits):
        return sampling.stratified_pixel_pairs(sample, pixel, seed_bits, salt_bits, dtype)
    lib = _LIBRARY.lib()
    index = sample.to(torch.int64).contiguous()
    pix = pixel.to(torch.int64).contiguous()
    salts = salt_bits.to(torch.int32).contiguous()
    table = sampling.sobol1_table(reversed_bits=True)
    seed = seed_bits.to(torch.int32).contiguous()
    out = torch.empty(index.shape[0], salts.shape[0], 2, dtype=dtype)
    f64 = int(dtype == torch.float64)
    run_row_ranges(lambda r0, r1: lib.pairs_rows(r0, r1, index.data_ptr(), pix.data_ptr(), seed.data_ptr(),
                                                 salts.data_ptr(), salts.shape[0], table.data_ptr(), f64,
                                                 out.data_ptr()), index.shape[0], MIN_ROWS_PER_THREAD)
    return out


FUNCTIONS = sampling.SampleFunctions(hash=uniform_from_key, pairs=stratified_pixel_pairs)
