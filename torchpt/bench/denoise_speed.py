"""``torchpt bench denoise``: ms per call of the denoiser, as a user calls it.

For each image size and feature form (and the shipped learned model), the device's fast
path (the fused Triton kernels on CUDA, the C level on the CPU) and the torch reference
run :func:`torchpt.denoise.atrous` on random fp32 inputs with an albedo; on CUDA also
the raw form replayed as a CUDA graph (:func:`torchpt.denoise.atrous_graph`). Prints a
table and writes ``denoise_speed.json``.
"""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path
from typing import Any, Callable

import torch

__all__ = ["run_denoise_speed"]


def _inputs(h: int, w: int, device: str, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    c = torch.rand(1, 3, h, w, generator=g) * 2
    n = torch.nn.functional.normalize(torch.randn(1, 3, h, w, generator=g), dim=1)
    x = torch.rand(1, 3, h, w, generator=g) * 10
    a = torch.rand(1, 3, h, w, generator=g) * 0.9 + 0.05
    return [t.to(device) for t in (c, n, x, a)]


def _time(fn: Callable[[], Any], device: str, repeat: int) -> float:
    """Median wall milliseconds of ``repeat`` calls after one warm-up, device synchronised."""
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    fn()
    sync()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def run_denoise_speed(sizes: list[tuple[int, int]], levels: int, device: str, repeat: int, out_dir: Path | None,
                      log: Callable[[str], None] = print) -> dict[str, Any]:
    from torchpt.bench.error import machine_info
    from torchpt.denoise import atrous, atrous_graph
    from torchpt.denoise.learned import LearnedATrous

    rows = []
    cuda = device.startswith("cuda")
    # "auto" is the fast path of the device: the fused Triton kernels on CUDA, the C
    # level on the CPU; "torch" the reference.
    paths = {"triton": "auto", "torch": "torch"} if cuda else {"C": "auto", "torch": "torch"}
    learned = {name: LearnedATrous.pretrained(device, backend=b) for name, b in paths.items()}
    with torch.no_grad():
        for w, h in sizes:
            c, n, x, a = _inputs(h, w, device)
            for features in ("normalized", "raw", "learned"):
                for path, backend in paths.items():
                    if features == "learned":
                        fn = lambda m=learned[path]: m(c, n, x, a)  # noqa: E731
                    else:
                        fn = lambda f=features, b=backend: atrous(c, n, x, albedo=a, levels=levels, features=f,  # noqa: E731
                                                                   backend=b)
                    ms = _time(fn, device, repeat)
                    rows.append({"size": f"{w}x{h}", "features": features, "path": path, "ms": ms})
                    log(f"  {w}x{h} {features:10} {path:6} {ms:9.3f} ms")
            if cuda:
                g = atrous_graph(c, n, x, albedo=a, levels=levels)
                rows.append({"size": f"{w}x{h}", "features": "raw", "path": "triton graph", "ms": _time(g, device, repeat)})
    lines = [f"| size | features | path | ms per call (L = {levels}) |", "|---|---|---|---:|"]
    lines += [f"| {r['size']} | {r['features']} | {r['path']} | {r['ms']:.3f} |" for r in rows]
    result = {"machine": machine_info(torch.device(device)), "levels": levels, "repeat": repeat, "rows": rows,
              "markdown": "\n".join(lines)}
    if out_dir is not None:
        from torchpt.io.atomic import write_text_atomic

        Path(out_dir).mkdir(parents=True, exist_ok=True)
        write_text_atomic(Path(out_dir) / "denoise_speed.json", json.dumps(result, indent=1, default=str) + "\n")
    return result
