"""Numerical stability, measured.

* :func:`scale_invariance`: the scene scaled by 1e-3, 1, 1e3, 1e4 and translated far
  from the origin (1e4 on every axis). Radiance does not depend on scale, so the image
  must be unchanged within noise: global mean ratio, per-16×16-block z-scores against
  the scale-1 image (acne darkens blocks, leaks brighten them), NaN/Inf count.
* :func:`precision`: float32 vs float64 tracing of the same paths (same seed): max and
  mean absolute difference.
* :func:`nonfinite_scenes`: grazing-angle and degenerate-geometry scenes; the number of
  NaN/Inf samples must be 0.
* :func:`denoise_precision`: the denoiser in fp16 / bf16 against fp32 (PSNR).

Scenes are transformed after loading, in float64, then stored in the tracer's dtype
(so at 1e4 from the origin the float32 geometry itself is quantised to ~1e-3; that
is part of what is measured).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from torchpt.bench.error import denoise_image, get_atrous, prepare_scene, timed_render
from torchpt.config import RenderSettings
from torchpt.geometry.transforms import affine_inverse
from torchpt.io.atomic import write_text_atomic
from torchpt.camera import Camera
from torchpt.scene import Scene
from torchpt.scene_builder import SceneBuilder


# ---------------------------------------------------------------------------- transforms
def transform_scene(scene: Scene, scale: float = 1.0, translate: float | tuple[float, float, float] = 0.0) -> Scene:
    """The scene mapped by x -> scale * x + translate (geometry and camera; radiance unchanged)."""
    t = torch.as_tensor(translate if isinstance(translate, (tuple, list)) else (translate,) * 3, dtype=torch.float64)
    s = float(scale)

    def pts(x: torch.Tensor) -> torch.Tensor:
        return (x.double() * s + t).to(x.dtype)

    tris = scene.triangles
    if tris is not None:
        tris = dataclasses.replace(tris, vertices=pts(tris.vertices))
    objs = scene.objects
    if objs is not None:
        objs = dataclasses.replace(objs, bbox_min=pts(objs.bbox_min), bbox_max=pts(objs.bbox_max))
    sph = scene.spheres
    if sph is not None:
        tw = sph.to_world.double().clone()
        tw[:, :, :3] *= s
        tw[:, :, 3] = tw[:, :, 3] * s + t
        to_obj = affine_inverse(tw)
        sph = dataclasses.replace(sph, to_world=tw.to(sph.to_world.dtype), to_object=to_obj.to(sph.to_world.dtype))
    inst = scene.instances
    if inst is not None:  # the instances' maps, as the spheres'
        itw = inst.to_world.double().clone()
        itw[:, :, :3] *= s
        itw[:, :, 3] = itw[:, :, 3] * s + t
        inst = inst.moved(itw)
    c = scene.camera
    tt = t.tolist()
    cam = dataclasses.replace(c, eye=tuple(e * s + o for e, o in zip(c.eye, tt)),
                              lookat=tuple(e * s + o for e, o in zip(c.lookat, tt)),
                              aperture=c.aperture * s,
                              focal_distance=None if c.focal_distance is None else c.focal_distance * s)
    return dataclasses.replace(scene, triangles=tris, objects=objs, spheres=sph, camera=cam, instances=inst,
                               name=f"{scene.name}@s{s:g}+t{tt[0]:g}")


def block_z(a, b, var_a, var_b, block: int = 16) -> dict[str, float]:
    """z-scores of block means of two images with per-pixel variances of the mean."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    va, vb = np.asarray(var_a, np.float64), np.asarray(var_b, np.float64)
    blk = max(1, min(block, a.shape[0], a.shape[1]))
    h, w = a.shape[0] // blk * blk, a.shape[1] // blk * blk

    def bm(x, div):
        return x[:h, :w].reshape(h // blk, blk, w // blk, blk, -1).sum(axis=(1, 3)) / div

    n = blk * blk
    z = (bm(a, n) - bm(b, n)) / np.sqrt(np.maximum(bm(va, n * n) + bm(vb, n * n), 1e-30))
    return {"block": blk, "blocks": int(z.size), "max_abs_z": float(np.abs(z).max()),
            "mean_z2": float((z ** 2).mean()), "frac_abs_z_gt_3": float((np.abs(z) > 3).mean())}


def _nonfinite(res) -> int:
    return int(res.nonfinite_paths) + int((~torch.isfinite(res.color)).any(-1).sum())


# ---------------------------------------------------------------------------- the checks
def scale_invariance(scene: Scene, spp: int, device: str = "cpu", seed: int = 5,
                     cases: list[tuple[float, float]] | None = None,
                     settings: RenderSettings | None = None, block: int = 16) -> list[dict[str, Any]]:
    """Render the scene at each (scale, translate) case; compare with (1, 0)."""
    cases = cases or [(1e-3, 0.0), (1.0, 0.0), (1e3, 0.0), (1e4, 0.0), (1.0, 1e4)]
    settings = settings or RenderSettings()
    base, _ = timed_render(scene, spp, seed, device, settings)
    b_col, b_var = base.color.double().cpu().numpy(), base.variance.double().cpu().numpy()
    rows = []
    for s, t in cases:
        res, wall = (base, 0.0) if (s, t) == (1.0, 0.0) else timed_render(transform_scene(scene, s, t), spp, seed,
                                                                       device, settings)
        col, var = res.color.double().cpu().numpy(), res.variance.double().cpu().numpy()
        z_mean = (col.mean() - b_col.mean()) / max(math.sqrt((var.sum() + b_var.sum())) / col.size, 1e-30)
        rows.append({"scale": s, "translate": t, "mean": float(col.mean()), "mean_ratio": float(col.mean() / b_col.mean()),
                     "z_mean": float(z_mean),
                     "max_abs_diff": float(np.abs(col - b_col).max()),
                     "nonfinite": _nonfinite(res), **block_z(col, b_col, var, b_var, block)})
    return rows


def precision(scene: Scene, spp: int, device: str = "cpu", seed: int = 3,
              settings: RenderSettings | None = None) -> dict[str, Any]:
    """float32 vs float64 tracing with the same seed (the same random numbers per path)."""
    settings = settings or RenderSettings()
    r32, t32 = timed_render(scene, spp, seed, device, dataclasses.replace(settings, dtype="float32"))
    r64, t64 = timed_render(scene, spp, seed, device, dataclasses.replace(settings, dtype="float64"))
    a, b = r32.color.double().cpu(), r64.color.double().cpu()
    d = (a - b).abs()
    var = r32.variance.double().cpu().sum() + r64.variance.double().cpu().sum()
    z_mean = float((a.mean() - b.mean()) / (var.sqrt() / a.numel()).clamp_min(1e-30))
    return {"z_mean": z_mean, "max_abs_diff": float(d.max()), "mean_abs_diff": float(d.mean()), "mean_f64": float(b.mean()),
            "mean_f32": float(a.mean()), "p99_abs_diff": float(d.flatten().quantile(0.99)),
            "rel_mean_abs_diff": float(d.mean() / b.mean()),
            "frac_pixels_diff_gt_1e-3": float((d.amax(-1) > 1e-3).double().mean()),
            "seconds_f32": t32, "seconds_f64": t64, "nonfinite": _nonfinite(r32) + _nonfinite(r64)}


def grazing_scene(resolution: int = 32) -> Scene:
    """A huge diffuse floor seen at ~1e-4 rad, a mirror and a glass sphere resting on it
    (silhouette and total-internal-reflection rays), lit by a sphere light."""
    b = SceneBuilder("grazing")
    light = b.add_material("emitter", emission=(8.0, 8.0, 8.0))
    white = b.add_material("diffuse", color=(0.8, 0.8, 0.8))
    mirror = b.add_material("mirror", color=(0.95, 0.95, 0.95))
    glass = b.add_material("dielectric", ior=1.5)
    floor = torch.diag(torch.tensor([1e4, 1e-3, 1e4, 1.0], dtype=torch.float64))
    b.add_cube(floor, white, name="floor")
    for x, m in ((-1.0, mirror), (1.0, glass)):
        tw = torch.eye(4, dtype=torch.float64)
        tw[:3, :3] *= 2.0
        tw[:3, 3] = torch.tensor([x, 1.0 + 5e-4, -6.0], dtype=torch.float64)  # touching the floor
        b.add_sphere(tw, m)
    tl = torch.eye(4, dtype=torch.float64)
    tl[:3, 3] = torch.tensor([0.0, 6.0, -6.0], dtype=torch.float64)
    b.add_sphere(tl, light)
    b.camera = Camera(eye=(0.0, 5e-4 + 1e-3, 8.0), lookat=(0.0, 5e-4, -100.0), up=(0.0, 1.0, 0.0), fov_y=30.0,
                      width=resolution, height=resolution)
    b.max_depth = 8
    return b.build()


def degenerate_scene(resolution: int = 32) -> Scene:
    """The Cornell box plus zero-area, collinear, needle and duplicate triangles (one of
    them an emitter), a pancake ellipsoid (scale 1e-6) and coplanar overlapping faces."""
    scene = prepare_scene("cornell", (resolution, resolution))
    tris = scene.triangles
    mat = scene.materials
    light_id = int((mat.kind == 0).nonzero()[0])
    white_id = int(((mat.kind == 1).nonzero()[0]))
    bad = torch.tensor([
        [[0, 2, 0], [0, 2, 0], [0, 2, 0]],                  # a point
        [[-2, 3, -1], [0, 3, -1], [2, 3, -1]],              # collinear
        [[-2, 4, 0], [2, 4, 0], [2, 4 + 1e-7, 0]],          # needle
        [[0, 9.84, 0], [1, 9.84, 0], [1, 9.84, 0]],         # duplicate vertex (emitter)
        [[-3, 0.005, -3], [3, 0.005, -3], [3, 0.005, 3]],  # coplanar with the floor's top face
    ], dtype=tris.vertices.dtype)
    bad_mat = torch.tensor([white_id, white_id, white_id, light_id, white_id])
    k = len(scene.objects)
    tris = dataclasses.replace(tris, vertices=torch.cat([tris.vertices, bad]),
                               normals=None if tris.normals is None else torch.cat([tris.normals, torch.zeros_like(bad)]),
                               uvs=None if tris.uvs is None else torch.cat([tris.uvs, torch.zeros(5, 3, 2, dtype=tris.uvs.dtype)]),
                               material=torch.cat([tris.material, bad_mat]),
                               object=torch.cat([tris.object, torch.full((5,), k, dtype=torch.int64)]))
    o = scene.objects
    objs = dataclasses.replace(o, start=torch.cat([o.start, torch.tensor([len(tris) - 5])]),
                               count=torch.cat([o.count, torch.tensor([5])]),
                               bbox_min=torch.cat([o.bbox_min, bad.reshape(-1, 3).amin(0, keepdim=True)]),
                               bbox_max=torch.cat([o.bbox_max, bad.reshape(-1, 3).amax(0, keepdim=True)]),
                               names=list(o.names) + ["degenerate"])
    sph = scene.spheres
    pancake = torch.tensor([[2.0, 0.0, 0.0, 2.0], [0.0, 1e-6, 0.0, 1.0], [0.0, 0.0, 2.0, 1.0]],
                           dtype=sph.to_world.dtype)
    sph = dataclasses.replace(sph, to_world=torch.cat([sph.to_world, pancake[None]]),
                              to_object=torch.cat([sph.to_object, affine_inverse(pancake.double())[None].to(sph.to_world.dtype)]),
                              material=torch.cat([sph.material, torch.tensor([white_id])]))
    return dataclasses.replace(scene, name="degenerate", triangles=tris, objects=objs, spheres=sph)


def nonfinite_scenes(resolution: int, spp: int, device: str = "cpu", max_depth: int | None = None) -> list[dict[str, Any]]:
    rows = []
    for scene in (grazing_scene(resolution), degenerate_scene(resolution)):
        for integ in ("nee", "naive"):
            res, wall = timed_render(scene, spp, 11, device, RenderSettings(integrator=integ, max_depth=max_depth))
            rows.append({"scene": scene.name, "integrator": integ, "samples": spp * resolution * resolution,
                         "nonfinite_paths": int(res.nonfinite_paths),
                         "nonfinite_pixels": int((~torch.isfinite(res.color)).any(-1).sum()),
                         "mean": float(res.color.double().mean()), "seconds": wall})
    return rows


def _psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    from torchpt.tonemap import tonemap

    mse = float(((tonemap(a.float().cpu()) - tonemap(b.float().cpu())) ** 2).mean())
    return math.inf if mse == 0 else 10 * math.log10(1.0 / mse)


def denoise_precision(scene: Scene, spp: int, device: str = "cpu", params: dict[str, Any] | None = None) -> dict[str, Any]:
    """PSNR (tone-mapped sRGB) of the fp16 and bf16 denoiser outputs against fp32."""
    if get_atrous() is None:
        return {"skipped": "torchpt.denoise.atrous is not available"}
    res, _ = timed_render(scene, spp, 21, device, RenderSettings())
    ref, t32 = denoise_image(res, params or {}, torch.float32)
    out: dict[str, Any] = {"seconds_fp32": t32}
    for name, dt in (("fp16", torch.float16), ("bf16", torch.bfloat16)):
        try:
            img, t = denoise_image(res, params or {}, dt)
            out[f"psnr_{name}"] = _psnr(img, ref)
            out[f"nonfinite_{name}"] = int((~torch.isfinite(img)).sum())
            out[f"seconds_{name}"] = t
        except Exception as e:  # noqa: BLE001 - e.g. a half op missing on this device
            out[f"psnr_{name}"] = None
            out[f"error_{name}"] = f"{type(e).__name__}: {e}"[:200]
    return out


# ---------------------------------------------------------------------------- report
def stress_markdown(r: dict[str, Any]) -> str:
    lines = [f"Scene `{r['scene']}` at {r['resolution']}×{r['resolution']}, {r['spp']} spp, device {r['device']}.", "",
             "| scale | translate | mean | mean ratio | z of the mean | max abs z (16×16 blocks) | mean z² | NaN/Inf |",
             "|---|---|---|---|---|---|---|---|"]
    for row in r["scale"]:
        lines.append(f"| {row['scale']:g} | {row['translate']:g} | {row['mean']:.5f} | {row['mean_ratio']:.4f} | "
                     f"{row['z_mean']:+.2f} | {row['max_abs_z']:.2f} | {row['mean_z2']:.3f} | {row['nonfinite']} |")
    p = r["precision"]
    lines += ["", f"float32 vs float64, same paths: max |Δ| = {p['max_abs_diff']:.3e}, mean |Δ| = "
              f"{p['mean_abs_diff']:.3e} ({100 * p['rel_mean_abs_diff']:.4f}% of the mean), 99th percentile "
              f"{p['p99_abs_diff']:.3e}; image means f32 {p['mean_f32']:.5f} / f64 {p['mean_f64']:.5f} "
              f"(z {p['z_mean']:+.2f}, independent-noise bound); pixels with "
              f"|Δ| > 1e-3: {100 * p['frac_pixels_diff_gt_1e-3']:.2f}%.", "",
              "| scene | integrator | samples | NaN/Inf paths | NaN/Inf pixels |", "|---|---|---|---|---|"]
    for row in r["nonfinite"]:
        lines.append(f"| {row['scene']} | {row['integrator']} | {row['samples']} | {row['nonfinite_paths']} | "
                     f"{row['nonfinite_pixels']} |")
    d = r["denoise"]
    if "skipped" in d:
        lines += ["", f"Denoiser precision: skipped ({d['skipped']})."]
    else:
        fmt = lambda k: "n/a (" + d.get(f"error_{k}", "") + ")" if d.get(f"psnr_{k}") is None else f"{d[f'psnr_{k}']:.2f} dB"  # noqa: E731
        lines += ["", f"Denoiser vs fp32 (PSNR, tone-mapped): fp16 {fmt('fp16')}, bf16 {fmt('bf16')}."]
    return "\n".join(lines) + "\n"


def run_stress(scene: str = "cornell-spheres", resolution: int = 32, spp: int = 16, max_depth: int | None = None,
               device: str = "cpu", out_dir: Path | None = None, denoise: dict[str, Any] | None = None,
               log: Callable[[str], None] = print) -> dict[str, Any]:
    from torchpt.api import resolve_device

    dev = str(resolve_device(device))
    sc = prepare_scene(scene, (resolution, resolution))
    settings = RenderSettings(max_depth=max_depth)
    log("stress: scale/translate")
    r: dict[str, Any] = {"scene": sc.name, "resolution": resolution, "spp": spp, "device": dev}
    r["scale"] = scale_invariance(sc, spp, dev, settings=settings)
    log("stress: float32 vs float64")
    r["precision"] = precision(sc, spp, dev, settings=settings)
    log("stress: grazing / degenerate")
    r["nonfinite"] = nonfinite_scenes(resolution, spp, dev, max_depth)
    log("stress: denoiser precision")
    r["denoise"] = denoise_precision(sc, spp, dev, denoise)
    r["markdown"] = stress_markdown(r)
    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        write_text_atomic(out_dir / "stress.json", json.dumps({k: v for k, v in r.items() if k != "markdown"}, indent=2))
        write_text_atomic(out_dir / "stress.md", r["markdown"])
    return r
