"""torchpt against Mitsuba 3 on the same scenes, machine and run: accuracy and speed.

Each renderer renders K independent chunks of spp/K samples (different seeds). The
chunk spread gives an honest noise estimate for both, so the test needs no
assumption about either renderer's variance:

* global mean: relative difference of the two K-chunk means (must be < 1%), with its
  standard error from the chunk spread;
* per 16×16 block and channel: z = (mean_t - mean_m) / sqrt(se_t² + se_m²). Under "same
  expectation" z is roughly Student-t with 2(K-1) dof: mean z² ≈ 1 and about 1% of
  |z| > 3. A bias (a missing bounce, a flipped image, acne) shows up as large |z|;
* speed: samples/s of each, and the time each needs to reach a relMSE target against
  an independent high-spp Mitsuba reference (log-log interpolated along the
  progressive chunk curve).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from torchpt.bench.error import machine_info, prepare_scene, relmse, timed_render
from torchpt.bench.readoffs import time_at_error
from torchpt.config import RenderSettings
from torchpt.io.atomic import write_text_atomic


def block_means(img: np.ndarray, block: int) -> np.ndarray:
    """(..., H, W, C) -> (..., H/block, W/block, C) means (trailing partial blocks dropped)."""
    h, w = img.shape[-3] // block * block, img.shape[-2] // block * block
    x = img[..., :h, :w, :]
    s = x.shape
    x = x.reshape(*s[:-3], h // block, block, w // block, block, s[-1])
    return x.mean(axis=(-4, -2))


def noise_test(chunks_a: np.ndarray, chunks_b: np.ndarray, block: int = 16) -> dict[str, Any]:
    """Block z-scores between two sets of K independent chunk images (K, H, W, C)."""
    ka, kb = chunks_a.shape[0], chunks_b.shape[0]
    ba, bb = block_means(chunks_a, block), block_means(chunks_b, block)
    ma, mb = ba.mean(0), bb.mean(0)
    va, vb = ba.var(0, ddof=1) / ka, bb.var(0, ddof=1) / kb
    z = (ma - mb) / np.sqrt(np.maximum(va + vb, 1e-30))
    ga, gb = chunks_a.mean(axis=(1, 2, 3)), chunks_b.mean(axis=(1, 2, 3))
    mean_a, mean_b = float(ga.mean()), float(gb.mean())
    se = math.sqrt(ga.var(ddof=1) / ka + gb.var(ddof=1) / kb)
    dof = ka + kb - 2
    return {"blocks": int(z.size), "block": block, "dof": dof, "max_abs_z": float(np.abs(z).max()),
            "mean_z2": float((z ** 2).mean()), "frac_abs_z_gt_3": float((np.abs(z) > 3).mean()),
            "expected_mean_z2": dof / (dof - 2) if dof > 2 else math.nan,
            "mean_a": mean_a, "mean_b": mean_b, "global_rel_diff": (mean_a - mean_b) / mean_b,
            "global_rel_se": se / abs(mean_b),
            "channel_rel_diff": ((chunks_a.mean(axis=(0, 1, 2)) - chunks_b.mean(axis=(0, 1, 2))) /
                                 chunks_b.mean(axis=(0, 1, 2))).tolist()}


def _progressive(chunks: np.ndarray, times: list[float], ref: np.ndarray, spp_per_chunk: int):
    curve, acc, t = [], np.zeros_like(chunks[0]), 0.0
    for k in range(chunks.shape[0]):
        acc += chunks[k]
        t += times[k]
        curve.append((t, relmse(torch.from_numpy(acc / (k + 1)), torch.from_numpy(ref)), (k + 1) * spp_per_chunk))
    return curve


def compare_scene(scene_name: str, resolution: tuple[int, int], spp: int, chunks: int = 8, ref_spp: int = 4096,
                  max_depth: int | None = None, integrator: str = "nee", device: str = "cpu", seed: int = 0,
                  block: int = 16, mitsuba_threads: int | None = None, out_dir: Path | None = None,
                  log: Callable[[str], None] = print) -> dict[str, Any]:
    """Render ``scene_name`` in torchpt and Mitsuba (scalar_rgb) and compare; see the module doc."""
    import mitsuba as mi

    from torchpt.bench.mitsuba_export import describe, load_mitsuba_scene, render_mitsuba

    if mitsuba_threads:
        import drjit as dr
        dr.set_thread_count(int(mitsuba_threads))
    scene = prepare_scene(scene_name, resolution)
    depth = int(max_depth if max_depth is not None else scene.max_depth)
    per = max(1, spp // chunks)
    W, H = scene.camera.width, scene.camera.height
    settings = RenderSettings(integrator=integrator, max_depth=depth)
    # -- torchpt chunks
    timed_render(scene, 1, seed + 99991, device, settings)  # warm-up
    t_imgs, t_times = [], []
    for k in range(chunks):
        res, wall = timed_render(scene, per, seed + k, device, settings)
        t_imgs.append(res.color.double().cpu().numpy())
        t_times.append(wall)
    log(f"  torchpt  {scene.name}: {chunks}x{per} spp in {sum(t_times):.1f} s "
        f"(chunks {', '.join(f'{t:.1f}' for t in t_times)})")
    # -- mitsuba chunks (scene construction off the clock, as torchpt's scene load is)
    t0 = time.perf_counter()
    mscene = load_mitsuba_scene(scene, spp=per, max_depth=depth)
    m_load = time.perf_counter() - t0
    render_mitsuba(mscene, 1, seed=10_000_019)  # warm-up
    m_imgs, m_times = [], []
    for k in range(chunks):
        t0 = time.perf_counter()
        m_imgs.append(render_mitsuba(mscene, per, seed=1000 + seed + k))
        m_times.append(time.perf_counter() - t0)
    log(f"  mitsuba  {scene.name}: {chunks}x{per} spp in {sum(m_times):.2f} s")
    t0 = time.perf_counter()
    m_ref = render_mitsuba(mscene, ref_spp, seed=777_777)
    ref_s = time.perf_counter() - t0
    ta, mb = np.stack(t_imgs), np.stack(m_imgs)
    test = noise_test(ta, mb, block)
    curve_t = _progressive(ta, t_times, m_ref, per)
    curve_m = _progressive(mb, m_times, m_ref, per)
    target = max(curve_t[-1][1], curve_m[-1][1])
    tt, ft = time_at_error(curve_t, target)
    tm, fm = time_at_error(curve_m, target)
    n_paths = per * chunks * W * H
    out = {"scene": scene.name, "resolution": [W, H], "spp": per * chunks, "chunks": chunks, "max_depth": depth,
           "integrator": integrator, "device": str(device), "ref_spp": ref_spp, "ref_seconds": ref_s,
           "mitsuba_variant": mi.variant(), "mitsuba_version": mi.__version__, "mitsuba_load_s": m_load,
           "notes": describe(scene, depth)["notes"], **test,
           "torchpt_seconds": sum(t_times), "mitsuba_seconds": sum(m_times),
           "torchpt_samples_per_s": n_paths / sum(t_times), "mitsuba_samples_per_s": n_paths / sum(m_times),
           "relmse_torchpt_vs_mitsuba_ref": curve_t[-1][1], "relmse_mitsuba_vs_mitsuba_ref": curve_m[-1][1],
           "relmse_target": target, "torchpt_time_to_target_s": tt, "torchpt_time_flag": ft,
           "mitsuba_time_to_target_s": tm, "mitsuba_time_flag": fm,
           "torchpt_curve": curve_t, "mitsuba_curve": curve_m}
    if out_dir is not None:
        from torchpt.io.images import write_image
        from torchpt.tonemap import tonemap

        out_dir.mkdir(parents=True, exist_ok=True)
        t_mean, m_mean = ta.mean(0).astype(np.float32), mb.mean(0).astype(np.float32)
        write_image(out_dir / f"{scene.name}.torchpt.exr", t_mean)
        write_image(out_dir / f"{scene.name}.mitsuba.exr", m_mean)
        side = np.concatenate([tonemap(t_mean), tonemap(m_mean),
                               np.clip(0.5 + 2.0 * (t_mean - m_mean), 0, 1)], axis=1)
        write_image(out_dir / f"{scene.name}.side_by_side.png", side.astype(np.float32))
    return out


def comparison_markdown(results: list[dict[str, Any]], machine: dict[str, Any]) -> str:
    lines = [f"Machine: {machine.get('gpu') or machine['cpu']}, {machine['cpu_count']} CPU cores, torch "
             f"{machine['torch']} ({machine['torch_threads']} threads), Mitsuba threads "
             f"{machine.get('mitsuba_threads', '?')}, {machine['date']}.", "",
             "| scene | res | spp (chunks) | depth | torchpt mean | Mitsuba mean | Δ mean (±1σ) | 16×16 blocks | "
             "mean z² (expect) | max abs z | frac abs z>3 |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        lines.append(f"| {r['scene']} | {r['resolution'][0]}×{r['resolution'][1]} | {r['spp']} ({r['chunks']}) | "
                     f"{r['max_depth']} | {r['mean_a']:.5f} | {r['mean_b']:.5f} | "
                     f"{100 * r['global_rel_diff']:+.2f}% (±{100 * r['global_rel_se']:.2f}%) | "
                     f"{r['blocks']} | {r['mean_z2']:.2f} ({r['expected_mean_z2']:.2f}) | {r['max_abs_z']:.2f} | "
                     f"{100 * r['frac_abs_z_gt_3']:.1f}% |")
    lines += ["", "| scene | torchpt samples/s | Mitsuba samples/s | relMSE target | torchpt time to target "
              "| Mitsuba time to target | torchpt relMSE @ spp | Mitsuba relMSE @ spp |", "|---|---|---|---|---|---|---|---|"]
    for r in results:
        lines.append(f"| {r['scene']} | {r['torchpt_samples_per_s']:.3g} | {r['mitsuba_samples_per_s']:.3g} | "
                     f"{r['relmse_target']:.3e} | {r['torchpt_time_flag']}{r['torchpt_time_to_target_s']:.2f} s | "
                     f"{r['mitsuba_time_flag']}{r['mitsuba_time_to_target_s']:.3f} s | "
                     f"{r['relmse_torchpt_vs_mitsuba_ref']:.3e} | {r['relmse_mitsuba_vs_mitsuba_ref']:.3e} |")
    notes = sorted({n for r in results for n in r["notes"]})
    if notes:
        lines += ["", "Conversion notes:", ""] + [f"- {n}" for n in notes]
    return "\n".join(lines) + "\n"


def run_compare(scenes: list[str], resolution: tuple[int, int], spp: int, chunks: int, ref_spp: int,
                out_dir: Path, device: str = "cpu", max_depth: int | None = None, integrator: str = "nee",
                mitsuba_threads: int | None = None, log: Callable[[str], None] = print) -> dict[str, Any]:
    results = [compare_scene(s, resolution, spp, chunks, ref_spp, max_depth, integrator, device,
                             mitsuba_threads=mitsuba_threads, out_dir=out_dir, log=log) for s in scenes]
    machine = machine_info(device)
    try:
        import drjit as dr
        machine["mitsuba_threads"] = int(dr.thread_count())
    except Exception:  # noqa: BLE001
        pass
    out_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out_dir / "compare_mitsuba.json", json.dumps({"machine": machine, "results": results}, indent=2))
    md = comparison_markdown(results, machine)
    write_text_atomic(out_dir / "compare_mitsuba.md", md)
    return {"machine": machine, "results": results, "markdown": md}
