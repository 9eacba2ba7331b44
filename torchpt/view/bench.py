"""Frames per second of the viewer without a browser: the render and presenter threads
of :class:`~torchpt.view.loop.ViewerLoop` run as on the page, and each drawn frame
goes to a sink (the viser server's image message, JPEG-encoded, when one is given).

Three cases: the noisy image accumulating (``beauty``), the denoised one (the filter
runs on every frame), and ``orbit``: the camera moves after every frame, so each
frame is one fresh batch, as while a user drags the view.
"""

from __future__ import annotations

import json
import math
import statistics
import time
from typing import Callable

import torch

from torchpt.config import RenderSettings
from torchpt.view.display import DisplaySettings, Frame
from torchpt.view.loop import ViewerLoop
from torchpt.view.state import Accumulator, CameraPose

__all__ = ["benchmark", "format_table"]

WARMUP_FRAMES = 5  # the first batches compile kernels and size the batches


def orbit_camera(pose: CameraPose, degrees: float) -> CameraPose:
    """``pose`` turned about the up axis through its lookat point."""
    a = math.radians(degrees)
    e = [x - c for x, c in zip(pose.eye, pose.lookat)]
    u = [x / math.sqrt(sum(v * v for v in pose.up)) for x in pose.up]
    d = sum(x * y for x, y in zip(e, u))
    par = [d * x for x in u]
    perp = [x - p for x, p in zip(e, par)]
    cross = [u[1] * perp[2] - u[2] * perp[1], u[2] * perp[0] - u[0] * perp[2], u[0] * perp[1] - u[1] * perp[0]]
    rot = [c + p + math.cos(a) * q + math.sin(a) * r for c, p, q, r in zip(pose.lookat, par, perp, cross)]
    return CameraPose(tuple(rot), pose.lookat, pose.up, pose.fov_y)


def benchmark(scene, *, device=None, resolution=(512, 512), frames: int = 60, settings: RenderSettings | None = None,
              cases=("beauty", "denoised", "orbit"), send: Callable[[Frame], None] | None = None,
              max_fps: float = 1000.0, timeout: float = 300.0) -> list[dict]:
    """One row per case: frames drawn per second after :data:`WARMUP_FRAMES`, the
    render's rate meanwhile, and the median milliseconds the presenter took to draw a
    frame (``draw_ms``) and, of that, to denoise it (``denoise_ms``)."""
    acc = Accumulator(scene, settings, device, resolution=resolution)
    start_pose = acc.pose
    rows = []
    for case in cases:
        acc.set_camera(start_pose)
        acc.reset()
        times: list[float] = []
        spp_at: list[int] = []
        denoise_s: list[float] = []
        loop: ViewerLoop | None = None

        def sink(frame: Frame, stats: dict, case=case) -> None:
            if send is not None:
                send(frame)
            times.append(time.perf_counter())
            spp_at.append(stats["spp"])
            if len(times) > WARMUP_FRAMES and frame.denoise_seconds > 0:
                denoise_s.append(frame.denoise_seconds)
            if case == "orbit":
                loop.set_camera(orbit_camera(start_pose, len(times)))

        view = "denoised" if case == "denoised" else "beauty"
        loop = ViewerLoop(acc, sink, display=DisplaySettings(view=view), max_fps=max_fps)
        loop.start()
        loop.wait_for(lambda s: len(times) >= frames + WARMUP_FRAMES + 1, timeout)
        loop.stop()
        n = len(times) - WARMUP_FRAMES - 1
        seconds = times[-1] - times[WARMUP_FRAMES] if n > 0 else float("nan")
        rows.append({"case": case, "width": acc.width, "height": acc.height, "frames": max(n, 0),
                     "seconds": seconds, "fps": n / seconds if n > 0 else 0.0, "spp": acc.spp,
                     "msamples_per_s": acc.samples_per_second / 1e6, "batch_spp": acc.batch_spp,
                     "dropped": loop.stats()["dropped"], "graph_replays": acc.graph_counts["replays"],
                     "graph_captures": acc.graph_counts["captures"], "graph_failure": acc.graph_failure,
                     "draw_ms": 1e3 * loop.stats()["draw_seconds"],
                     "denoise_ms": 1e3 * statistics.median(denoise_s) if denoise_s else 0.0})
    return rows


def machine(device) -> str:
    """The device in words: the GPU's name, or the CPU's model and torch's thread count."""
    from torchpt.bench.error import machine_info

    info = machine_info(device if device is not None else "cpu")
    return info.get("gpu") or f"{info['cpu']} ({info['torch_threads']} torch threads, {info['cpu_count']} cores)"


def format_table(rows: list[dict], device) -> str:
    lines = [f"torchpt view frame rate on {machine(device)} (torch {torch.__version__})",
             f"{'case':10} {'size':>9} {'frames':>6} {'fps':>7} {'Msamples/s':>10} {'spp':>6} {'batch spp':>9} "
             f"{'dropped':>7} {'graphs':>6} {'draw ms':>7} {'denoise ms':>10}"]
    for r in rows:
        lines.append(f"{r['case']:10} {r['width']:>4}x{r['height']:<4} {r['frames']:>6} {r['fps']:>7.1f} "
                     f"{r['msamples_per_s']:>10.2f} {r['spp']:>6} {r['batch_spp']:>9} {r['dropped']:>7} "
                     f"{r['graph_replays']:>6} {r.get('draw_ms', 0.0):>7.1f} {r.get('denoise_ms', 0.0):>10.1f}")
    failures = sorted({r["graph_failure"] for r in rows if r.get("graph_failure")})
    lines += [f"CUDA graph capture failed ({f}): batches of that size were traced eagerly" for f in failures]
    return "\n".join(lines)


def write_json(path, rows: list[dict], device) -> None:
    from torchpt.io.atomic import write_text_atomic

    from torchpt.bench.error import machine_info

    doc = {"machine": machine_info(device if device is not None else "cpu"), "rows": rows}
    write_text_atomic(path, json.dumps(doc, indent=2) + "\n")
