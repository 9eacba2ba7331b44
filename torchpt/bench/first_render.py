"""What the first render of a process costs over the second: one JSON line.

    python -m torchpt.bench.first_render SCENE [--resolution 512] [--spp 64] [--device cuda] [--accel auto]

Run it in fresh processes, once with empty kernel caches (``TRITON_CACHE_DIR`` and
``TORCHINDUCTOR_CACHE_DIR`` pointing at new folders) and once with the same folders
again: the cold and the warm first render. Both renders of the process are timed
end to end (the tracer's setup included), with the warm-up split of ``stage_seconds``.
Importing the renderer's modules (``import_s``: torch, torchpt's API and the Triton
package it loads) and the CUDA context (``context_s``) come before either, as in any
program that renders twice.
"""

from __future__ import annotations

import argparse
import json
import time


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
        t0 = time.perf_counter()
        res = render(scene, spp=a.spp, seed=1, settings=settings, profile_stages=a.profile)
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        out[f"{run}_s"] = time.perf_counter() - t0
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
