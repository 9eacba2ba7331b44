"""Seconds to compile torchpt's Triton kernels for a CUDA target, on the CPU alone.

    torchpt bench triton-compile [--arch 90] [--repeat 3] [--out bench_out/triton_compile]

``triton.compile`` runs its whole pipeline (the Python frontend, MLIR, LLVM and the
wheel's ``ptxas``) for a ``GPUTarget`` without a GPU, so a kernel's compile time, its
registers and its SASS size can be measured and compared on any machine. The kernels
are compiled as a render's launches compile them (the same signature, constants,
16-byte-aligned pointers and options, from
:func:`~torchpt.geometry.bvh_triton.trace_kernel_arguments`), into an empty cache each
time, with the seconds per stage from Triton's compilation listener. The denoiser's
fused kernels are compiled as a default denoised render's call launches them (recorded
from :func:`~torchpt.denoise.triton_atrous.atrous_fused`, specialised by Triton's own
launcher code for the target), one row per distinct compile. What a fresh
process pays on a GPU besides: Triton's CUDA helper module (a C compile, cached with
the kernels) and loading the binary.
"""

from __future__ import annotations

import json
import os
import re
import resource
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import torch

_POINTEE = {torch.float32: "fp32", torch.int32: "i32", torch.int64: "i64"}


def render_kernels() -> list[tuple[str, object, tuple, dict]]:
    """(name, JIT function, warmup args, warmup kwargs) of each Triton kernel a render
    with the Triton BVH compiles (the default tracer options)."""
    from torchpt.geometry import bvh_triton
    from torchpt.options import TracerOptions

    opt = TracerOptions()
    args, kwargs = bvh_triton.trace_kernel_arguments(opt.triton_block, opt.triton_warps)
    return [("trace_kernel", bvh_triton.trace_kernel, args, kwargs)]


def ast_source(fn, args: tuple, kwargs: dict):
    """(``ASTSource``, options) of a launch of JIT function ``fn`` with ``args`` (torch
    dtypes for tensors, ints) and ``kwargs`` (its constexprs and compile options), with
    the specialisation Triton's launcher gives it: pointers 16-byte aligned, the ints
    not specialised (all must be in ``do_not_specialize``)."""
    from triton.compiler import ASTSource

    signature, constexprs, attrs = {}, {}, {}
    positional = iter(args)
    for i, p in enumerate(fn.params):
        if p.is_constexpr:
            signature[p.name] = "constexpr"
            constexprs[p.name] = kwargs[p.name]
            continue
        a = next(positional)
        if isinstance(a, torch.dtype):
            signature[p.name] = "*" + _POINTEE[a]
            attrs[(i,)] = [["tt.divisibility", 16]]
        elif isinstance(a, int) and p.do_not_specialize:
            signature[p.name] = "i32" if -2**31 <= a < 2**31 else "i64"
        else:
            raise ValueError(f"{fn.__name__}: argument {p.name}={a!r} is neither a dtype nor an unspecialised int")
    options = {k: v for k, v in kwargs.items() if k not in constexprs}
    return ASTSource(fn, signature, constexprs, attrs), options


def denoise_launches(h: int = 512, w: int = 512, albedo: bool = True, levels: int | None = None,
                     learned: bool = False):
    """(name, JIT function, args, kwargs) of each Triton launch of one fused denoiser call
    on a 1×3×h×w float32 frame as ``render --denoise`` makes it (features="normalized":
    per-level φ_x, so the level kernel multiplies by r_x; albedo demodulation; the
    non-finite count), recorded from :func:`~torchpt.denoise.triton_atrous.atrous_fused`
    on CPU tensors with a ``launch`` that records (nothing runs). ``learned``:
    the learned model's main pass instead (per-pixel φ maps and the blend)."""
    from torchpt.denoise import triton_atrous
    from torchpt.denoise.params import DEFAULT_LEVELS

    levels = DEFAULT_LEVELS if levels is None else levels
    launches = []

    def record(name, kernel, grid, args, kwargs):
        launches.append((name, kernel, args, kwargs))

    img = torch.zeros(1, 3, h, w)
    extra = {}
    if learned:
        maps = torch.ones(1, levels, h, w)
        coef = triton_atrous.pixel_factors(maps, maps, maps, 0.5, levels, 1, h, w, "cpu")
        extra["blend"] = torch.ones(1, levels + 1, h, w)
    else:
        coef = triton_atrous.coefficients(4.0, 0.1, torch.full((levels,), 0.1), 2.0, levels, "cpu")
    triton_atrous.atrous_fused(img, img.clone(), img.clone(), img.clone() if albedo else None, coef,
                               albedo_eps=1e-3, count=True, launch=record, **extra)
    return launches


def specialised_source(fn, args: tuple, kwargs: dict, arch: int = 90):
    """(``ASTSource``, options, key) of a launch of ``fn`` with real ``args`` as Triton's
    launcher specialises it for ``sm_<arch>`` (ints equal to 1 become constants, ints and
    pointers divisible by 16 get the divisibility attribute, ``do_not_specialize`` ones
    neither); two launches with the same key share one compile."""
    from triton.backends.compiler import GPUTarget
    from triton.compiler import ASTSource, make_backend
    from triton.runtime.jit import create_function_from_signature

    backend = make_backend(GPUTarget("cuda", arch, 32))
    binder = create_function_from_signature(fn.signature, fn.params, backend)
    bound, spec, opts = binder(*args, **kwargs)
    options, signature, constexprs, attrs = fn._pack_args(backend, kwargs, bound, spec, opts)
    compile_options = {k: v for k, v in kwargs.items() if k not in fn.arg_names}
    key = (fn.__name__, tuple(signature.items()), tuple(sorted(constexprs.items())),
           tuple(sorted((k, str(v)) for k, v in attrs.items())), tuple(sorted(compile_options.items())))
    return ASTSource(fn, signature, constexprs, attrs), compile_options, key


def denoise_variants(h: int = 512, w: int = 512) -> list[tuple[str, object, dict, int, list]]:
    """The distinct compiles of a default denoised render (with and without albedo):
    (name, ``ASTSource``, options, launches sharing it, {constexpr: value} of the first)."""
    out: dict = {}
    for albedo in (True, False):
        for i, (name, fn, args, kwargs) in enumerate(denoise_launches(h, w, albedo)):
            src, options, key = specialised_source(fn, args, kwargs)
            label = f"{name} ({'albedo' if albedo else 'no albedo'}, launch {i})"
            if key in out:
                out[key][3] += 1
            else:
                shown = {k: v for k, v in kwargs.items() if k in ("HAS_MASK", "WORK", "FINAL", "HAS_ALBEDO")}
                out[key] = [label, src, options, 1, shown]
    return [tuple(v) for v in out.values()]


def compile_once(fn, args: tuple, kwargs: dict, arch: int = 90) -> dict:
    """Compile one launch of ``fn`` for ``sm_<arch>`` into an empty cache: total seconds,
    seconds per stage, and from the cubin its registers, local memory and SASS lines."""
    return compile_source(*ast_source(fn, args, kwargs), arch)


def compile_source(src, options: dict, arch: int = 90) -> dict:
    """:func:`compile_once` of an ``ASTSource`` and its compile options."""
    import triton
    from triton import knobs
    from triton.backends.compiler import GPUTarget

    stages = []
    with tempfile.TemporaryDirectory() as cache, knobs.cache.scope(), knobs.compilation.scope():
        knobs.cache.dir = cache
        knobs.compilation.listener = lambda **kw: stages.append(kw["times"])
        t0, c0 = time.perf_counter(), _cpu_seconds()
        kernel = triton.compile(src, target=GPUTarget("cuda", arch, 32), options=options)
        seconds, cpu = time.perf_counter() - t0, _cpu_seconds() - c0
    t = stages[-1]
    out = {"seconds": seconds, "cpu_s": cpu, "frontend_s": t.ir_initialization / 1e6,
           **{f"{name}_s": us / 1e6 for name, us in t.lowering_stages}}
    out.update(_cubin_facts(kernel.asm["cubin"]))
    return out


def _cpu_seconds() -> float:
    """CPU seconds of this process and its finished children (ptxas): on a shared
    machine a steadier measure of a compile than its wall time."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _cubin_facts(cubin: bytes) -> dict:
    """Registers, local memory bytes, SASS lines and global loads of a cubin (cuobjdump
    from the Triton wheel; empty where it is missing)."""
    import triton

    tool = Path(triton.__file__).parent / "backends" / "nvidia" / "bin" / "cuobjdump"
    if not tool.exists():
        return {}
    with tempfile.NamedTemporaryFile(suffix=".cubin") as f:
        f.write(cubin)
        f.flush()
        res = subprocess.run([str(tool), "-res-usage", f.name], capture_output=True, text=True).stdout
        sass = subprocess.run([str(tool), "-sass", f.name], capture_output=True, text=True).stdout
    m = re.search(r"REG:(\d+) STACK:(\d+) SHARED:(\d+) LOCAL:(\d+)", res)
    facts = {"sass_lines": sass.count("\n"), "global_loads": len(re.findall(r"\bLDG\b", sass))}
    if m:
        facts.update(registers=int(m.group(1)), local_bytes=int(m.group(4)))
    return facts


def fresh_process_costs() -> dict:
    """Seconds a fresh process pays on its first Triton launch besides the kernel's
    compile, each measured in a subprocess: Triton's hash of its installation (keys every
    cache lookup, warm cache or not) and the C compile of its CUDA helper module (done when
    the cache lacks it; here without linking libcuda, which needs a GPU machine)."""
    import sys
    import sysconfig

    import triton

    code = ("import time; from triton.runtime.cache import triton_key; t = time.perf_counter(); triton_key(); "
            "print(time.perf_counter() - t)")
    out = {}
    try:
        out["installation_hash_s"] = float(subprocess.run([sys.executable, "-c", code], capture_output=True,
                                                          text=True, check=True).stdout.split()[-1])
    except (subprocess.CalledProcessError, ValueError, IndexError):
        pass
    nvidia = Path(triton.__file__).parent / "backends" / "nvidia"
    cc = os.environ.get("CC") or "cc"
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [cc, str(nvidia / "driver.c"), "-O3", "-shared", "-fPIC", "-Wno-psabi", "-o", f"{tmp}/cuda_utils.so",
               f"-I{nvidia / 'include'}", f"-I{sysconfig.get_paths()['include']}"]
        t0 = time.perf_counter()
        try:
            subprocess.run(cmd, capture_output=True, check=True)
            out["helper_module_c_compile_s"] = time.perf_counter() - t0
        except (OSError, subprocess.CalledProcessError):
            pass
    return out


def run_triton_compile(arch: int = 90, repeat: int = 3, out_dir: Path | None = None, denoise: bool = True) -> dict:
    """Each render kernel, and with ``denoise`` each distinct compile of a default
    denoised render (:func:`denoise_variants`), compiled ``repeat`` times (median
    seconds), and :func:`fresh_process_costs`; a markdown table, and
    ``triton_compile.json`` in ``out_dir`` if given."""
    import platform

    import triton

    jobs = [(name, *ast_source(fn, args, kwargs), 1, dict(kwargs)) for name, fn, args, kwargs in render_kernels()]
    if denoise:
        jobs += [(name, src, options, n, shown) for name, src, options, n, shown in denoise_variants()]
    rows = []
    for name, src, options, n, shown in jobs:
        runs = [compile_source(src, options, arch) for _ in range(repeat)]
        rows.append({"kernel": name, "constexprs": shown, "launches": n, "runs": runs,
                     "median_s": statistics.median(r["seconds"] for r in runs),
                     "median_cpu_s": statistics.median(r["cpu_s"] for r in runs)})
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    meta = {"cpu": platform.processor() or platform.machine(), "cpus": os.cpu_count(), "load_1min": load,
            "triton": triton.__version__, "arch": f"sm_{arch}", "date": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    lines = [f"Triton {meta['triton']} for {meta['arch']} on the CPU ({meta['cpus']} cores, load {load:.1f}); "
             f"median of {repeat}, {meta['date']}.", "",
             "| kernel | launches | compile s | CPU s | frontend s | ttir | ttgir | llir | ptx | cubin | registers "
             "| SASS lines |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        best = min(r["runs"], key=lambda x: abs(x["seconds"] - r["median_s"]))
        cells = [f"{best.get(k + '_s', 0):.2f}" for k in ("frontend", "ttir", "ttgir", "llir", "ptx", "cubin")]
        lines.append(f"| {r['kernel']} | {r['launches']} | {r['median_s']:.2f} | {r['median_cpu_s']:.2f} | "
                     + " | ".join(cells) + f" | {best.get('registers', '–')} | {best.get('sass_lines', '–')} |")
    if denoise:
        dn = [r for r in rows if r["kernel"].startswith(("pack_kernel", "level_kernel"))]
        per_call = [r for r in dn if "(albedo" in r["kernel"]]
        lines += ["", f"A default denoise call (with albedo) compiles {len(per_call)} kernels for "
                      f"{sum(r['launches'] for r in per_call)} launches: "
                      f"{sum(r['median_s'] for r in per_call):.1f} s here."]
    fresh = fresh_process_costs()
    lines += ["", "Besides, once per fresh process: " + ", ".join(f"{k} {v:.2f}" for k, v in fresh.items()) + "."]
    res = {"meta": meta, "kernels": rows, "fresh_process": fresh, "markdown": "\n".join(lines)}
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "triton_compile.json").write_text(json.dumps({k: v for k, v in res.items() if k != "markdown"},
                                                                indent=1, default=str))
    return res
