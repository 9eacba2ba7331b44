"""``torchpt bench denoise-quality``: the denoiser scored on data no one tuned it on.

Data (generated at run time, cached outside the repository, default
``~/.cache/torchpt/denoise-quality``):

* **Another renderer's Cornell boxes.** Each scene file (default: the Cornell box and the
  box with a mirror and a glass sphere of ``../shared/scenes``) is converted with
  :mod:`torchpt.bench.mitsuba_export` and rendered by Mitsuba 3 (``scalar_rgb``, CPU,
  box pixel filter) at 1, 4 and 16 spp, once at ``ref_spp`` as the reference, and once
  with Mitsuba's ``aov`` integrator for its own first-hit albedo, shading normal and
  position (16 samples per pixel, as a G-buffer is).
* **Scaled copies.** The same data with every position multiplied by 0.04 and by 25:
  what the G-buffer of the scene scaled by that factor holds (radiance does not change
  when a whole scene is scaled), so a filter that depends on the scene's units shows it.

Methods: the noisy input, the filter with the raw-φ defaults (``features: raw``), the
defaults (``features: normalized``), both with albedo demodulation as ``torchpt render
--denoise`` runs them, the learned À-Trous (``model: learned``, the shipped weights:
per-pixel φ's and level blend from a small network trained on torchpt's procedural
scenes only), and Intel Open Image Denoise 2 at HIGH quality on the colour alone (``pip
install pyoidn``, part of the ``bench`` extra where a wheel exists; skipped if it does not
import). Score: PSNR of sRGB after clamping to
[0, 1]; time: median wall seconds of 3 calls.

Timing at full size (``timing_size``, default 1920×1080): the first scene's 4-spp data
tiled to that size, each method's median wall seconds of ``timing_repeat`` calls on
``device`` (OIDN on the CPU), as the issue's 1/10-of-OIDN goal is stated.
"""

from __future__ import annotations

import hashlib
import json
import math
import statistics
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

__all__ = ["DEFAULT_SCENES", "mitsuba_data", "score_psnr", "run_denoise_quality", "time_full_size"]

DEFAULT_SCENES = ("../shared/scenes/cornell.txt", "../shared/scenes/cornell_spheres.txt")
SCALES = (1.0, 0.04, 25.0)
_AOV_SPP = 16


def default_cache() -> Path:
    return Path.home() / ".cache" / "torchpt" / "denoise-quality"


def mitsuba_data(scene_file: str, resolution: int, spps: tuple[int, ...], ref_spp: int, cache: Path,
                 log: Callable[[str], None] = print) -> dict[str, np.ndarray]:
    """Mitsuba 3 renders of ``scene_file`` (see the module doc) as float32 H×W×3 arrays:
    ``color<spp>`` per spp, ``reference``, ``albedo``, ``normal``, ``position``. Cached
    by a hash of the file, the settings and Mitsuba's version."""
    import mitsuba as mi

    from torchpt.bench.mitsuba_export import to_mitsuba_dict
    from torchpt.io.loaders import load_scene

    text = Path(scene_file).read_bytes()
    key = hashlib.sha256(text + repr((resolution, spps, ref_spp, _AOV_SPP, mi.__version__)).encode()).hexdigest()[:16]
    path = Path(cache) / f"{Path(scene_file).stem}-{resolution}-{key}.npz"
    if path.exists():
        with np.load(path) as f:
            return {k: f[k] for k in f.files}
    mi.set_variant("scalar_rgb")
    scene = load_scene(scene_file)
    scene.camera.width = scene.camera.height = int(resolution)
    out: dict[str, np.ndarray] = {}

    def render(d: dict[str, Any], spp: int, seed: int) -> np.ndarray:
        t0 = time.perf_counter()
        img = np.array(mi.render(mi.load_dict(d), spp=int(spp), seed=int(seed)), dtype=np.float32)
        log(f"  mitsuba {Path(scene_file).stem}: {spp} spp in {time.perf_counter() - t0:.1f} s")
        return img

    d = to_mitsuba_dict(scene, spp=1)
    for i, spp in enumerate(spps):
        out[f"color{spp}"] = render(d, spp, 100 + i)[..., :3]
    out["reference"] = render(d, ref_spp, 7)[..., :3]
    d["integrator"] = {"type": "aov", "aovs": "a:albedo,n:sh_normal,p:position"}
    aov = render(d, _AOV_SPP, 3)
    out["albedo"], out["normal"], out["position"] = aov[..., 0:3], aov[..., 3:6], aov[..., 6:9]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **out)
    tmp.replace(path)
    return out


def score_psnr(img: np.ndarray, ref: np.ndarray) -> float:
    """PSNR (dB) of sRGB after clamping linear colour to [0, 1]."""
    from torchpt.tonemap import linear_to_srgb

    a = linear_to_srgb(np.clip(np.nan_to_num(np.asarray(img, np.float64)), 0.0, 1.0))
    b = linear_to_srgb(np.clip(np.asarray(ref, np.float64), 0.0, 1.0))
    mse = float(np.mean((np.asarray(a) - np.asarray(b)) ** 2))
    return math.inf if mse == 0 else 10.0 * math.log10(1.0 / mse)


def _oidn() -> Callable[[np.ndarray], np.ndarray] | None:
    try:
        import pyoidn
    except Exception:  # noqa: BLE001 - optional
        return None
    return lambda c: np.asarray(pyoidn.denoise(np.ascontiguousarray(c, np.float32), hdr=True, quality="high"))


def _timed(fn: Callable[[], np.ndarray], repeat: int = 3) -> tuple[np.ndarray, float]:
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return out, statistics.median(times)


def time_full_size(data: dict[str, np.ndarray], size: tuple[int, int], device: str, repeat: int,
                   log: Callable[[str], None] = print) -> list[dict[str, Any]]:
    """Median seconds per call of each method on ``data``'s 4-spp image (or its lowest
    spp) tiled to ``size`` = (W, H)."""
    from torchpt.denoise import DenoiseSettings, denoise_image
    from torchpt.denoise.learned import PRETRAINED

    w, h = size
    spp = 4 if "color4" in data else min(int(k[5:]) for k in data if k.startswith("color") and k[5:].isdigit())

    def tile(a: np.ndarray) -> np.ndarray:
        reps = (-(-h // a.shape[0]), -(-w // a.shape[1]), 1)
        return np.ascontiguousarray(np.tile(a, reps)[:h, :w])

    img = {k: tile(data[k]) for k in ("albedo", "normal", "position")}
    img["color"] = tile(data[f"color{spp}"])
    t = {k: torch.from_numpy(v).to(device) for k, v in img.items()}
    rows = []
    oidn = _oidn()
    if oidn is not None:
        _, dt = _timed(lambda: oidn(img["color"]), repeat)
        rows.append({"method": "OIDN HIGH (colour), CPU", "seconds": dt})
    methods = {"defaults": DenoiseSettings()}
    if PRETRAINED.is_file():
        methods["learned"] = DenoiseSettings(model="learned")
    for name, settings in methods.items():
        denoise_image(t["color"], t["normal"], t["position"], t["albedo"], settings=settings)  # warm-up
        _, dt = _timed(lambda: denoise_image(t["color"], t["normal"], t["position"], t["albedo"],
                                             settings=settings).cpu(), repeat)
        rows.append({"method": f"{name}, {device}", "seconds": dt})
    for r in rows:
        log(f"  {w}x{h}: {r['method']} {r['seconds']:.3f} s")
    return rows


def run_denoise_quality(scenes: list[str], resolution: int, spps: tuple[int, ...], ref_spp: int, cache: Path,
                        device: str = "cpu", out_dir: Path | None = None,
                        log: Callable[[str], None] = print, timing_size: tuple[int, int] | None = (1920, 1080),
                        timing_repeat: int = 3) -> dict[str, Any]:
    """Score raw / the raw-φ defaults / the defaults / OIDN on every scene, scale and spp
    (see the module doc); returns rows, a markdown table and the machine, and writes
    ``denoise_quality.json`` to ``out_dir``."""
    from torchpt.bench.error import machine_info
    from torchpt.denoise import DenoiseSettings, denoise_image
    from torchpt.denoise.learned import PRETRAINED

    methods = {"raw-phi defaults": DenoiseSettings(features="raw"), "defaults": DenoiseSettings()}
    if PRETRAINED.is_file():
        methods["learned"] = DenoiseSettings(model="learned")
    oidn = _oidn()
    if oidn is None:
        log("OIDN skipped: `pip install pyoidn` (Intel Open Image Denoise 2) does not import")
    rows: list[dict[str, Any]] = []
    for scene in scenes:
        data = mitsuba_data(scene, resolution, spps, ref_spp, cache, log)
        ref = data["reference"]
        for spp in spps:
            color = data[f"color{spp}"]
            base = {"scene": Path(scene).stem, "spp": spp}
            rows.append({**base, "scale": None, "method": "noisy", "psnr": score_psnr(color, ref), "seconds": 0.0})
            if oidn is not None:
                img, dt = _timed(lambda: oidn(color))
                rows.append({**base, "scale": None, "method": "OIDN HIGH (colour)", "psnr": score_psnr(img, ref),
                             "seconds": dt})
            for scale in SCALES:
                t = {k: torch.from_numpy(np.ascontiguousarray(data[k])).to(device) for k in ("albedo", "normal")}
                t["position"] = torch.from_numpy(np.ascontiguousarray(data["position"] * scale)).to(device)
                c = torch.from_numpy(np.ascontiguousarray(color)).to(device)
                for name, settings in methods.items():
                    img, dt = _timed(lambda: denoise_image(c, t["normal"], t["position"], t["albedo"],
                                                           settings=settings).cpu().numpy())
                    rows.append({**base, "scale": scale, "method": name, "psnr": score_psnr(img, ref), "seconds": dt})
            log(f"  {Path(scene).stem} {spp} spp: " + ", ".join(
                f"{r['method']}{_scale_tag(r['scale'])} "
                f"{r['psnr']:.2f}" for r in rows if r["scene"] == base["scene"] and r["spp"] == spp))
    timing = []
    if timing_size is not None and scenes:
        timing = time_full_size(mitsuba_data(scenes[0], resolution, spps, ref_spp, cache, log), timing_size, device,
                                timing_repeat, log)
    markdown = quality_markdown(rows, spps)
    if timing:
        markdown += (f"\n\n| method at {timing_size[0]}x{timing_size[1]} | s per image |\n|---|---:|\n"
                     + "\n".join(f"| {r['method']} | {r['seconds']:.3f} |" for r in timing))
    result = {"machine": machine_info(torch.device(device)), "resolution": resolution, "ref_spp": ref_spp,
              "scenes": scenes, "rows": rows, "timing_size": timing_size, "timing": timing, "markdown": markdown}
    if out_dir is not None:
        from torchpt.io.atomic import write_text_atomic

        Path(out_dir).mkdir(parents=True, exist_ok=True)
        write_text_atomic(Path(out_dir) / "denoise_quality.json", json.dumps(result, indent=1, default=str) + "\n")
    return result


def _scale_tag(scale: float | None) -> str:
    return "" if scale is None else f" x{scale:g}"


def quality_markdown(rows: list[dict[str, Any]], spps: tuple[int, ...]) -> str:
    """One line per scene, method and scale; PSNR per spp and the median seconds."""
    keys: list[tuple[str, str, float | None]] = []
    for r in rows:
        k = (r["scene"], r["method"], r["scale"])
        if k not in keys:
            keys.append(k)
    head = "| scene | method | positions × | " + " | ".join(f"{s} spp" for s in spps) + " | s per image |"
    lines = [head, "|---|---|---|" + "---:|" * (len(spps) + 1)]
    for scene, method, scale in keys:
        sel = {r["spp"]: r for r in rows if (r["scene"], r["method"], r["scale"]) == (scene, method, scale)}
        secs = statistics.median(r["seconds"] for r in sel.values())
        lines.append(f"| {scene} | {method} | {'any' if scale is None else f'{scale:g}'} | "
                     + " | ".join(f"{sel[s]['psnr']:.2f}" if s in sel else "–" for s in spps) + f" | {secs:.3f} |")
    return "\n".join(lines)
