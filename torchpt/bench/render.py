"""``torchpt bench render``: render throughput and time per stage: the defaults with and
without the fused CUDA stages, material sorting and compaction on and off, and the
fixed-shape loop with and without CUDA graphs.

Each (scene, variant) is rendered once to warm up, then ``repeats`` times (the median
is reported), then once more with a device synchronisation around every stage
(``profile_stages``) for the stage columns; that synchronisation costs a little, so the
seconds column comes from the unsynchronised renders.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable

from torchpt.config import RenderSettings
from torchpt.errors import ConfigError
from torchpt.options import TracerOptions

_COMPACTING = TracerOptions(fixed_shapes=False)

#: The compared variants: RenderSettings fields over the defaults. A render only
#: captures a graph for a batch size it meets twice: give it several batches (spp).
VARIANTS: dict[str, dict[str, Any]] = {
    # What torchpt.render picks on the device, and the same without the fused CUDA
    # stages (torchpt.fused): the two sides of that choice in one process.
    "default": {},
    "unfused": {"tracer": TracerOptions(fused=False)},
    "sort+compact": {"tracer": _COMPACTING},
    "nosort+compact": {"sort_materials": False, "tracer": _COMPACTING},
    "sort+nocompact": {"compact": False, "tracer": _COMPACTING},
    "nosort+nocompact": {"sort_materials": False, "compact": False, "tracer": _COMPACTING},
    "fixed": {"tracer": TracerOptions(fixed_shapes=True, cuda_graphs=False)},
    "fixed+graphs": {"tracer": TracerOptions(fixed_shapes=True, cuda_graphs=None)},
}

#: The scenes rendered when none are named; the bunny box where ../shared has it.
DEFAULT_SCENES = ("cornell", "cornell-spheres", "../shared/scenes/cornell_bunny.txt")


def default_scenes() -> list[str]:
    return [s for s in DEFAULT_SCENES if not s.endswith(".txt") or Path(s).is_file()]


def run_render_bench(scenes: list[str] | None = None, device: str = "cpu", resolution: int = 128, spp: int = 4,
                     depth: int = 8, variants: list[str] | None = None, integrator: str = "nee",
                     repeats: int = 2, compile: bool = False, out_dir: Path | None = None,
                     log: Callable[[str], None] = print) -> dict[str, Any]:
    """Time every (scene, variant); returns ``{"meta", "rows", "markdown"}`` and writes
    ``out_dir/bench_render.json`` when ``out_dir`` is given.

    Raises:
        ConfigError: naming an unknown variant, or a count below 1.
    """
    from torchpt.api import render, resolve_device
    from torchpt.bench.error import machine_info, prepare_scene
    from torchpt.integrator import STAGES
    from torchpt.io.atomic import write_text_atomic

    variants = list(VARIANTS) if variants is None else list(variants)
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise ConfigError(f"bench render: unknown variant(s) {', '.join(unknown)}; known: {', '.join(VARIANTS)}")
    for name, value in (("resolution", resolution), ("spp", spp), ("depth", depth), ("repeats", repeats)):
        if int(value) < 1:
            raise ConfigError(f"bench render: --{name} must be at least 1, got {value}")
    dev = resolve_device(device)
    rows = []
    for scene_name in scenes or default_scenes():
        scene = prepare_scene(scene_name, (resolution, resolution)).to(dev)
        for variant in variants:
            settings = RenderSettings(max_depth=depth, integrator=integrator, compile=compile, **VARIANTS[variant])
            render(scene, spp=1, device=dev, settings=settings)  # warm-up (and compile)
            results = sorted((render(scene, spp=spp, device=dev, settings=settings) for _ in range(repeats)),
                             key=lambda r: r.time_seconds)
            t = results[len(results) // 2].time_seconds
            graphs = results[len(results) // 2].settings["cuda_graphs"]
            staged = render(scene, spp=spp, device=dev, settings=settings, profile_stages=True)
            row = {"scene": Path(scene_name).stem, "variant": variant, "seconds": t,
                   "samples_per_s": spp * resolution**2 / t, "cuda_graphs": graphs,
                   "stage_seconds": {k: staged.stage_seconds.get(k, 0.0) for k in STAGES}}
            rows.append(row)
            log(f"{row['scene']:16s} {variant:17s} {t:8.3f}s {row['samples_per_s'] / 1e6:8.3f} Msamples/s  "
                f"graphs {graphs['captures']}/{graphs['replays']}  [ms] "
                + " ".join(f"{k}={row['stage_seconds'][k] * 1e3:.1f}" for k in STAGES))
    meta = dict(machine_info(dev), resolution=resolution, spp=spp, depth=depth, integrator=integrator,
                compile=compile, repeats=repeats)
    lines = ["| scene | variant | s | Msamples/s | graphs captured/replayed | "
             + " | ".join(f"{k} ms" for k in STAGES) + " |", "|---|---|---|---|---|" + "---|" * len(STAGES)]
    lines += [f"| {r['scene']} | {r['variant']} | {r['seconds']:.3f} | {r['samples_per_s'] / 1e6:.3f} | "
              f"{r['cuda_graphs']['captures']}/{r['cuda_graphs']['replays']} | "
              + " | ".join(f"{r['stage_seconds'][k] * 1e3:.1f}" for k in STAGES) + " |" for r in rows]
    result = {"meta": meta, "rows": rows, "markdown": "\n".join(lines)}
    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        write_text_atomic(out_dir / "bench_render.json", json.dumps({"meta": meta, "rows": rows}, indent=2))
    return result
