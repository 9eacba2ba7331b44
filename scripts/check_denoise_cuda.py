#!/usr/bin/env python
"""Check on a CUDA machine that the fused Triton path equals the torch reference to 1e-4
relative, through the public API only, and time it.

Random inputs over several shapes (odd sizes, batch > 1, 4K), non-contiguous and
channels-last layouts, fp32/fp16/bf16, per-level φ's, non-finite pixels, both feature
forms (raw and normalized), the Module + albedo demodulation, a CUDA-graph replay, and
the learned model (per-pixel φ maps and the blend across levels in the fused kernels;
"auto" must give the fused path's output bit for bit). Prints one PASS/FAIL line per
case, then a table of ms per call at 1080p, and exits 1 on failure.

    PYTHONPATH=. python scripts/check_denoise_cuda.py [--timings]   (--timings: the table alone)
"""

from __future__ import annotations

import os
import sys
import warnings

if "--interpret" in sys.argv:  # must precede the first triton import
    os.environ["TRITON_INTERPRET"] = "1"

import importlib.util
from concurrent.futures import ThreadPoolExecutor

import torch

from torchpt.denoise import ATrous, LearnedATrous, atrous, atrous_graph  # noqa: E402

RTOL = 1e-4
DEV = "cuda"


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.double(), b.double()
    return float(((a - b).abs() / (b.abs() + 1e-3)).max())


def make(shape, dtype, seed, layout="contiguous"):
    b, h, w = shape
    g = torch.Generator(device=DEV).manual_seed(seed)
    c = torch.rand(b, 3, h, w, device=DEV, generator=g) * 3
    n = torch.nn.functional.normalize(torch.randn(b, 3, h, w, device=DEV, generator=g), dim=1)
    x = torch.rand(b, 3, h, w, device=DEV, generator=g) * 10
    c, n, x = c.to(dtype), n.to(dtype), x.to(dtype)
    if layout == "transposed":
        c, n, x = (t.transpose(2, 3).contiguous().transpose(2, 3) for t in (c, n, x))
    elif layout == "channels_last":
        c, n, x = (t.contiguous(memory_format=torch.channels_last) for t in (c, n, x))
    elif layout == "sliced":
        c, n, x = (torch.cat([t, t], dim=3)[..., ::2] for t in (c, n, x))
    return c, n, x


def main() -> int:
    global DEV
    # --interpret: dry run of this script on CPU through TRITON_INTERPRET=1 (small shapes)
    interpret = "--interpret" in sys.argv
    if interpret:
        DEV = "cpu"
    if not interpret and not torch.cuda.is_available():
        print("FAIL: CUDA is not available")
        return 1
    if importlib.util.find_spec("triton") is None:
        print("FAIL: triton is not importable")
        return 1
    print(f"device: {torch.cuda.get_device_name() if not interpret else 'cpu (triton interpreter)'}  torch {torch.__version__}")
    if "--timings" in sys.argv:  # the timing table alone (the checks compile for minutes)
        return timing_table()
    cases = []
    shapes = [(1, 64, 64), (2, 67, 131), (1, 1080, 1920), (1, 2160, 3840)]
    for shape in shapes[:2] if interpret else shapes:
        for dtype in (torch.float32, torch.float16, torch.bfloat16):
            cases.append((shape, dtype, "contiguous", 5))
    for layout in ("transposed", "channels_last", "sliced"):
        cases.append(((2, 37, 53), torch.float32, layout, 8) if interpret else ((2, 97, 203), torch.float32, layout, 8))
        cases.append(((1, 97, 203), torch.float16, layout, 3))
    cases.append(((1, 33, 45), torch.float32, "contiguous", 8))  # steps larger than the image
    cases = [case + (f,) for case in cases for f in ("raw", "normalized")]

    failed = 0
    with torch.no_grad():
        fused = fused_outputs(cases)
        for i, (shape, dtype, layout, levels, features) in enumerate(cases):
            c, n, x = make(shape, dtype, i, layout)
            a = fused[i]
            b = atrous(c, n, x, levels=levels, backend="torch", features=features)
            e = rel_err(a, b) if dtype == torch.float32 else rel_err(a.float(), b.float())
            # fp16/bf16 outputs are rounded from the same fp32 result: allow one ulp of the format
            tol = RTOL if dtype == torch.float32 else {torch.float16: 1e-3, torch.bfloat16: 8e-3}[dtype]
            ok = e <= tol and a.dtype == dtype and bool(torch.isfinite(a).all())
            failed += not ok
            print(f"{'PASS' if ok else 'FAIL'}: shape={shape} dtype={str(dtype)[6:]} layout={layout} L={levels} "
                  f"features={features} max rel err {e:.2e} (tol {tol:.0e})")

        # per-level φ's, no decay
        c, n, x = make((1, 120, 160), torch.float32, 100)
        kw = dict(levels=4, phi_color=torch.tensor([0.3, 1.0, 2.0, 4.0], device=DEV),
                  phi_normal=torch.tensor([0.1, 0.2, 0.05, 0.3], device=DEV), phi_position=0.5, color_decay=1.0,
                  features="raw")  # fmt: skip
        e = rel_err(atrous(c, n, x, backend="triton", **kw), atrous(c, n, x, backend="torch", **kw))
        failed += e > RTOL
        print(f"{'PASS' if e <= RTOL else 'FAIL'}: per-level phis max rel err {e:.2e}")

        # non-finite pixels (masked level 0)
        c, n, x = make((2, 90, 111), torch.float32, 101)
        c[0, :, 10, 10] = float("nan")
        c[1, 2, 50:53, 7] = float("inf")
        c[0, :, 0:5, 0:5] = float("nan")  # a centre whose whole level-0 footprint is invalid
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            a = atrous(c, n, x, levels=5, backend="triton")
            b = atrous(c, n, x, levels=5, backend="torch")
        e = rel_err(a, b)
        ok = e <= RTOL and bool(torch.isfinite(a).all())
        failed += not ok
        print(f"{'PASS' if ok else 'FAIL'}: non-finite inputs max rel err {e:.2e}, finite={bool(torch.isfinite(a).all())}")

        # module + albedo demodulation, auto backend picks triton on CUDA
        c, n, x = make((1, 128, 128), torch.float32, 102)
        alb = torch.rand(1, 3, 128, 128, device=DEV) * 0.9 + 0.05
        m_auto = ATrous(levels=5).to(DEV)
        m_torch = ATrous(levels=5, backend="torch").to(DEV)
        e = rel_err(m_auto(c, n, x, albedo=alb), m_torch(c, n, x, albedo=alb))
        failed += e > RTOL
        print(f"{'PASS' if e <= RTOL else 'FAIL'}: ATrous module (auto) + albedo max rel err {e:.2e}")

        failed += learned_cases(interpret)

        # variance mode and autograd fall back to torch on CUDA and must still run
        v = torch.rand(1, 1, 128, 128, device=DEV) * 0.1
        ok = bool(torch.isfinite(m_auto(c, n, x, variance=v)).all())
    cg = c.clone().requires_grad_(True)
    m_auto(cg, n, x).sum().backward()
    ok = ok and cg.grad is not None and bool(torch.isfinite(cg.grad).all())
    failed += not ok
    print(f"{'PASS' if ok else 'FAIL'}: variance mode + autograd on CUDA (torch fallback)")

    if not interpret:
        failed += timing_table()
    print("PASS" if failed == 0 else f"FAIL ({failed} case(s))")
    return 0 if failed == 0 else 1


def fused_outputs(cases) -> list[torch.Tensor]:
    """The fused path's output of every case, the calls made from a thread each: each
    distinct shape class, dtype and layout compiles its kernels, which takes seconds of
    CPU in MLIR and LLVM (they release the GIL), so on a machine with the cores the
    compiles overlap instead of adding up. Triton's interpreter patches its language
    module while it runs a kernel, so there the calls take turns."""

    def fused(i):
        shape, dtype, layout, levels, features = cases[i]
        with torch.no_grad():
            out = atrous(*make(shape, dtype, i, layout), levels=levels, backend="triton", features=features)
        if out.is_cuda:
            torch.cuda.current_stream().synchronize()
        return out

    with ThreadPoolExecutor(max_workers=1 if DEV == "cpu" else max(1, min(len(cases), os.cpu_count() or 1))) as pool:
        return list(pool.map(fused, range(len(cases))))


def learned_cases(interpret: bool) -> int:
    """The learned model (shipped weights): per-pixel φ maps and the blend on the fused path
    against the torch reference, and "auto" equal to the fused path on CUDA. Returns the
    number of failed cases."""
    failed = 0
    fused = LearnedATrous.pretrained(DEV, backend="triton")
    ref = LearnedATrous.pretrained(DEV, backend="torch")
    auto = LearnedATrous.pretrained(DEV)
    shapes = [((1, 9, 11), True)] if interpret else [((2, 67, 131), True), ((1, 97, 203), False), ((1, 270, 480), True)]
    with torch.no_grad():
        for j, (shape, with_albedo) in enumerate(shapes):
            for dtype in (torch.float32,) if interpret else (torch.float32, torch.float16):
                ins = list(make(shape, dtype, 110 + j))
                ins[0][0, :, 3, 4] = float("nan")
                ins.append((torch.rand(ins[0].shape, device=DEV) * 0.9 + 0.05).to(dtype) if with_albedo else None)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    got, want = fused(*ins), ref(*ins)
                    same = interpret or torch.equal(auto(*ins), got)  # "auto" is the fused path on CUDA
                tol = RTOL if dtype == torch.float32 else 1e-3
                e = rel_err(got.float(), want.float())
                ok = e <= tol and same and got.dtype == dtype and bool(torch.isfinite(got).all())
                failed += not ok
                print(f"{'PASS' if ok else 'FAIL'}: learned shape={shape} dtype={str(dtype)[6:]} albedo={with_albedo} "
                      f"max rel err {e:.2e} (tol {tol:.0e}), auto == fused: {same}")
    return failed


def _ms(fn, repeat: int = 25) -> float:
    fn()
    torch.cuda.synchronize()
    times = []
    for _ in range(repeat):
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        fn()
        end.record()
        end.synchronize()
        times.append(start.elapsed_time(end))
    times.sort()
    return times[len(times) // 2]


def timing_table() -> int:
    """ms per call (median of 25, or 10 for the learned model; CUDA events), 5 levels at
    1080p, fp32, with albedo."""
    c, n, x = make((1, 1080, 1920), torch.float32, 200)
    a = torch.rand_like(c) * 0.9 + 0.05
    rows = []
    with torch.no_grad():
        for features in ("raw", "normalized"):
            for backend in ("triton", "torch"):
                rows.append((f"atrous {features}", backend,
                             _ms(lambda: atrous(c, n, x, albedo=a, levels=5, features=features, backend=backend))))
        g = atrous_graph(c, n, x, albedo=a, levels=5)
        rows.append(("atrous_graph raw", "triton (graph)", _ms(g)))
        torch.testing.assert_close(g(), atrous(c, n, x, albedo=a, levels=5, features="raw"), rtol=0, atol=0)
        # the learned model: the whole call, and its network alone (features + ParamNet + maps)
        for backend in ("triton", "torch"):
            m = LearnedATrous.pretrained(DEV, backend=backend)
            rows.append((f"learned (L={m.levels})", backend, _ms(lambda: m(c, n, x, a), repeat=10)))
        net = LearnedATrous.pretrained(DEV)
        lg = net.graph(c, n, x, a)
        rows.append(("learned (L=%d) graph" % net.levels, "triton (graph)", _ms(lg, repeat=10)))
        torch.testing.assert_close(lg(), net(c, n, x, a), rtol=0, atol=0)
        rows.append(("learned: network only", "torch", _ms(lambda: net.parameter_maps(c, n, x, a), repeat=10)))
    print(f"\n{'call':24} {'path':16} {'ms (1080p)':>16}   {torch.cuda.get_device_name()}")
    for name, path, ms in rows:
        print(f"{name:24} {path:16} {ms:16.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
