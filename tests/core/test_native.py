"""torchpt.native: row ranges (every row once, taken as threads come free), and the C fast
paths build wherever a compiler is."""

import threading

import pytest
import torch

from torchpt import sampling_cpu
from torchpt.denoise import cpu_level
from torchpt.fused import diffuse_nee, triangle_surfaces
from torchpt.geometry import embree, spheres
from torchpt.native import RANGES_PER_THREAD, c_compiler, run_row_ranges


@pytest.fixture
def two_threads():
    old = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(old)


@pytest.mark.parametrize("rows", [1, 7, 100, 4097])
def test_ranges_cover_every_row_once_and_codes_come_in_row_order(two_threads, rows):
    seen = torch.zeros(rows, dtype=torch.int64)
    lock = threading.Lock()

    def run(r0, r1):
        with lock:
            seen[r0:r1] += 1
        return r0

    codes = run_row_ranges(run, rows)
    assert torch.equal(seen, torch.ones(rows, dtype=torch.int64))
    assert codes == sorted(codes) and codes[0] == 0


def test_below_min_rows_a_thread_the_call_stays_on_the_calling_thread(two_threads):
    names = []
    run_row_ranges(lambda r0, r1: names.append(threading.current_thread().name) or 0, 100, min_rows=64)
    assert names == [threading.current_thread().name]


def test_a_slow_range_does_not_hold_back_the_others(two_threads):
    # The first range waits until every other range is done: that finishes only if the
    # second thread takes all the rest in turn (one fixed half per thread would wait out
    # the timeout, with half the ranges still queued behind the slow one).
    n = 2 * RANGES_PER_THREAD
    others_done = threading.Event()
    done, lock = [], threading.Lock()

    def run(r0, r1):
        if r0 == 0:
            return int(others_done.wait(timeout=20))
        with lock:
            done.append(r0)
            if len(done) == n - 1:
                others_done.set()
        return 1

    assert run_row_ranges(run, n * 10) == [1] * n


def _libembree4() -> bool:
    try:
        return bool(embree.embree_library())
    except RuntimeError:
        return False


@pytest.mark.skipif(c_compiler() is None, reason="no C compiler on PATH: the torch references run")
def test_with_a_compiler_every_c_fast_path_builds():
    # Each C path's tests skip where it is unavailable, so a C file that stopped
    # compiling would only show as skips; here it fails, with the compiler's message.
    libraries = {"sampler": sampling_cpu, "sphere tests": spheres, "denoiser level": cpu_level,
                 "fused diffuse bounce": diffuse_nee, "triangle surfaces": triangle_surfaces}
    if _libembree4():
        libraries["Embree queries"] = embree
    broken = {name: m.unavailable_reason() for name, m in libraries.items() if not m.available()}
    assert not broken, broken
