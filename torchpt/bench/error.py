"""Run time against error: an spp ladder per variant, scored against a cached reference.

A benchmark config (``configs/bench/*.yaml``) names scenes, resolution, device, an spp
ladder and the variants; see :class:`BenchConfig`. For every scene a converged
reference is rendered once with torchpt itself and cached under a content hash of
the scene and the reference settings (:func:`reference_image`). Every (scene,
variant, spp) point records render and denoise wall-clock seconds (device
synchronised) and the errors against the reference: relMSE on linear HDR, PSNR and
SSIM (``kornia.metrics``) on tone-mapped sRGB, and FLIP when the optional
``flip-evaluator`` package is importable.

Outputs (:func:`torchpt.bench.readoffs.write_outputs`): ``points.json``, ``points.csv``, one log-log plot
``<scene>.png`` of relMSE against time per scene (matplotlib optional), and
``summary.md`` with the equal-time and equal-error read-offs against the baseline.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import os
import platform
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from torchpt.config import INTEGRATORS, RenderSettings, apply_mapping, coerce_value, parse_resolution
from torchpt.bench.readoffs import readoff_sentence, write_outputs
from torchpt.errors import ConfigError
from torchpt.io.atomic import atomic_path
from torchpt.scene import Scene

CACHE_VERSION = 1
RELMSE_EPS = 1e-2  # relMSE = mean((x - ref)^2 / (ref^2 + eps)), Rousselle et al. 2011


# ---------------------------------------------------------------------------- config
@dataclass
class ReferenceSpec:
    """How the converged reference is rendered: spp, integrator, seed, cache folder."""

    spp: int = 4096
    integrator: str = "nee"
    seed: int = 1_000_003
    cache: str = "bench_out/reference_cache"
    batch_spp: int | None = None


@dataclass
class BenchConfig:
    """One benchmark run, as in ``configs/bench/*.yaml``.

    scenes: builtin names or scene files. resolution: [W, H] (None: the scene's).
    device: 'auto' | 'cpu' | 'cuda'. max_depth: None = the scene's DEPTH. spp: the
    ladder. repeats: timed runs per point (the median is reported; errors come from
    the first), the variants taking turns. variants: name -> RenderSettings fields plus optional ``denoise``
    (a mapping of ``torchpt.denoise.atrous`` keyword arguments, or true) and
    ``max_spp`` (cap the ladder of a slow variant).
    baseline: the variant the read-offs compare against. stress / mitsuba / versus:
    optional sections run by ``torchpt bench`` as well (see ``stress.py``,
    ``compare.py``, ``versus.py``). ladder: False runs the sections alone.
    """

    name: str = "bench"
    scenes: list[str] = field(default_factory=lambda: ["cornell", "cornell-spheres"])
    resolution: tuple[int, int] | None = None
    device: str = "auto"
    max_depth: int | None = None
    spp: list[int] = field(default_factory=lambda: [1, 2, 4, 8, 16])
    repeats: int = 1
    seed: int = 1
    warmup: bool = True
    baseline: str = "naive"
    tonemap: str = "clamp"
    flip: bool = True
    plots: bool = True
    out: str | None = None
    reference: ReferenceSpec = field(default_factory=ReferenceSpec)
    variants: dict[str, dict[str, Any]] = field(default_factory=lambda: {"naive": {"integrator": "naive"},
                                                                          "nee": {"integrator": "nee"}})
    stress: dict[str, Any] | None = None
    mitsuba: dict[str, Any] | None = None
    versus: dict[str, Any] | None = None
    ladder: bool = True

    @property
    def out_dir(self) -> Path:
        return Path(self.out or f"bench_out/{self.name}")


_TOP_KEYS = {f.name for f in dataclasses.fields(BenchConfig)}


def parse_bench_config(data: dict[str, Any], source: str = "config") -> BenchConfig:
    """A :class:`BenchConfig` from a mapping; an unknown key or a bad value is a
    ConfigError naming ``source`` and the key."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping")
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise ConfigError(f"{source}: unknown key(s) {sorted(unknown)}; known: {', '.join(sorted(_TOP_KEYS))}")
    cfg = BenchConfig()
    data = dict(data)
    resolution = data.pop("resolution", None)
    variants = data.pop("variants", None)
    try:
        if isinstance(data.get("reference"), dict) or data.get("reference") is None:
            data["reference"] = data.get("reference") or {}  # apply_mapping fills the ReferenceSpec
        apply_mapping(cfg, data)
        if resolution is not None:
            cfg.resolution = parse_resolution([resolution, resolution] if isinstance(resolution, int)
                                         and not isinstance(resolution, bool) else resolution, "resolution")
        cfg.spp = sorted(cfg.spp)
        if not cfg.spp or min(cfg.spp) < 1:
            raise ConfigError(f"spp: the ladder must be non-empty and >= 1, got {cfg.spp}")
        if not cfg.scenes or not all(cfg.scenes):
            raise ConfigError(f"scenes: expected a non-empty list of scene names or files, got {cfg.scenes}")
        for key, value, low in (("repeats", cfg.repeats, 1), ("max_depth", cfg.max_depth, 1),
                                ("reference.spp", cfg.reference.spp, 1), ("reference.batch_spp", cfg.reference.batch_spp, 1)):
            if value is not None and value < low:
                raise ConfigError(f"{key}: must be >= {low}, got {value}")
        if cfg.reference.integrator not in INTEGRATORS:
            raise ConfigError(f"reference.integrator: expected one of {', '.join(INTEGRATORS)}, "
                              f"got {cfg.reference.integrator!r}")
        for key, seed in (("seed", cfg.seed), ("reference.seed", cfg.reference.seed)):
            try:
                RenderSettings(seed=seed).validate()
            except ConfigError as e:
                raise ConfigError(f"{key}: {e}") from None
        from torchpt.tonemap import check_tonemap

        check_tonemap(cfg.tonemap, 0.0)
        if variants is not None:
            if not isinstance(variants, dict) or not variants:
                raise ConfigError("variants: must be a non-empty mapping name -> settings")
            cfg.variants = {}
            for k, v in variants.items():
                if v is not None and not isinstance(v, dict):
                    raise ConfigError(f"variants.{k}: expected a mapping of render settings, got {v!r}")
                cfg.variants[str(k)] = dict(v or {})
        for k, v in cfg.variants.items():
            variant_settings(v, f"variants.{k}")  # validate now
        for key, fn in (("stress", "torchpt.bench.stress:run_stress"), ("mitsuba", "torchpt.bench.compare:run_compare"),
                        ("versus", "torchpt.bench.versus:run_versus")):
            section = getattr(cfg, key)
            if section is not None:
                setattr(cfg, key, _section(section, key, fn))
    except ConfigError as e:
        raise ConfigError(f"{source}: {e}") from None
    if cfg.baseline not in cfg.variants:
        raise ConfigError(f"{source}: baseline {cfg.baseline!r} is not one of the variants {list(cfg.variants)}")
    return cfg


def _section(section: dict[str, Any], key: str, target: str) -> dict[str, Any]:
    """An optional ``stress:``/``mitsuba:`` section checked against the keyword arguments
    of ``target`` (``module:function``), less the ones the bench passes itself: unknown
    keys are errors, and values are coerced to the parameters' annotated types."""
    import importlib
    import inspect

    module, name = target.split(":")
    params = {k: p for k, p in inspect.signature(getattr(importlib.import_module(module), name)).parameters.items()
              if k not in ("out_dir", "log")}
    bad = set(section) - set(params)
    if bad:
        raise ConfigError(f"{key}: unknown key(s) {sorted(bad)}; known: {', '.join(sorted(params))}")
    out = {}
    for k, v in section.items():
        if k == "resolution" and isinstance(v, int) and "tuple" in str(params[k].annotation):
            v = [v, v]  # `resolution: 64` is 64x64
        out[k] = coerce_value(v, params[k].annotation, f"{key}.{k}")
    return out


def load_bench_config(path: str | Path) -> BenchConfig:
    from torchpt.config import read_yaml_file

    return parse_bench_config(read_yaml_file(path), str(path))


def variant_settings(spec: dict[str, Any], where: str = "variant",
                     max_depth: int | None = None) -> tuple[RenderSettings, dict[str, Any] | None]:
    """RenderSettings and denoiser kwargs (None: off) of a variant mapping."""
    spec = dict(spec)
    cap = spec.pop("max_spp", None)  # caps this variant's ladder (read by run_ladder)
    if cap is not None and (isinstance(cap, bool) or not isinstance(cap, int) or cap < 1):
        raise ConfigError(f"{where}: max_spp must be an integer >= 1, got {cap!r}")
    den = spec.pop("denoise", None)
    if den is True:
        den = {}
    elif den is False:
        den = None
    elif den is not None and not isinstance(den, dict):
        raise ConfigError(f"{where}: denoise must be true, false or a mapping of denoiser settings, got {den!r}")
    if den is not None and get_atrous() is not None:
        import dataclasses

        from torchpt.denoise import DenoiseSettings

        known = {f.name for f in dataclasses.fields(DenoiseSettings)}
        if set(den) - known:
            raise ConfigError(f"{where}: denoise: unknown key(s) {sorted(set(den) - known)}; known: "
                              f"{', '.join(sorted(known))}")
        try:  # the values, as render --denoise checks them
            DenoiseSettings.from_mapping(den)
        except ConfigError as e:
            raise ConfigError(f"{where}: {e}") from None
    settings = RenderSettings(max_depth=max_depth)
    try:
        apply_mapping(settings, spec)
        settings.validate()
    except ConfigError as e:
        raise ConfigError(f"{where}: {e}") from None
    return settings, den


# ---------------------------------------------------------------------------- timing
def synchronize(device: torch.device | str) -> None:
    dev = torch.device(device)
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def prepare_scene(name: str, resolution: tuple[int, int] | None = None) -> Scene:
    from torchpt.io.loaders import load_scene

    scene = load_scene(name)
    if resolution is not None:
        scene.camera.width, scene.camera.height = int(resolution[0]), int(resolution[1])
    return scene


def timed_render(scene: Scene, spp: int, seed: int, device: str | torch.device, settings: RenderSettings):
    """(RenderResult, wall seconds) with the device synchronised before and after."""
    from torchpt.api import render

    synchronize(device)
    t0 = time.perf_counter()
    res = render(scene, spp=spp, seed=seed, device=device, settings=settings)
    synchronize(device)
    return res, time.perf_counter() - t0


def get_atrous() -> Callable[..., torch.Tensor] | None:
    """``torchpt.denoise.atrous``, or None where ``torchpt.denoise`` does not import (the
    error benchmark then skips the denoised variants and says why)."""
    try:
        import torchpt.denoise as den  # noqa: PLC0415
    except Exception:  # noqa: BLE001 - any import problem means "no denoiser"
        return None
    return getattr(den, "atrous", None)


def denoise_image(result, params: dict[str, Any], dtype: torch.dtype | None = None):
    """Denoise a RenderResult as ``torchpt render --denoise`` does: its own colour and
    G-buffer (:func:`torchpt.api.denoise_inputs`) through
    :func:`torchpt.denoise.denoise_image`, with ``params`` the keys of
    :class:`~torchpt.denoise.DenoiseSettings` (so ``denoise: true`` is the filter a
    user gets). ``dtype``: the inputs' dtype (None: float32).

    Returns (H, W, 3) float32 and the synchronised wall seconds, or raises
    RuntimeError when ``torchpt.denoise`` is unavailable.
    """
    if get_atrous() is None:
        raise RuntimeError("torchpt.denoise.atrous is not available")
    from torchpt.api import denoise_inputs
    from torchpt.denoise import DenoiseSettings
    from torchpt.denoise import denoise_image as filter_image

    settings = DenoiseSettings.from_mapping(params)
    inp = denoise_inputs(result)  # what render --denoise filters
    synchronize(inp["color"].device)
    t0 = time.perf_counter()
    out = filter_image(**inp, settings=settings, dtype=dtype)
    synchronize(inp["color"].device)
    return out.float(), time.perf_counter() - t0


# ---------------------------------------------------------------------------- metrics
def relmse(x: torch.Tensor, ref: torch.Tensor, eps: float = RELMSE_EPS) -> float:
    """Mean over pixels and channels of (x - ref)^2 / (ref^2 + eps), on linear HDR."""
    x, ref = x.double().cpu(), ref.double().cpu()
    return float(((x - ref) ** 2 / (ref ** 2 + eps)).mean())


def _srgb_bchw(img: torch.Tensor, mode: str) -> torch.Tensor:
    from torchpt.tonemap import tonemap

    return tonemap(img.detach().float().cpu(), mode=mode).permute(2, 0, 1)[None]


def psnr_ssim(x: torch.Tensor, ref: torch.Tensor, mode: str = "clamp") -> tuple[float, float]:
    """PSNR (dB) and mean SSIM (11x11 window) on tone-mapped sRGB, via kornia.metrics."""
    import kornia.metrics as km

    a, b = _srgb_bchw(x, mode), _srgb_bchw(ref, mode)
    psnr = float(km.psnr(a, b, 1.0))
    win = 11 if min(a.shape[-2:]) >= 11 else (min(a.shape[-2:]) // 2) * 2 - 1
    ssim = float(km.ssim(a, b, max(win, 1), max_val=1.0).mean())
    return psnr, ssim


def flip_error(x: torch.Tensor, ref: torch.Tensor, mode: str = "clamp") -> float | None:
    """Mean LDR-FLIP (NVIDIA ``flip-evaluator``) on tone-mapped sRGB, or None if not installed."""
    try:
        import flip_evaluator as flip  # noqa: PLC0415
    except Exception:  # noqa: BLE001
        return None
    a = _srgb_bchw(x, mode)[0].permute(1, 2, 0).numpy().astype(np.float32)
    b = _srgb_bchw(ref, mode)[0].permute(1, 2, 0).numpy().astype(np.float32)
    try:
        _, mean, _ = flip.evaluate(b, a, "LDR")
    except Exception:  # noqa: BLE001 - an API change must not break the benchmark
        return None
    return float(mean)


def metrics(x: torch.Tensor, ref: torch.Tensor, mode: str = "clamp", use_flip: bool = True) -> dict[str, Any]:
    psnr, ssim = psnr_ssim(x, ref, mode)
    return {"relmse": relmse(x, ref), "psnr": psnr, "ssim": ssim,
            "flip": flip_error(x, ref, mode) if use_flip else None}


# ---------------------------------------------------------------------------- reference cache
def _hash_tensor(h: "hashlib._Hash", t: Any) -> None:
    if t is None:
        h.update(b"none")
        return
    if isinstance(t, torch.Tensor):
        a = t.detach().cpu().contiguous()
        h.update(f"{tuple(a.shape)}:{a.dtype}".encode())
        h.update(a.numpy().tobytes())
    else:
        h.update(repr(t).encode())


def scene_hash(scene: Scene) -> str:
    """sha256 over everything that changes the image: geometry, materials, camera, depth."""
    h = hashlib.sha256()
    # Instances only where present, so the hashes of scenes without them stay as they were.
    for part in (scene.triangles, scene.spheres, scene.materials) + ((scene.instances,) if scene.instances is not None else ()):
        if part is None:
            h.update(b"none")
            continue
        for f in dataclasses.fields(part):
            if f.name in ("names", "object", "to_object"):
                continue
            h.update(f.name.encode())
            _hash_tensor(h, getattr(part, f.name))
    h.update(repr(dataclasses.asdict(scene.camera)).encode())
    h.update(f"depth={scene.max_depth}".encode())
    _hash_tensor(h, scene.background)
    return h.hexdigest()


def reference_key(scene: Scene, ref: ReferenceSpec, max_depth: int | None) -> str:
    h = hashlib.sha256()
    h.update(scene_hash(scene).encode())
    h.update(json.dumps({"v": CACHE_VERSION, "spp": ref.spp, "integrator": ref.integrator, "seed": ref.seed,
                         "max_depth": max_depth}, sort_keys=True).encode())
    return h.hexdigest()


def reference_image(scene: Scene, ref: ReferenceSpec, device: str | torch.device, max_depth: int | None = None,
                    log: Callable[[str], None] = print) -> tuple[torch.Tensor, dict[str, Any]]:
    """The converged reference (H, W, 3) float32 on the CPU and its metadata.

    Cached as ``<cache>/<scene>-<key16>.npz`` keyed by :func:`reference_key`; the
    metadata says whether it was a cache hit. An interrupted render raises
    KeyboardInterrupt and caches nothing.
    """
    key = reference_key(scene, ref, max_depth)
    cache = Path(ref.cache)
    path = cache / f"{scene.name}-{key[:16]}.npz"
    if path.is_file():
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            meta["cache_hit"] = True
            return torch.from_numpy(z["color"]).float(), meta
    log(f"  reference {scene.name}: rendering {ref.spp} spp ({ref.integrator}) -> {path}")
    settings = RenderSettings(integrator=ref.integrator, max_depth=max_depth, batch_spp=ref.batch_spp)
    res, wall = timed_render(scene, ref.spp, ref.seed, device, settings)
    if res.interrupted:  # a part of the samples must not be cached as the converged image
        raise KeyboardInterrupt
    color = res.color.detach().float().cpu()
    meta = {"key": key, "scene": scene.name, "spp": ref.spp, "integrator": ref.integrator, "seed": ref.seed,
            "seconds": wall, "device": str(device), "nonfinite_paths": res.nonfinite_paths,
            "mean_rel_stderr": float((res.variance.double().cpu().clamp_min(0).sqrt() /
                                      (res.color.double().cpu().abs() + 1e-2)).mean()),
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
    cache.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        np.savez_compressed(tmp, color=color.numpy(), variance=res.variance.detach().float().cpu().numpy(),
                            meta=np.array(json.dumps(meta)))
    meta["cache_hit"] = False
    return color, meta


# ---------------------------------------------------------------------------- the ladder
def machine_info(device: str | torch.device) -> dict[str, Any]:
    dev = torch.device(device)
    info = {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "platform": platform.platform(), "python": platform.python_version(), "torch": torch.__version__,
            "cpu": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
            "torch_threads": torch.get_num_threads(), "device": str(dev)}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                info["cpu"] = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    if dev.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(dev)
    return info


def run_ladder(cfg: BenchConfig, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Render every (scene, variant, spp) point; returns ``{"points", "references", "skipped", "machine"}``."""
    from torchpt.api import resolve_device

    device = resolve_device(cfg.device)
    points: list[dict[str, Any]] = []
    skipped: dict[str, str] = {}
    refs: dict[str, Any] = {}
    has_denoiser = get_atrous() is not None
    for scene_name in cfg.scenes:
        scene = prepare_scene(scene_name, cfg.resolution)
        depth = cfg.max_depth if cfg.max_depth is not None else scene.max_depth
        ref, ref_meta = reference_image(scene, cfg.reference, device, depth, log)
        refs[scene.name] = ref_meta
        log(f"scene {scene.name}: {scene.camera.width}x{scene.camera.height}, depth {depth}, reference "
            f"{'cached' if ref_meta['cache_hit'] else 'rendered'} ({ref_meta['spp']} spp)")
        variants = []
        for vname, spec in cfg.variants.items():
            settings, den = variant_settings(spec, f"variants.{vname}", depth)
            if den is not None and not has_denoiser:
                skipped[vname] = "torchpt.denoise.atrous is not available"
                continue
            if cfg.warmup:  # first-call costs (allocator, BVH build paths, kernel caches) off the clock
                # and at two sample counts: with compile: true, a value first seen as a
                # constant is recompiled as dynamic when it changes, seconds that would
                # land on the first timed point (see time_spikes)
                timed_render(scene, 2, cfg.seed + 7919, device, settings)
                warm, _ = timed_render(scene, 1, cfg.seed + 7919, device, settings)
                if den is not None:  # the denoiser's kernels too (their compile spoiled the 1-spp point)
                    try:
                        denoise_image(warm, den)
                    except (TypeError, RuntimeError):
                        pass  # the timed calls report it
            variants.append((vname, spec, settings, den))
        for spp in cfg.spp:
            runs = {v[0]: ([], [], None) for v in variants
                    if v[1].get("max_spp") is None or spp <= int(v[1]["max_spp"])}
            # The variants take turns at each repeat, so a slow spell of the machine (a
            # shared GPU host swings a long render's time by ~10 %) weighs on all of them.
            for _rep in range(max(1, int(cfg.repeats))):
                for vname, _spec, settings, den in variants:
                    if vname not in runs or vname in skipped:
                        continue
                    res, wall = timed_render(scene, spp, cfg.seed, device, settings)
                    img, dt = res.color, 0.0
                    if den is not None:
                        try:
                            img, dt = denoise_image(res, den)
                        except (TypeError, RuntimeError) as e:
                            skipped[vname] = f"denoiser failed: {e}"
                            continue
                    times, dtimes, first = runs[vname]
                    times.append(res.time_seconds)
                    dtimes.append(dt)
                    if first is None:
                        runs[vname] = (times, dtimes, (res, img, wall))
            for vname, (times, dtimes, first) in runs.items():
                if first is None or vname in skipped:
                    continue
                res, img, wall = first
                render_s, denoise_s = statistics.median(times), statistics.median(dtimes)
                m = metrics(img.detach().cpu(), ref, cfg.tonemap, cfg.flip)
                n_paths = spp * scene.camera.width * scene.camera.height
                p = {"scene": scene.name, "variant": vname, "spp": spp, "render_s": render_s,
                     "denoise_s": denoise_s, "time_s": render_s + denoise_s, "wall_s": wall,
                     "samples_per_s": n_paths / max(render_s, 1e-12), **m,
                     "nonfinite_paths": int(res.nonfinite_paths), "device": str(device),
                     "denoise": json.dumps(den) if den is not None else ""}
                points.append(p)
                log(f"  {vname:>16s} spp {spp:5d}: {p['time_s'] * 1e3:9.1f} ms  relMSE {m['relmse']:.3e}  "
                    f"PSNR {m['psnr']:.2f}  SSIM {m['ssim']:.4f}")
    return {"config": cfg.name, "points": points, "references": refs, "skipped": skipped,
            "machine": machine_info(device)}


def run_bench(cfg: BenchConfig, log: Callable[[str], None] = print) -> dict[str, Any]:
    """The ladder plus outputs; returns the result dict (with ``written`` paths)."""
    result = run_ladder(cfg, log)
    result["written"] = [str(p) for p in write_outputs(result, cfg.out_dir, cfg.baseline, cfg.plots)]
    for r in result["readoffs"]:  # the summary's read-offs, as it gives them
        if r["variant"] != cfg.baseline:
            log(f"{r['scene']}: {readoff_sentence(r)[2:].replace('**', '')}")
    return result
