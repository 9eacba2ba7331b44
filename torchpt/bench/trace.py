"""``torchpt bench trace``: where one batch's time goes (host dispatch, synchronisations,
or device kernels).

One warm batch of ``paths`` paths is traced three times off the clock (the first pays
any compile), timed five times (median), then traced once more under
``torch.profiler``. The report gives the wall time, the summed device-kernel time, the
number of kernels, launches and host<->device synchronisations, the host time outside
operators (the Python of the stages), and the operators with the most host (and, on
CUDA, device) time. A small batch on a GPU is bound by issuing kernels, a large one by
the kernels themselves; ``stages`` times each stage of one more batch, synchronising
around each, which is where a device-bound batch spends its kernel time.

Each variant of the bounce loop is measured alike: ``compact`` (the material sort and
compaction, the CPU path), ``fixed`` (fixed shapes, no host sync: the CUDA path) and,
on CUDA, ``graph`` (the fixed path captured as a CUDA graph and replayed,
:mod:`torchpt.graphs`). The top-level figures are those of the device's default path.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable

import torch

from torchpt.config import RenderSettings
from torchpt.errors import ConfigError

#: aten operators that only make views or aliases: not counted as issued work.
VIEWS = frozenset({
    "aten::view", "aten::slice", "aten::select", "aten::unsqueeze", "aten::squeeze", "aten::expand", "aten::t",
    "aten::transpose", "aten::permute", "aten::reshape", "aten::alias", "aten::as_strided", "aten::unbind",
    "aten::split", "aten::chunk", "aten::narrow", "aten::_unsafe_view", "aten::detach", "aten::lift_fresh"})

_SYNCS = ("cudaStreamSynchronize", "cudaDeviceSynchronize", "cudaMemcpyAsync", "cudaMemcpy")
_LAUNCHES = ("cudaLaunchKernel", "cuLaunchKernel", "cudaLaunchKernelExC", "cudaGraphLaunch")
VARIANTS = ("compact", "fixed", "graph")


def run_trace(scene: str = "cornell", device: str = "cuda", integrator: str = "nee", resolution: int = 256,
              paths: int = 65536, depth: int = 8, compile: bool = False, stages: bool = False, top: int = 25,
              out_dir: Path | None = None, log: Callable[[str], None] = print,
              variants: tuple[str, ...] = VARIANTS) -> dict[str, Any]:
    """Profile one batch per variant (``graph`` only on CUDA); returns the figures (and
    writes ``out_dir/trace_<integrator>[_compile].json``).

    Raises:
        ConfigError: for a count below 1 or an unknown variant.
    """
    from torchpt.api import resolve_device
    from torchpt.bench.error import machine_info, prepare_scene, synchronize
    from torchpt.graphs import GraphedTrace, capture_blockers
    from torchpt.integrator import PathTracer
    from torchpt.io.atomic import write_text_atomic
    from torchpt.options import TracerOptions

    for name, value in (("resolution", resolution), ("paths", paths), ("depth", depth), ("top", top)):
        if int(value) < 1:
            raise ConfigError(f"bench trace: --{name} must be at least 1, got {value}")
    for v in variants:
        if v not in VARIANTS:
            raise ConfigError(f"bench trace: unknown variant {v!r}; known: {', '.join(VARIANTS)}")
    dev = resolve_device(device)
    sc = prepare_scene(scene, (resolution, resolution)).to(dev)
    idx = torch.arange(paths, device=dev)
    pixel, sample = idx % resolution**2, idx // resolution**2
    info = machine_info(dev)
    log(f"{scene} {integrator}{' compile' if compile else ''}: {paths} paths, depth {depth}, "
        f"{info.get('gpu', info['cpu'])}")
    default = "compact" if dev.type == "cpu" else "fixed"
    figures: dict[str, dict[str, Any]] = {}
    stage_ms: dict[str, float] = {}
    for variant in variants:
        settings = RenderSettings(max_depth=depth, integrator=integrator, compile=compile,
                                  tracer=TracerOptions(fixed_shapes=variant != "compact"))
        tracer = PathTracer(sc, settings)
        call = tracer.trace
        if variant == "graph":
            blockers = capture_blockers(tracer)
            if blockers:
                log(f"graph: skipped ({'; '.join(blockers)})")
                continue
            call = GraphedTrace(tracer).trace

        def once() -> float:
            t0 = time.perf_counter()
            call(pixel, sample, holds_sample0=True)
            synchronize(dev)
            return time.perf_counter() - t0

        for _ in range(3):  # the graph variant: warm-up, capture, one replay
            once()
        wall = sorted(once() for _ in range(5))[2]
        fig, prof = _profiled(once, dev)
        figures[variant] = {"wall_ms": wall * 1e3, **fig}
        log(f"\n[{variant}] wall (median of 5, unprofiled): {wall * 1e3:.1f} ms")
        log(f"device kernels: {fig['kernels']}, summed kernel time {fig['kernel_ms']:.1f} ms; launches "
            f"{fig['launches']}; top-level aten ops other than views {fig['top_level_aten_ops']}; "
            f"host time outside operators {fig['host_outside_ops_ms']:.1f} ms")
        log("sync-ish calls: " + ", ".join(f"{k} {v}" for k, v in fig["syncs"].items()))
        if variant == default or len(variants) == 1:
            log(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=top))
            if dev.type == "cuda":
                log(prof.key_averages().table(sort_by="self_device_time_total", row_limit=top))
        if stages and variant == default:
            staged = PathTracer(sc, settings, profile_stages=True)
            staged.trace(pixel, sample, holds_sample0=True)  # warm: compiled graphs are per tracer
            staged.timer.seconds.clear()
            synchronize(dev)
            t0 = time.perf_counter()
            staged.trace(pixel, sample, holds_sample0=True)
            synchronize(dev)
            stage_ms = {k: v * 1e3 for k, v in staged.timer.seconds.items()}
            log(f"stages (one batch, synchronised, {(time.perf_counter() - t0) * 1e3:.1f} ms): "
                + ", ".join(f"{k} {v:.1f} ms" for k, v in stage_ms.items()))
    log("\n| variant | wall ms | kernel ms | kernels | launches | aten ops | cudaStreamSynchronize | cudaMemcpyAsync |")
    log("|---|---:|---:|---:|---:|---:|---:|---:|")
    for v, f in figures.items():
        log(f"| {v} | {f['wall_ms']:.1f} | {f['kernel_ms']:.1f} | {f['kernels']} | {f['launches']} | "
            f"{f['top_level_aten_ops']} | {f['syncs']['cudaStreamSynchronize']} | {f['syncs']['cudaMemcpyAsync']} |")
    main = figures.get(default) or next(iter(figures.values()))
    result = {"scene": scene, "integrator": integrator, "compile": compile, "paths": paths, "depth": depth,
              **main, "default_variant": default, "variants": figures, "stage_ms": stage_ms, "machine": info}
    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        tag = "_compile" if compile else ""
        write_text_atomic(out_dir / f"trace_{integrator}{tag}.json", json.dumps(result, indent=2))
    return result


def _profiled(once: Callable[[], float], dev: torch.device):
    """Figures of one call of ``once`` under torch.profiler, and the profile."""
    acts = [torch.profiler.ProfilerActivity.CPU] + ([torch.profiler.ProfilerActivity.CUDA] if dev.type == "cuda" else [])
    with torch.profiler.profile(activities=acts) as prof:
        once()
    events = prof.events()
    kernels = [e for e in events if e.device_type == torch.autograd.DeviceType.CUDA]
    aten = [e for e in events if e.name.startswith("aten::") and e.name not in VIEWS
            and (e.cpu_parent is None or not e.cpu_parent.name.startswith("aten::"))]
    fig = {"kernels": len(kernels), "kernel_ms": sum(e.device_time for e in kernels) / 1e3,
           "launches": sum(1 for e in events if e.name in _LAUNCHES), "top_level_aten_ops": len(aten),
           "host_outside_ops_ms": sum(e.self_cpu_time_total for e in events
                                      if not e.name.startswith(("aten::", "cuda", "cu"))) / 1e3,
           "syncs": {n: sum(1 for e in events if e.name == n) for n in _SYNCS}}
    return fig, prof
