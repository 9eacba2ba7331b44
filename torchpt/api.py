"""The Python API: ``render`` a scene, ``save`` the result."""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import torch

from torchpt.config import RenderSettings
from torchpt.distributed import all_reduce_sum, current_shard
from torchpt.errors import ConfigError
from torchpt.film import Film
from torchpt.gradients import GRAPH_BYTES_PER_PATH, RenderJob, batch_rays, differentiable_tensors, replayed_color
from torchpt.graphs import fixed_shapes_pay, graphed_trace
from torchpt.integrator import PathTracer
from torchpt.limits import host_memory_available, over_limit
from torchpt.scene import Scene
from torchpt.scene_values import check_scene_extent, check_scene_values


class NonFiniteRadianceWarning(UserWarning):
    """Some paths of a render gave NaN or infinite radiance and were dropped."""


@dataclass
class RenderResult:
    """A finished (or interrupted) render.

    color (H, W, 3) linear radiance; variance (H, W, 3) variance of each pixel's
    mean, estimated as if its samples were independent (with the default stratified
    ``sobol`` sampler the actual error of the mean is smaller: about half of this
    variance on the Cornell box); aovs: ``position``, ``normal``, ``albedo`` (H, W, 3), ``depth``,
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
    """``device`` as a :class:`torch.device`: ``auto``/None is CUDA when available, else the CPU.

    Raises:
        ConfigError: naming the value for an unknown device or a CUDA device this machine lacks.
    """
    if device is None or str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise ConfigError(f"device {str(device)!r} is not a device; use cpu, cuda, cuda:N or auto") from None
    if dev.type not in ("cpu", "cuda"):
        raise ConfigError(f"device {str(device)!r}: torchpt renders on cpu or cuda (cuda:N), not {dev.type}")
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"device {str(device)!r} requested but CUDA is not available "
                              "(torch.cuda.is_available() is False)")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ConfigError(f"device {str(device)!r}: this machine has {torch.cuda.device_count()} CUDA "
                              f"device(s), numbered from 0")
    return dev


# Paths per batch below which a device is mostly waiting on per-launch overheads: a
# bounce costs about the same on an H100 from 65k to 1M paths, and cornell at 512²
# rendered 30 Msamples/s in batches of 16 spp (4M paths), 49 at 32 and 61 at 64 (H100),
# so CUDA batches aim at 64 spp of 512². On the CPU each batch pays ~1000 tensor ops a
# bounce whatever its size: cornell_spheres at 128², 64 spp (compile: true) took 1.72 s
# in batches of 4-16 spp and 1.54 s in one batch of 1M paths (~770 bytes each).
MIN_BATCH_PATHS = {"cpu": 1 << 20, "cuda": 1 << 24}


def memory_budget_mb(settings: RenderSettings, device: torch.device | str = "cpu") -> int:
    """The batch working-set budget: the setting, or by default 1 GiB on the CPU and a
    quarter of the GPU's memory (at most 32 GiB) on CUDA (a batch's measured peak is
    ~620 bytes per path, under the 1 KiB ``TracerOptions.bytes_per_path`` budgets)."""
    if settings.memory_budget_mb is not None:
        return int(settings.memory_budget_mb)
    dev = torch.device(device)
    if dev.type == "cuda" and torch.cuda.is_available():
        total = torch.cuda.get_device_properties(dev).total_memory
        return int(min(32768, max(1024, total // 4 // 2**20)))
    return 1024


def choose_batch_spp(width: int, height: int, spp: int, settings: RenderSettings,
                     device: torch.device | str = "cpu", bytes_per_path: int | None = None) -> int:
    """Samples per pixel per batch, at most: bounded by the memory budget; otherwise an
    eighth of the total, so progress (and an interrupted render) has a fine grain, unless
    that leaves batches too small to keep the device busy. 1 when one sample of every
    pixel is already over the budget (the render is then tiled: :func:`plan_batches`).
    ``bytes_per_path``: a path's share of the budget (more for a replayed render, whose
    batches hold a graph: :mod:`torchpt.gradients`)."""
    if settings.batch_spp is not None:
        return max(1, min(int(settings.batch_spp), spp))
    per_path = bytes_per_path or settings.tracer.bytes_per_path
    by_memory = memory_budget_mb(settings, device) * 2**20 // (per_path * width * height)
    min_paths = MIN_BATCH_PATHS.get(torch.device(device).type, MIN_BATCH_PATHS["cpu"])
    wanted = max(math.ceil(spp / 8), math.ceil(min_paths / (width * height)))
    return int(max(1, min(by_memory, wanted, spp)))


# Paths in a render's first batch. On a CPU about a second, so an early Ctrl-C already
# keeps something, and later batches double from it (each batch pays ~1000 tensor ops a
# bounce whatever its size, so a smaller first batch costs throughput). On a GPU the
# first batch of a process pays the kernel compiles and first allocations: a small one
# separates that warm-up from the steady state (``stage_seconds``), and the next batch
# goes straight to the cap. Once the kernels are warm (:func:`kernels_warm`) a GPU render
# starts at the cap: a small batch is bound by the host issuing its ~1000 kernels a
# bounce (2^20 paths of cornell took 76 ms where the steady rate gives 8 ms).
FIRST_BATCH_PATHS = {"cpu": 1 << 19, "cuda": 1 << 20}

#: What this process has rendered to the end: :func:`kernel_key` of each render.
_rendered_kernels: set[tuple] = set()


def kernel_key(scene: Scene, settings: RenderSettings, device: torch.device) -> tuple:
    """What decides the kernels a render runs (and so compiles the first time): the
    device, the integrator, the accelerator, ``compile`` and the scene's features."""
    return (str(device), settings.integrator, settings.accel, bool(settings.compile), settings.tracer.fixed_shapes,
            tuple(sorted(scene.features().items())))


def kernels_warm(key: tuple) -> bool:
    """Whether a render of :func:`kernel_key` ``key`` has finished in this process, so
    that its kernels are compiled and loaded."""
    return key in _rendered_kernels


def plan_batches(width: int, height: int, spp: int, settings: RenderSettings,
                 device: torch.device | str = "cpu", bytes_per_path: int | None = None, warm: bool = False):
    """The render's batches, in order, as (first sample, samples, first pixel, end pixel).

    Batches start at :data:`FIRST_BATCH_PATHS` paths and double up to
    :func:`choose_batch_spp` (on CUDA: go to it at once), so an interrupted render has
    finished something soon and its progress shows early. ``warm`` (the render's kernels
    already ran in this process): on CUDA every batch takes the cap, the first too. When one sample of every pixel is over the memory budget,
    each pass of one sample is split into tiles of consecutive pixels that fit it. The
    boundaries depend on the settings, never on the number of processes.
    """
    hw = width * height
    cap = choose_batch_spp(width, height, spp, settings, device, bytes_per_path)
    paths = memory_budget_mb(settings, device) * 2**20 // (bytes_per_path or settings.tracer.bytes_per_path)
    if settings.batch_spp is None and paths < hw:
        tile = max(settings.tracer.min_tile_pixels, int(paths))
        for s in range(spp):
            for p0 in range(0, hw, tile):
                yield s, 1, p0, min(hw, p0 + tile)
        return
    kind = torch.device(device).type
    first = FIRST_BATCH_PATHS.get(kind, FIRST_BATCH_PATHS["cpu"])
    n = (cap if settings.batch_spp is not None or (warm and kind == "cuda") else
         max(1, min(cap, math.ceil(first / hw))))
    done = 0
    while done < spp:
        n = min(n, spp - done)
        yield done, n, 0, hw
        done += n
        n = cap if kind == "cuda" else min(cap, 2 * n)


def replay_batches(width: int, height: int, spp: int, settings: RenderSettings,
                   device: torch.device | str = "cpu") -> RenderSettings:
    """``settings`` with the ``batch_spp`` of a replayed render (unless set): whole passes of
    the image up to ``settings.tracer.replay_paths`` paths, within the memory budget at
    ``settings.tracer.bytes_per_path + GRAPH_BYTES_PER_PATH`` a path. Unlike a render without gradients,
    batches do not grow with the spp, and neither does the memory of the backward pass.
    When one pass is over the budget the plan tiles it, as it would without gradients."""
    if settings.batch_spp is not None:
        return settings
    hw = width * height
    per_path = settings.tracer.bytes_per_path + GRAPH_BYTES_PER_PATH
    by_memory = memory_budget_mb(settings, device) * 2**20 // (per_path * hw)
    if by_memory < 1:
        return settings
    most = settings.tracer.replay_paths // hw  # whole passes: a pass over the bound is one batch
    return dataclasses.replace(settings, batch_spp=int(max(1, min(by_memory, most, spp))))


def check_film_fits(width: int, height: int, device: torch.device, dtype: torch.dtype) -> None:
    """Raise :class:`ConfigError` when the film of a ``width`` x ``height`` render cannot
    fit the device's free memory (the batches are bounded by the memory budget; the
    film, which every pixel needs at once, is not)."""
    need = width * height * Film.bytes_per_pixel(dtype)
    free = _free_memory(device)
    if free is not None and need > free:
        raise ConfigError(f"resolution {width}x{height} needs {need / 2**30:.1f} GiB for the image buffers "
                          f"alone, and {device} has {free / 2**30:.1f} GiB free; lower the resolution")


def _free_memory(device: torch.device) -> int | None:
    if device.type == "cuda":
        return torch.cuda.mem_get_info(device)[0]
    return host_memory_available()  # free RAM, RLIMIT_AS and the cgroup's memory.max


def _check_limits(scene: Scene, settings: RenderSettings) -> None:
    """ConfigError when the render asks past ``settings.limits`` (a scene built in code
    is checked here; scene files are checked as they are read)."""
    lim, where = settings.limits, f" ({scene.source})" if scene.source else ""
    depth = int(settings.max_depth or scene.max_depth)
    if depth > lim.max_depth:
        raise ConfigError(over_limit(f"the path depth{where}", depth, lim.max_depth, "max_depth"))
    side = max(scene.camera.width, scene.camera.height)
    if side > lim.max_resolution:
        raise ConfigError(over_limit(f"the resolution's larger side{where}", side, lim.max_resolution,
                                     "max_resolution"))


class WarmupClock:
    """Splits a render's batch time into first-batch overhead and steady state.

    The first batch pays what later ones do not: kernel compiles (Triton, inductor),
    the allocator's first requests, lazy module loads. Its end is timed (one device
    sync); the overhead is its time less its paths at the later batches' rate.
    """

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.t0 = time.perf_counter()
        self.first_seconds: float | None = None
        self.first_paths = 0
        self.paths = 0

    def batch_done(self, paths: int) -> None:
        self.paths += paths
        if self.first_seconds is None:
            if self.device.type == "cuda":
                torch.cuda.synchronize(self.device)
            self.first_seconds = time.perf_counter() - self.t0
            self.first_paths = paths

    def split(self, elapsed: float) -> dict[str, float]:
        """``first_batch`` (its seconds), ``warmup`` (its overhead: 0 when it was the only
        batch, which leaves nothing to compare with) and ``steady`` (elapsed - warmup)."""
        if self.first_seconds is None:
            return {}
        rest_paths = self.paths - self.first_paths
        warmup = 0.0
        if rest_paths > 0:
            per_path = max(elapsed - self.first_seconds, 0.0) / rest_paths
            warmup = max(0.0, self.first_seconds - per_path * self.first_paths)
        return {"first_batch": self.first_seconds, "warmup": warmup, "steady": elapsed - warmup}


def render(scene: Scene, spp: int | None = None, seed: int | None = None, device: str | torch.device | None = None,
           settings: RenderSettings | None = None, *, progress: Callable[[float, int], None] | None = None,
           profile_stages: bool = False) -> RenderResult:
    """Render ``scene``; keyword arguments override ``settings``.

    ``device`` None renders where the scene's tensors are when that is a GPU, and
    otherwise on CUDA when it is available, else on the CPU (the CLI's ``auto``), so
    that the same call runs on a machine with or without a GPU.

    ``stage_seconds`` of the result holds ``setup`` (building the tracer: BVH, light
    tables), ``first_batch``, ``warmup`` (the first batch's overhead over the steady
    rate: kernel compiles, first allocations) and ``steady`` (``time_seconds`` less the
    warm-up), plus the per-stage times with ``profile_stages``.

    ``progress(done_spp, total_spp)`` is called after every batch (``done_spp`` is
    fractional part-way through a pass of a tiled render). A KeyboardInterrupt between
    or during batches stops the render and returns what the completed batches
    accumulated (``interrupted=True``; ``spp`` = the samples every pixel has).
    """
    if not isinstance(scene, Scene):
        raise TypeError(f"render: scene must be a torchpt Scene (torchpt.load_scene(...) or SceneBuilder.build()), "
                        f"got {type(scene).__name__}")
    if isinstance(settings, Mapping):
        from torchpt.config import apply_mapping

        mapped = RenderSettings()
        apply_mapping(mapped, dict(settings), "settings.")
        settings = mapped
    elif settings is not None and not isinstance(settings, RenderSettings):
        raise TypeError(f"render: settings must be a RenderSettings or a mapping of its fields, "
                        f"got {type(settings).__name__}")
    settings = dataclasses.replace(settings or RenderSettings())
    for name, value in (("spp", spp), ("seed", seed)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, int)):
            raise TypeError(f"render: {name} must be an int, got {value!r}")
    if spp is not None:
        settings.spp = spp
    if seed is not None:
        settings.seed = seed
    settings.validate()
    _check_limits(scene, settings)
    dev = scene.device if device is None and scene.device.type == "cuda" else resolve_device(device)
    dtype = settings.tracing_dtype(scene.materials.base_color.dtype)
    check_film_fits(scene.camera.width, scene.camera.height, dev, dtype)
    check_scene_values(scene)
    check_scene_extent(scene, dtype)
    if scene.device != dev or scene.materials.base_color.dtype != dtype:
        scene = scene.to(dev, dtype)
    total = int(settings.spp or scene.spp)
    scene, shift = scene.recentered()  # far-away scenes are traced near the origin
    cam = scene.camera
    W, H = cam.width, cam.height
    params = list(differentiable_tensors(scene).values()) if torch.is_grad_enabled() else []
    replay = bool(params) and settings.gradients == "replay"
    bytes_per_path = settings.tracer.bytes_per_path + (GRAPH_BYTES_PER_PATH if replay else 0)
    if replay:
        settings = replay_batches(W, H, total, settings, dev)
    t_setup = time.perf_counter()
    batch_spp = choose_batch_spp(W, H, total, settings, dev, bytes_per_path)
    kernels = kernel_key(scene, settings, dev)
    batches = list(plan_batches(W, H, total, settings, dev, bytes_per_path, warm=kernels_warm(kernels)))
    tiled = any(p0 != 0 or p1 != W * H for _, _, p0, p1 in batches)
    fixed = fixed_shapes_pay(dev, settings.tracer, tiled=tiled, replayed=replay, repeats=len(batches) - 1,
                             autograd=bool(params) and not replay, profile_stages=profile_stages)
    settings.tracer = dataclasses.replace(settings.tracer, fixed_shapes=fixed)
    # Built with grad mode as the replay's own tracer will be, so that both decide alike
    # (the first-hit cache, say); the batches of the forward then record no graph.
    tracer = PathTracer(scene, settings, profile_stages=profile_stages)
    film = Film(W, H, dev, dtype)
    shard = current_shard()
    t0 = time.perf_counter()
    setup_seconds = t0 - t_setup
    warm = WarmupClock(dev)
    job = RenderJob(scene=scene, tracer=tracer, film=film, run=lambda: None,
                    make_tracer=lambda s, accel: PathTracer(s, settings, intersector=accel),
                    reduce=all_reduce_sum if shard.world_size > 1 else None)

    # With graphs the last batch is padded to the size of the ones before it (rows that
    # carry no weight), so that the render's batches come in two sizes, two graphs at most.
    pad_spp = max((n for _, n, _, _ in batches[1:]), default=0)
    graphs = graphed_trace(tracer, tiled=tiled, replayed=replay, repeats=len(batches) - 1)
    trace = tracer.trace if graphs is None else graphs.trace
    pad_spp = pad_spp if graphs is not None else 0

    def run() -> None:
        for batch_index, (s0, n, p0, p1) in enumerate(batches):
            if shard.owns(batch_index):  # batch boundaries do not depend on the number of ranks
                rows = n * (p1 - p0)
                m = pad_spp if batch_index > 0 and n < pad_spp else n
                pixel, sample = batch_rays(s0, m, p0, p1, dev)
                live = None if m == n else torch.arange(pixel.shape[0], device=dev) < rows
                batch = trace(pixel, sample, holds_sample0=(s0 == 0), pixels=(p0, p1), live=live)
                if m != n:
                    batch = dataclasses.replace(batch, radiance=batch.radiance[:rows], pixel=batch.pixel[:rows])
                with tracer.timer("accumulate"):
                    film.add(batch, n)
                job.done.append((s0, n, p0, p1))
                warm.batch_done(n * (p1 - p0))
                if progress is not None:
                    # In samples of the whole image: where this batch ends, and its size
                    # (the other ranks are taking batches like it meanwhile).
                    end, size = (s0 + n, n) if p0 == 0 and p1 == W * H else (s0 + p1 / (W * H), (p1 - p0) / (W * H))
                    progress(min(total, end + size * (shard.world_size - 1)), total)
        if shard.world_size > 1:
            film.reduce_across_ranks()

    interrupted = False
    try:
        if replay:
            job.run = run
            color = replayed_color(job, params)
        else:
            run()
    except KeyboardInterrupt:
        if shard.world_size > 1:
            raise
        interrupted = True
        if replay:  # the batches done so far, still replayable
            job.run = lambda: None
            color = replayed_color(job, params)
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
    elapsed = time.perf_counter() - t0
    if not interrupted:
        _rendered_kernels.add(kernels)
    stage_seconds = {**tracer.timer.seconds, "setup": setup_seconds, **warm.split(elapsed)}
    nonfinite = int(film.nonfinite)
    if nonfinite:
        warnings.warn(f"{nonfinite} path(s) gave non-finite radiance and were dropped from the image "
                      "(their pixels are darker); the scene's numbers passed the checks, so this is a "
                      "numerical failure worth reporting", NonFiniteRadianceWarning, stacklevel=2)
    aovs = film.aovs()
    if bool(shift.abs().max() > 0):
        hit = aovs["depth"] > 0
        aovs["position"] = torch.where(hit, aovs["position"] + shift.to(aovs["position"]), aovs["position"])
    if not replay:
        color = film.color()
    return RenderResult(color=color, variance=film.variance(), aovs=aovs, spp=film.samples,
                        seed=settings.seed, scene_name=scene.name, time_seconds=elapsed, interrupted=interrupted,
                        nonfinite_paths=nonfinite, stage_seconds=stage_seconds,
                        settings={**dataclasses.asdict(settings), "dtype": str(dtype).removeprefix("torch."), "spp": total, "batch_spp": batch_spp,
                                  "max_depth": tracer.max_depth, "device": str(dev),
                                  "gradients": settings.gradients if params else "none",
                                  "cuda_graphs": ({"captures": 0, "replays": 0} if graphs is None else
                                                  {"captures": graphs.captures, "replays": graphs.replays,
                                                   **({"failed": graphs.failed} if graphs.failed else {})}),
                                  "fixed_shapes": tracer.fixed_shapes})


AOV_NAMES = ("albedo", "normal", "position", "depth", "material")


def render_variance(result: RenderResult) -> torch.Tensor:
    """(H, W, 1) float32 on the render's device: the variance of each pixel's mean,
    averaged over R, G and B (the denoiser's variance guide)."""
    return result.variance.detach().float().mean(-1, keepdim=True)


def denoise_inputs(result: RenderResult) -> dict[str, torch.Tensor]:
    """What ``render --denoise`` hands the denoiser from a render, each (H, W, C) on the
    render's device: color, normal, position, albedo (C = 3) and variance (C = 1, see
    :func:`render_variance`). The training job takes the same, so that the φ's it
    learns fit these inputs."""
    aov, color = result.aovs, result.color.detach()
    return {"color": color, "normal": aov["normal"], "position": aov["position"], "albedo": aov["albedo"],
            "variance": render_variance(result)}


def check_output_name(name: str) -> str:
    """``name`` if it can be the base name of the output files (``<name>.exr`` ...).

    Raises:
        ConfigError: for an empty name or one with a folder part (the folder is ``out``'s).
    """
    text = str(name)
    if not text or text in (".", "..") or "/" in text or "\\" in text or "\0" in text:
        raise ConfigError(f"output name {text!r} must be a plain file base name, without a folder "
                          "(the folder is --out / output.out)")
    return text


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
    """Write ``<name>.exr`` (linear float32 with metadata), ``<name>.png`` (sRGB), and
    with ``aovs`` ``<name>.variance.exr`` (:func:`render_variance`) and the AOVs
    ``<name>.<aov>.exr/.png``. Every file is written atomically. Returns the paths."""
    from torchpt.io.images import prepare_output_folder, write_image
    from torchpt.tonemap import check_tonemap, tonemap as tonemap_fn

    check_tonemap(tonemap, exposure)  # before any file is written, so none is left half-done
    out = prepare_output_folder(out_dir, "output folder")
    # A scene's own name (a .txt FILE line, say) may hold a folder part; only its last part names files.
    name = check_output_name(name if name is not None else (Path(str(result.scene_name)).name or "render"))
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
        # What --denoise guides with, so that `torchpt denoise --variance` can be given it.
        path = out / f"{name}.variance.exr"
        write_image(path, render_variance(result).cpu().numpy(), metadata=meta)
        written.append(path)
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

    return DenoiseSettings.from_mapping(settings)


def denoise_result(result: RenderResult, out_dir: str | Path, name: str, settings: dict[str, Any] | None = None, *,
                   tonemap: str = "clamp", exposure: float = 0.0) -> list[Path]:
    """Denoise a render with its own first-hit G-buffer; writes ``<name>.denoised.exr/png``.

    ``settings`` maps onto :class:`torchpt.denoise.DenoiseSettings` (strict keys).
    The per-pixel variance goes along, for the variance-guided option.
    """
    from torchpt.denoise import denoise_image
    from torchpt.io.images import prepare_output_folder, write_image
    from torchpt.tonemap import check_tonemap, tonemap as tonemap_fn

    check_tonemap(tonemap, exposure)
    ds = denoise_settings(settings)
    prepare_output_folder(out_dir, "output folder")
    name = check_output_name(name)
    t0 = time.perf_counter()
    denoised = denoise_image(**denoise_inputs(result), settings=ds)
    seconds = time.perf_counter() - t0
    img = denoised.detach().float().cpu()
    out = Path(out_dir)
    meta = {"torchpt:spp": int(result.spp), "torchpt:seed": int(result.seed), "torchpt:scene": str(result.scene_name),
            "torchpt:denoise_seconds": float(seconds),
            **{k: v for k, v in ds.metadata().items() if v != "none"}}
    paths = [out / f"{name}.denoised.exr", out / f"{name}.denoised.png"]
    write_image(paths[0], img.numpy(), metadata=meta)
    write_image(paths[1], tonemap_fn(img, mode=tonemap, exposure=exposure).numpy())
    return paths
