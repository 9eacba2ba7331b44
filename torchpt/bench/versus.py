"""torchpt against Mitsuba 3 at equal error: the efficiency table.

For each scene, in one process: Mitsuba 3 (through the project's converter,
``cuda_ad_rgb`` on a GPU, ``scalar_rgb`` on a CPU) and torchpt, once per variant
(eager, ``compile: true``...), each render the scene once, which shows what a process
pays once (kernel compiles, allocation, BVH build). Then ``rounds`` rounds in which
Mitsuba and every variant take turns; a renderer's steady time is the fastest of its
rounds, so that on a shared machine a burst of someone else's work during one render
does not decide the ratio (all round times are kept in the JSON). A Mitsuba render of
``ref_spp`` samples (in passes) is the reference.

    relMSE     = mean((x - ref)² / (ref² + 0.01))        (torchpt.bench.error.relmse)
    per sample = relMSE · spp                          (the error of a 1-spp image)
    efficiency = 1 / (relMSE · seconds)                (seconds: the fastest round)
    ratio      = efficiency of torchpt / efficiency of Mitsuba

The reference's own noise adds about relMSE_ref = per-sample / ref_spp to both
renderers' relMSE, a bias of spp / ref_spp (1.6 % at 64 against 4096 spp) that
favours the noisier renderer slightly.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from torchpt.bench.error import machine_info, prepare_scene, relmse, synchronize
from torchpt.config import RenderSettings, apply_mapping
from torchpt.errors import ConfigError
from torchpt.io.atomic import write_text_atomic


def mitsuba_variant(device: str) -> str:
    return "cuda_ad_rgb" if torch.device(device).type == "cuda" else "scalar_rgb"


def _scene_path(name: str, scene_dir: str | None) -> str:
    if scene_dir is None or "/" in name or not name.endswith((".txt", ".yaml")):
        return name
    path = Path(scene_dir) / name
    if not path.is_file():
        raise ConfigError(f"versus: scene {name!r} is not in the scene folder {scene_dir} ({path} does not exist)")
    return str(path)


def _torchpt_render(scene, spp: int, device: str, settings: RenderSettings, seed: int):
    """(wall seconds with the tracer's setup, RenderResult, peak bytes on CUDA or None)."""
    import torchpt

    cuda = torch.device(device).type == "cuda"
    if cuda:
        torch.cuda.reset_peak_memory_stats(device)
    synchronize(device)
    t0 = time.perf_counter()
    res = torchpt.render(scene, spp=spp, seed=seed, device=device, settings=settings)
    synchronize(device)
    return time.perf_counter() - t0, res, (torch.cuda.max_memory_allocated(device) if cuda else None)


def _torchpt_summary(scene, spp: int, first, rounds: list, ref: np.ndarray) -> dict[str, Any]:
    """A variant's row: its first render (``first``) and the fastest of its ``rounds``
    (each a :func:`_torchpt_render` tuple): time, rate, error and peak memory."""
    first_s, first_res, _ = first
    wall, res, peak = min(rounds, key=lambda r: r[1].time_seconds)
    W, H = scene.camera.width, scene.camera.height
    out: dict[str, Any] = {"first_s": first_s, "first_warmup_s": first_res.stage_seconds.get("warmup", 0.0),
                           "second_s": wall, "second_warmup_s": res.stage_seconds.get("warmup", 0.0),
                           "render_s": res.time_seconds, "round_s": [r[1].time_seconds for r in rounds],
                           "msamples_per_s": spp * W * H / res.time_seconds / 1e6,
                           "relmse": relmse(res.color, torch.from_numpy(ref))}
    if peak is not None:
        batch_paths = min(int(res.settings["batch_spp"]), spp) * W * H
        out.update(peak_gb=peak / 2**30, batch_paths=batch_paths, peak_bytes_per_path=peak / batch_paths)
    return out


def _mitsuba_render(mscene, spp: int, seed: int) -> tuple[float, np.ndarray]:
    from torchpt.bench.mitsuba_export import render_mitsuba

    t0 = time.perf_counter()
    img = render_mitsuba(mscene, spp, seed=seed)  # to numpy: synchronised
    return time.perf_counter() - t0, img


def _reference(mscene, ref_spp: int, pass_spp: int, seed: int = 777_777) -> tuple[np.ndarray, float]:
    from torchpt.bench.mitsuba_export import render_mitsuba

    t0 = time.perf_counter()
    acc, done, k = None, 0, 0
    while done < ref_spp:
        n = min(pass_spp, ref_spp - done)
        img = render_mitsuba(mscene, n, seed=seed + k) * n
        acc = img if acc is None else acc + img
        done, k = done + n, k + 1
    return acc / ref_spp, time.perf_counter() - t0


def run_versus(scenes: list[str], resolution: tuple[int, int] = (512, 512), spp: int = 64, ref_spp: int = 4096,
               ref_pass_spp: int = 256, device: str = "cuda", scene_dir: str | None = None, rounds: int = 3,
               variants: dict[str, dict[str, Any]] | None = None, seed: int = 0, out_dir: Path | None = None,
               log: Callable[[str], None] = print) -> dict[str, Any]:
    """The table of the module doc for ``scenes`` (names, or files in ``scene_dir``);
    ``variants``: name -> RenderSettings fields (default: eager only)."""
    import mitsuba as mi

    from torchpt.bench.mitsuba_export import load_mitsuba_scene

    if isinstance(rounds, bool) or not isinstance(rounds, int) or rounds < 1:
        raise ConfigError(f"versus.rounds must be a positive integer, got {rounds!r}")
    variants = variants or {"eager": {}}
    settings = {}
    for name, spec in variants.items():
        s = RenderSettings()
        apply_mapping(s, dict(spec or {}), f"versus.variants.{name}.")
        settings[name] = s.validate()
    rows: list[dict[str, Any]] = []
    result = _write(rows, device, spp, ref_spp, None)
    for name in scenes:
        scene = prepare_scene(_scene_path(name, scene_dir), resolution)
        depth = int(scene.max_depth)
        W, H = scene.camera.width, scene.camera.height
        t0 = time.perf_counter()
        mscene = load_mitsuba_scene(scene, spp=spp, max_depth=depth, variant=mitsuba_variant(device))
        m_load = time.perf_counter() - t0
        ref, ref_s = _reference(mscene, ref_spp, ref_pass_spp)
        m_first = _mitsuba_render(mscene, spp, seed=1000 + seed)
        firsts = {v: _torchpt_render(scene, spp, device, st, seed) for v, st in settings.items()}
        m_rounds, t_rounds = [], {v: [] for v in settings}
        # The renderers take turns, each with one seed for all its rounds: the same image
        # every round, so the error does not depend on which round was fastest.
        for _ in range(rounds):
            m_rounds.append(_mitsuba_render(mscene, spp, seed=1001 + seed))
            for v, st in settings.items():
                t_rounds[v].append(_torchpt_render(scene, spp, device, st, seed + 1))
        m_s, m_img = min(m_rounds, key=lambda r: r[0])
        m_rel = relmse(torch.from_numpy(m_img), torch.from_numpy(ref))
        m = {"first_s": m_first[0], "second_s": m_s, "render_s": m_s, "round_s": [r[0] for r in m_rounds],
             "relmse": m_rel, "msamples_per_s": spp * W * H / m_s / 1e6, "load_s": m_load, "ref_s": ref_s,
             "black_relmse": relmse(torch.zeros(ref.shape), torch.from_numpy(ref))}
        log(f"  mitsuba {mi.variant()} {scene.name}: {m['msamples_per_s']:.3g} Msamples/s, first {m['first_s']:.2f} s, "
            f"relMSE {m_rel:.3e}")
        for vname in settings:
            t = _torchpt_summary(scene, spp, firsts[vname], t_rounds[vname], ref)
            eff_t, eff_m = 1 / (t["relmse"] * t["render_s"]), 1 / (m_rel * m["render_s"])
            row = {"scene": scene.name, "variant": vname, "resolution": [W, H], "spp": spp, "max_depth": depth,
                   "rounds": rounds, "torchpt": t, "mitsuba": m, "relmse_per_sample_ratio": m_rel / t["relmse"],
                   "efficiency_ratio": eff_t / eff_m}
            rows.append(row)
            log(f"  torchpt {vname} {scene.name}: {t['msamples_per_s']:.3g} Msamples/s, first {t['first_s']:.2f} s "
                f"(warm-up {t['first_warmup_s']:.2f}), fastest round {t['render_s']:.2f} s, relMSE {t['relmse']:.3e}, "
                f"efficiency ratio {row['efficiency_ratio']:.2f}")
            result = _write(rows, device, spp, ref_spp, out_dir)  # after every row: a cut-off run keeps them
    return result


def _write(rows, device, spp, ref_spp, out_dir) -> dict[str, Any]:
    import mitsuba as mi

    machine = machine_info(device)
    machine.update(mitsuba_version=mi.__version__, mitsuba_variant=mi.variant())
    result = {"machine": machine, "spp": spp, "ref_spp": ref_spp, "rows": rows}
    result["markdown"] = versus_markdown(result)
    if out_dir is not None:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        write_text_atomic(Path(out_dir) / "versus_mitsuba.json", json.dumps(result, indent=2, default=float))
        write_text_atomic(Path(out_dir) / "versus_mitsuba.md", result["markdown"])
    return result


def versus_markdown(result: dict[str, Any]) -> str:
    mc = result["machine"]
    lines = [f"{mc.get('gpu') or mc['cpu']}, torch {mc['torch']} ({mc['torch_threads']} CPU threads), Mitsuba "
             f"{mc['mitsuba_version']} `{mc['mitsuba_variant']}`, {mc['date']}; {result['spp']} spp, reference "
             f"Mitsuba {result['ref_spp']} spp.", "",
             "| scene | variant | torchpt Msamples/s | Mitsuba Msamples/s | relMSE/sample Mitsuba÷torchpt | "
             "efficiency ratio | torchpt first / fastest round s (warm-up) | Mitsuba first / fastest round s | "
             "peak GB (bytes/path) |", "|---|---|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        t, m = r["torchpt"], r["mitsuba"]
        peak = f"{t['peak_gb']:.2f} ({t['peak_bytes_per_path']:.0f})" if "peak_gb" in t else "–"
        lines.append(f"| {r['scene']} | {r['variant']} | {t['msamples_per_s']:.3g} | {m['msamples_per_s']:.3g} | "
                     f"{r['relmse_per_sample_ratio']:.2f} | **{r['efficiency_ratio']:.2f}** | "
                     f"{t['first_s']:.2f} / {t['second_s']:.2f} ({t['first_warmup_s']:.2f}) | "
                     f"{m['first_s']:.2f} / {m['second_s']:.2f} | {peak} |")
    return "\n".join(lines) + "\n"
