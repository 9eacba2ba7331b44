"""The Python API: ``render`` a scene, ``save`` the result."""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import torch

from torchpt.config import RenderSettings
from torchpt.distributed import current_shard
from torchpt.errors import ConfigError
from torchpt.film import Film
from torchpt.integrator import PathTracer
from torchpt.scene import Scene

# Bytes of working set per path in flight, measured on the Cornell scenes (rays,
# surfaces, BSDF temporaries, candidate pairs); the batch size follows from it.
BYTES_PER_PATH = 1024


@dataclass
class RenderResult:
    """A finished (or interrupted) render.

    color (H, W, 3) linear radiance; variance (H, W, 3) variance of each pixel's
    mean; aovs: ``position``, ``normal``, ``albedo`` (H, W, 3), ``depth``,
    ``material`` (H, W, 1). ``spp`` is the number of samples actually taken.
    """

    color: torch.Tensor
    variance: torch.Tensor
    aovs: dict[str, torch.Tensor]
    spp: int
    seed: int
    scene_name: str
    time_seconds: float
    interrupted: bool = False
    nonfinite_paths: int = 0
    stage_seconds: dict[str, float] = field(default_factory=dict)
    settings: dict[str, Any] = field(default_factory=dict)


def resolve_device(device: str | torch.device | None) -> torch.device:
    if device is None or str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda requested but CUDA is not available (torch.cuda.is_available() is False)")
    return dev


# Paths per batch below which a device is mostly waiting on per-launch overheads: a
# bounce costs about the same on an H100 from 65k to 1M paths.
MIN_BATCH_PATHS = {"cpu": 1 << 18, "cuda": 1 << 22}


def memory_budget_mb(settings: RenderSettings, device: torch.device | str = "cpu") -> int:
    """The batch working-set budget: the setting, or by default 1 GiB on the CPU and an
    eighth of the GPU's memory (at most 16 GiB) on CUDA."""
    if settings.memory_budget_mb is not None:
        return int(settings.memory_budget_mb)
    dev = torch.device(device)
    if dev.type == "cuda" and torch.cuda.is_available():
        total = torch.cuda.get_device_properties(dev).total_memory
        return int(min(16384, max(1024, total // 8 // 2**20)))
    return 1024


def choose_batch_spp(width: int, height: int, spp: int, settings: RenderSettings,
                     device: torch.device | str = "cpu") -> int:
    """Samples per pixel per batch: bounded by the memory budget; otherwise an eighth of
    the total, so progress (and an interrupted render) has a fine grain, unless that
    leaves batches too small to keep the device busy."""
    if settings.batch_spp is not None:
        return max(1, min(int(settings.batch_spp), spp))
    by_memory = memory_budget_mb(settings, device) * 2**20 // (BYTES_PER_PATH * width * height)
    min_paths = MIN_BATCH_PATHS.get(torch.device(device).type, MIN_BATCH_PATHS["cpu"])
    wanted = max(math.ceil(spp / 8), math.ceil(min_paths / (width * height)))
    return int(max(1, min(by_memory, wanted, spp)))


def render(scene: Scene, spp: int | None = None, seed: int | None = None, device: str | torch.device | None = None,
           settings: RenderSettings | None = None, *, progress: Callable[[int, int], None] | None = None,
           profile_stages: bool = False) -> RenderResult:
    """Render ``scene``; keyword arguments override ``settings``.

    ``progress(done_spp, total_spp)`` is called after every batch. A
    KeyboardInterrupt between or during batches stops the render and returns what
    the completed batches accumulated (``interrupted=True``, ``spp`` = samples done).
    """
    settings = dataclasses.replace(settings or RenderSettings())
    if spp is not None:
        settings.spp = spp
    if seed is not None:
        settings.seed = seed
    settings.validate()
    dev = resolve_device(device) if device is not None else scene.device
    dtype = torch.float64 if settings.dtype == "float64" else torch.float32
    if scene.device != dev or scene.materials.base_color.dtype != dtype:
        scene = scene.to(dev, dtype)
    total = int(settings.spp or scene.spp)
    scene, shift = scene.recentered()  # far-away scenes are traced near the origin
    cam = scene.camera
    W, H = cam.width, cam.height
    tracer = PathTracer(scene, settings, profile_stages=profile_stages)
    film = Film(W, H, dev, dtype)
    batch_spp = choose_batch_spp(W, H, total, settings, dev)
    pixels = torch.arange(W * H, device=dev)
    shard = current_shard()
    t0 = time.perf_counter()
    done, interrupted, batch_index = 0, False, 0
    try:
        while done < total:
            n = min(batch_spp, total - done)
            if shard.owns(batch_index):  # batch boundaries do not depend on the number of ranks
                pixel = pixels.repeat(n)
                sample = done + torch.arange(n, device=dev).repeat_interleave(W * H)
                batch = tracer.trace(pixel, sample, holds_sample0=(done == 0))
                with tracer.timer("accumulate"):
                    film.add(batch, n)
                if progress is not None:
                    progress(min(total, done + n * shard.world_size), total)
            done += n
            batch_index += 1
    except KeyboardInterrupt:
        if shard.world_size > 1:
            raise
        interrupted = True
    if shard.world_size > 1:
        film.reduce_across_ranks()
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
    elapsed = time.perf_counter() - t0
    aovs = film.aovs()
    if bool(shift.abs().max() > 0):
        hit = aovs["depth"] > 0
        aovs["position"] = torch.where(hit, aovs["position"] + shift.to(aovs["position"]), aovs["position"])
    return RenderResult(color=film.color(), variance=film.variance(), aovs=aovs, spp=film.samples,
                        seed=settings.seed, scene_name=scene.name, time_seconds=elapsed, interrupted=interrupted,
                        nonfinite_paths=int(film.nonfinite), stage_seconds=dict(tracer.timer.seconds),
                        settings={**dataclasses.asdict(settings), "spp": total, "batch_spp": batch_spp,
                                  "max_depth": tracer.max_depth, "device": str(dev)})


AOV_NAMES = ("albedo", "normal", "position", "depth", "material")


def aov_preview(name: str, image: torch.Tensor) -> torch.Tensor:
    """A display version (H, W, 3) in [0, 1] of an AOV, like the original G-buffer views."""
    img = image.detach().float()
    if name == "normal":
        return (img * 0.5 + 0.5).clamp(0, 1) * (img.norm(dim=-1, keepdim=True) > 0)
    if name == "position":
        mask = (img.abs().sum(-1, keepdim=True) > 0)
        lo = torch.where(mask, img, torch.full_like(img, float("inf"))).amin(dim=(0, 1))
        hi = torch.where(mask, img, torch.full_like(img, -float("inf"))).amax(dim=(0, 1))
        lo, hi = lo.nan_to_num(0.0, 0.0, 0.0), hi.nan_to_num(1.0, 1.0, 1.0)
        return ((img - lo) / (hi - lo).clamp_min(1e-12)).clamp(0, 1) * mask
    if name == "depth":
        d = img[..., 0]
        mask = d > 0
        hi = d.max().clamp_min(1e-12)
        lo = torch.where(mask, d, hi).min()
        v = (1.0 - 0.85 * (d - lo) / (hi - lo).clamp_min(1e-12)).clamp(0, 1) * mask  # near = bright, misses black
        return v[..., None].expand(*d.shape, 3)
    if name == "material":
        m = img[..., 0].long()
        # A fixed pseudo-random colour per id; misses are black.
        h = (m * 2654435761 + 12345) % 16777216
        rgb = torch.stack([(h >> 16) & 255, (h >> 8) & 255, h & 255], dim=-1).float() / 255.0
        return rgb * (m >= 0)[..., None]
    return img.clamp(0, 1)


def save(result: RenderResult, out_dir: str | Path = "out", name: str | None = None, *, tonemap: str = "clamp",
         exposure: float = 0.0, aovs: bool = True, extra_metadata: dict[str, Any] | None = None) -> list[Path]:
    """Write ``<name>.exr`` (linear float32 with metadata), ``<name>.png`` (sRGB) and the
    AOVs ``<name>.<aov>.exr/.png``. Every file is written atomically. Returns the paths."""
    from torchpt.io.images import write_image
    from torchpt.tonemap import tonemap as tonemap_fn

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    name = name or result.scene_name
    meta = {"torchpt:spp": int(result.spp), "torchpt:seed": int(result.seed), "torchpt:scene": str(result.scene_name),
            "torchpt:render_seconds": float(result.time_seconds), "torchpt:interrupted": int(result.interrupted),
            **(extra_metadata or {})}
    color = result.color.detach().float().cpu()
    written = []
    path = out / f"{name}.exr"
    write_image(path, color.numpy(), metadata=meta)
    written.append(path)
    path = out / f"{name}.png"
    write_image(path, tonemap_fn(color, mode=tonemap, exposure=exposure).numpy())
    written.append(path)
    if aovs:
        for aov in AOV_NAMES:
            img = result.aovs[aov].detach().float().cpu()
            path = out / f"{name}.{aov}.exr"
            write_image(path, img.numpy(), metadata=meta)
            written.append(path)
            path = out / f"{name}.{aov}.png"
            write_image(path, aov_preview(aov, img).numpy())
            written.append(path)
    return written


def denoise_settings(settings: dict[str, Any] | None):
    """:class:`torchpt.denoise.DenoiseSettings` from a config mapping, with strict keys."""
    from torchpt.denoise import DenoiseSettings

    fields = {f.name for f in dataclasses.fields(DenoiseSettings)}
    unknown = sorted(set(settings or {}) - fields)
    if unknown:
        raise ConfigError(f"unknown denoise key(s) {', '.join(unknown)}; known: {', '.join(sorted(fields))}")
    return DenoiseSettings(**(settings or {}))


def denoise_result(result: RenderResult, out_dir: str | Path, name: str, settings: dict[str, Any] | None = None, *,
                   tonemap: str = "clamp", exposure: float = 0.0) -> list[Path]:
    """Denoise a render with its own first-hit G-buffer; writes ``<name>.denoised.exr/png``.

    ``settings`` maps onto :class:`torchpt.denoise.DenoiseSettings` (strict keys).
    The per-pixel variance goes along, for the variance-guided option.
    """
    from torchpt.denoise import denoise_image
    from torchpt.io.images import write_image
    from torchpt.tonemap import tonemap as tonemap_fn

    ds = denoise_settings(settings)
    t0 = time.perf_counter()
    aov = result.aovs
    denoised = denoise_image(result.color.detach(), aov["normal"], aov["position"], albedo=aov["albedo"],
                             variance=result.variance.detach().mean(-1, keepdim=True), settings=ds)
    seconds = time.perf_counter() - t0
    img = denoised.detach().float().cpu()
    out = Path(out_dir)
    meta = {"torchpt:spp": int(result.spp), "torchpt:seed": int(result.seed), "torchpt:scene": str(result.scene_name),
            "torchpt:denoise_seconds": float(seconds),
            **{f"torchpt:denoise:{k}": (v if isinstance(v, (int, float, str)) else str(v))
               for k, v in ds.to_dict().items() if v is not None}}
    paths = [out / f"{name}.denoised.exr", out / f"{name}.denoised.png"]
    write_image(paths[0], img.numpy(), metadata=meta)
    write_image(paths[1], tonemap_fn(img, mode=tonemap, exposure=exposure).numpy())
    return paths
