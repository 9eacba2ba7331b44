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
_LAUNCHES = ("cudaLaunchKernel", "cuLaunchKernel", "cudaLaunchKernelExC")


def run_trace(scene: str = "cornell", device: str = "cuda", integrator: str = "nee", resolution: int = 256,
              paths: int = 65536, depth: int = 8, compile: bool = False, stages: bool = False, top: int = 25,
              out_dir: Path | None = None, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Profile one batch; returns the figures (and writes ``out_dir/trace_<integrator>[_compile].json``).

    Raises:
        ConfigError: for a count below 1.
    """
    from torchpt.api import resolve_device
    from torchpt.bench.error import machine_info, prepare_scene, synchronize
    from torchpt.integrator import PathTracer
    from torchpt.io.atomic import write_text_atomic

    for name, value in (("resolution", resolution), ("paths", paths), ("depth", depth), ("top", top)):
        if int(value) < 1:
            raise ConfigError(f"bench trace: --{name} must be at least 1, got {value}")
    dev = resolve_device(device)
    sc = prepare_scene(scene, (resolution, resolution)).to(dev)
    settings = RenderSettings(max_depth=depth, integrator=integrator, compile=compile)
    tracer = PathTracer(sc, settings)
    idx = torch.arange(paths, device=dev)
    pixel, sample = idx % resolution**2, idx // resolution**2

    def once() -> float:
        t0 = time.perf_counter()
        tracer.trace(pixel, sample, holds_sample0=True)
        synchronize(dev)
        return time.perf_counter() - t0

    for _ in range(3):
        once()
    wall = sorted(once() for _ in range(5))[2]
    acts = [torch.profiler.ProfilerActivity.CPU] + ([torch.profiler.ProfilerActivity.CUDA] if dev.type == "cuda" else [])
    with torch.profiler.profile(activities=acts) as prof:
        once()
    events = prof.events()
    kernels = [e for e in events if e.device_type == torch.autograd.DeviceType.CUDA]
    kernel_ms = sum(e.device_time for e in kernels) / 1e3
    syncs = {n: sum(1 for e in events if e.name == n) for n in _SYNCS}
    launches = sum(1 for e in events if e.name in _LAUNCHES)
    aten = [e for e in events if e.name.startswith("aten::") and e.name not in VIEWS
            and (e.cpu_parent is None or not e.cpu_parent.name.startswith("aten::"))]
    host_ms = sum(e.self_cpu_time_total for e in events if not e.name.startswith(("aten::", "cuda", "cu"))) / 1e3
    info = machine_info(dev)
    log(f"{scene} {integrator}{' compile' if compile else ''}: {paths} paths, depth {depth}, "
        f"{info.get('gpu', info['cpu'])}")
    log(f"wall (median of 5, unprofiled): {wall * 1e3:.1f} ms")
    log(f"device kernels: {len(kernels)}, summed kernel time {kernel_ms:.1f} ms; launches {launches}; "
        f"top-level aten ops other than views {len(aten)}; host time outside operators {host_ms:.1f} ms")
    log("sync-ish calls: " + ", ".join(f"{k} {v}" for k, v in syncs.items()))
    log(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=top))
    if dev.type == "cuda":
        log(prof.key_averages().table(sort_by="self_device_time_total", row_limit=top))
    stage_ms: dict[str, float] = {}
    if stages:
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
    result = {"scene": scene, "integrator": integrator, "compile": compile, "paths": paths, "depth": depth,
              "wall_ms": wall * 1e3, "kernels": len(kernels), "kernel_ms": kernel_ms, "launches": launches,
              "top_level_aten_ops": len(aten), "host_outside_ops_ms": host_ms, "syncs": syncs,
              "stage_ms": stage_ms, "machine": info}
    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        tag = "_compile" if compile else ""
        write_text_atomic(out_dir / f"trace_{integrator}{tag}.json", json.dumps(result, indent=2))
    return result
