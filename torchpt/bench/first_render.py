"""What the first render of a process costs over the second: one JSON line.

    python -m torchpt.bench.first_render SCENE [--resolution 512] [--spp 64] [--device cuda] [--accel auto]
                                               [--sample-main-thread]

Run it in fresh processes, once with empty kernel caches (``TRITON_CACHE_DIR`` and
``TORCHINDUCTOR_CACHE_DIR`` pointing at new folders) and once with the same folders
again: the cold and the warm first render. Both renders of the process are timed
end to end (the tracer's setup included), with the warm-up split of ``stage_seconds``.
Importing the renderer's modules (``import_s``: torch, torchpt's API and the Triton
package it loads) and the CUDA context (``context_s``) come before either, as in any
program that renders twice. ``--sample-main-thread`` adds where the main thread was
during the first render (``first_main_thread``: the functions longest on its stack, in
seconds, from a sample every 2 ms): the tracer's setup and the first batch run there,
while the Triton kernels compile on threads of their own.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys
import threading
import time


class MainThreadSampler:
    """Reads the main thread's stack every ``interval`` seconds between ``start()`` and
    ``stop()``; ``top(n)``: the n functions on it longest, as (file:function, seconds on
    the stack, seconds innermost). Each sample stands for the time since the one before:
    while the main thread runs Python, the sampler waits for the GIL (up to the
    interpreter's switch interval), so samples come further apart there."""

    def __init__(self, interval: float = 0.002) -> None:
        self.interval = interval
        self.on_stack: collections.Counter = collections.Counter()  # seconds
        self.innermost: collections.Counter = collections.Counter()
        self.samples = 0
        self.seconds = 0.0
        self._stop = threading.Event()
        self._t0 = time.perf_counter()
        self._thread = threading.Thread(target=self._run, name="first-render-sampler", daemon=True)

    @staticmethod
    def _name(frame) -> str:
        code = frame.f_code
        return f"{os.path.basename(os.path.dirname(code.co_filename))}/{os.path.basename(code.co_filename)}:{code.co_name}"

    def _run(self) -> None:
        main = threading.main_thread().ident
        last = self._t0
        while not self._stop.wait(self.interval):
            frame = sys._current_frames().get(main)
            now = time.perf_counter()
            dt, last = now - last, now
            if frame is None:
                continue
            self.samples += 1
            self.innermost[self._name(frame)] += dt
            seen = set()
            while frame is not None:
                name = self._name(frame)
                if name not in seen:
                    seen.add(name)
                    self.on_stack[name] += dt
                frame = frame.f_back

    def start(self) -> None:
        self._t0 = time.perf_counter()
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()
        self.seconds = time.perf_counter() - self._t0

    def top(self, n: int = 30) -> list[tuple[str, float, float]]:
        return [(name, round(t, 3), round(self.innermost[name], 3)) for name, t in self.on_stack.most_common(n)]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="first_render", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene")
    p.add_argument("--resolution", type=int, default=512)
    p.add_argument("--spp", type=int, default=64)
    p.add_argument("--device", default="cuda")
    p.add_argument("--accel", default="auto")
    p.add_argument("--compile", action="store_true")
    p.add_argument("--profile", action="store_true", help="per-stage times too (a device sync around each stage)")
    p.add_argument("--sample-main-thread", action="store_true",
                   help="where the main thread was during the first render (a stack sample every 2 ms)")
    p.add_argument("--label", default="")
    a = p.parse_args(argv)
    t_start = time.perf_counter()
    from torchpt.cpu_threads import prefer_passive_waiting

    prefer_passive_waiting()  # as the torchpt command: before torch loads OpenMP
    import torch

    import torchpt
    from torchpt.config import RenderSettings

    render = torchpt.render  # the renderer's modules (and Triton with them) load here, in import_s

    dev = torch.device(a.device)
    t0 = time.perf_counter()
    import_s = t0 - t_start
    if dev.type == "cuda":
        torch.zeros(1, device=dev)  # the CUDA context, outside the renders
    context_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    scene = torchpt.load_scene(a.scene)
    scene.camera.width = scene.camera.height = a.resolution
    scene = scene.to(dev)
    load_s = time.perf_counter() - t0
    settings = RenderSettings(accel=a.accel, compile=a.compile)
    out = {"label": a.label, "scene": scene.name, "resolution": a.resolution, "spp": a.spp, "device": str(dev),
           "accel": a.accel, "compile": a.compile, "import_s": import_s,
           "context_s": context_s, "load_s": load_s}
    for run in ("first", "second"):
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        sampler = MainThreadSampler() if a.sample_main_thread and run == "first" else None
        t0 = time.perf_counter()
        if sampler is not None:
            sampler.start()
        res = render(scene, spp=a.spp, seed=1, settings=settings, profile_stages=a.profile)
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        out[f"{run}_s"] = time.perf_counter() - t0
        if sampler is not None:
            sampler.stop()
            out["first_main_thread"] = sampler.top()
        out[f"{run}_stages"] = {k: round(v, 4) for k, v in res.stage_seconds.items()}
        out[f"{run}_msamples_per_s"] = a.spp * a.resolution ** 2 / res.time_seconds / 1e6
    out["penalty_s"] = out["first_s"] - out["second_s"]
    from torchpt import triton_warmup

    # The Triton kernels' background compiles (seconds of their steps; waited_s: what the
    # first launch still waited for each).
    out["triton_precompile"] = [{k: round(v, 3) if isinstance(v, float) else v for k, v in t.items()}
                                for t in triton_warmup.times()]
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
