"""Train the parameter network of :class:`~torchpt.denoise.LearnedATrous`
(``torchpt train-denoiser`` with ``model: learned``, e.g. ``configs/train/denoiser-net.yaml``).

The job's data are those of the φ fit (:mod:`torchpt.training.denoiser`): the training
and validation scenes (usually procedural, :mod:`torchpt.training.procedural`), rendered
at every spp of ``data.input_spps`` against a ``data.reference_spp`` NEE reference.
References are cached by the benchmark's content hash and the noisy renders beside them
(by the same hash, with their spp and seed), so a rerun renders nothing.

Each step filters ``train.batch`` random crops with the network's per-pixel parameters
and takes an Adam step on the network's weights, minimising ``train.loss``: ``srgb``
(the default) is the squared error of sRGB after clamping to [0, 1], the quantity
``torchpt bench denoise-quality`` scores; the linear losses of the φ fit work too.
The reference of a procedural scene is itself a finite-spp render: with a squared error,
its noise raises the loss but not the minimiser (its noise has mean zero), so a moderate
``reference_spp`` suffices.

Outputs in ``out``: ``learned_atrous.safetensors`` (the weights file
:meth:`LearnedATrous.load` reads; ship it as
``torchpt/denoise/weights/learned_atrous.safetensors``), ``metrics.json`` (PSNR and relMSE
per scene and spp for the noisy input, the default filter and the learned one; loss per
step; timings), ``comparison.png`` (first validation scene, lowest spp: noisy | default |
learned | reference) and ``checkpoint.pt`` (the optimiser and generator state besides the
weights, which ``--resume`` continues; read with ``torch.load(weights_only=True)``).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from torchpt.errors import ConfigError, TorchptError

__all__ = ["train_learned", "srgb_loss", "cached_examples", "CHECKPOINT_FORMAT", "WEIGHTS_NAME"]

CHECKPOINT_FORMAT = "torchpt-train-learned-denoiser"
#: The weights file a job writes in its ``out`` folder.
WEIGHTS_NAME = "learned_atrous.safetensors"


def _srgb(x: torch.Tensor) -> torch.Tensor:
    x = x.clamp(0.0, 1.0)
    return torch.where(x <= 0.0031308, 12.92 * x, 1.055 * x.clamp_min(0.0031308) ** (1 / 2.4) - 0.055)


def srgb_loss(x: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Mean squared error of sRGB after clamping linear colour to [0, 1] (what the
    quality benchmark's PSNR measures)."""
    return (_srgb(x) - _srgb(ref)).square().mean()


def cached_examples(cfg, scenes: list[Any], device: torch.device, log: Callable[[str], None] = print) -> list[Any]:
    """:func:`~torchpt.training.denoiser.build_examples` with the noisy renders cached too
    (``<cache>/inputs/<scene>-<key>.npz``, keyed by the scene's content hash, spp, seed,
    integrator and depth)."""
    from torchpt.api import denoise_inputs, render
    from torchpt.bench.error import ReferenceSpec, reference_image, reference_key
    from torchpt.config import RenderSettings
    from torchpt.io.atomic import atomic_path
    from torchpt.training.denoiser import Example

    d = cfg.data
    spec = ReferenceSpec(spp=d.reference_spp, integrator="nee", cache=str(cfg.cache_dir))
    settings = RenderSettings(integrator=d.integrator, max_depth=d.max_depth)
    folder = cfg.cache_dir / "inputs"
    out = []
    for scene in scenes:
        ref, meta = reference_image(scene, spec, device, max_depth=d.max_depth, log=log)
        if not meta["cache_hit"]:
            log(f"  reference {scene.name}: {d.reference_spp} spp in {meta['seconds']:.1f} s")
        reference = ref.permute(2, 0, 1).unsqueeze(0).to(device)
        for k, spp in enumerate(d.spps):
            for i in range(d.inputs_per_scene):
                seed = d.seed + i + 1000 * k
                key = reference_key(scene, ReferenceSpec(spp=spp, integrator=d.integrator, seed=seed), d.max_depth)
                path = folder / f"{scene.name}-{key[:16]}.npz"
                if path.is_file():
                    with np.load(path, allow_pickle=False) as z:
                        inp = {n: torch.from_numpy(z[n]) for n in z.files}
                else:
                    res = render(scene, spp=spp, seed=seed, device=device, settings=settings)
                    if res.interrupted:
                        raise KeyboardInterrupt
                    inp = {n: v.detach().float().cpu() for n, v in denoise_inputs(res).items()}
                    folder.mkdir(parents=True, exist_ok=True)
                    with atomic_path(path) as tmp:
                        np.savez_compressed(tmp, **{n: v.numpy() for n, v in inp.items()})
                inp = {n: v.float().permute(2, 0, 1).unsqueeze(0).to(device) for n, v in inp.items()}
                out.append(Example(scene=scene.name, seed=seed, reference=reference, spp=spp, **inp))
    return out


def _batch(examples, crop: int | None, batch: int, gen: torch.Generator):
    """``batch`` random crops (whole images with ``crop`` None), stacked along B."""
    from torchpt.training.denoiser import Example

    picks = torch.randint(len(examples), (batch,), generator=gen).tolist()
    crops = []
    for i in picks:
        ex = examples[i]
        h, w = ex.color.shape[-2:]
        size = min(crop or min(h, w), h, w)
        y = int(torch.randint(h - size + 1, (1,), generator=gen))
        x = int(torch.randint(w - size + 1, (1,), generator=gen))
        crops.append(ex.crop(y, x, size))
    names = ("color", "normal", "position", "albedo", "reference")
    return {k: torch.cat([getattr(c, k) for c in crops]) for k in names}, Example


def _scores(model, examples, start) -> dict[str, dict[str, dict[str, float]]]:
    """scene → "spp<N>" → PSNR / relMSE of noisy, default filter and learned model."""
    from torchpt.bench.denoise_quality import score_psnr
    from torchpt.denoise import atrous

    out: dict[str, dict[str, dict[str, float]]] = {}
    with torch.no_grad():
        for ex in examples:
            imgs = {"noisy": ex.color,
                    "default": atrous(ex.color, ex.normal, ex.position, albedo=ex.albedo, settings=start),
                    "learned": model(ex.color, ex.normal, ex.position, ex.albedo)}
            ref = ex.reference[0].permute(1, 2, 0).cpu().numpy()
            row = out.setdefault(ex.scene, {}).setdefault(f"spp{ex.spp}", {})
            for kind, img in imgs.items():
                a = img[0].permute(1, 2, 0).cpu().numpy()
                row.setdefault(f"psnr_{kind}", []).append(score_psnr(a, ref))
                row.setdefault(f"relmse_{kind}", []).append(float(np.mean((a - ref) ** 2 / (ref ** 2 + 1e-2))))
    return {s: {k: {m: float(np.mean(v)) for m, v in r.items()} for k, r in d.items()} for s, d in out.items()}


def train_learned(cfg, *, resume: bool = False, fresh: bool = False, log: Callable[[str], None] = print,
                  on_step: Callable[[int], None] | None = None):
    """Run a ``model: learned`` job (see the module doc); returns a
    :class:`~torchpt.training.denoiser.TrainResult` whose ``settings`` are the
    :class:`~torchpt.denoise.DenoiseSettings` that select the written weights. With
    ``cfg.threads`` torch runs that many CPU threads meanwhile (restored afterwards)."""
    threads = torch.get_num_threads()
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    try:
        return _train(cfg, resume, fresh, log, on_step)
    finally:
        torch.set_num_threads(threads)


def _train(cfg, resume: bool, fresh: bool, log: Callable[[str], None], on_step: Callable[[int], None] | None):
    from torchpt.api import denoise_settings, resolve_device
    from torchpt.denoise.learned import LearnedATrous
    from torchpt.training.denoiser import TrainResult, config_dict, load_scenes, scene_lists
    from torchpt.training.jobs import LOSSES, checkpoint_to_resume, load_checkpoint, save_checkpoint, strip_png

    out = Path(cfg.out)
    ckpt = cfg.checkpoint_path
    resuming = checkpoint_to_resume(ckpt, resume, fresh)
    t = cfg.train
    loss_fn = srgb_loss if t.loss == "srgb" else LOSSES[t.loss]
    device = resolve_device(cfg.device)
    start = denoise_settings(cfg.denoise)
    net = dict(cfg.network or {})
    t0 = time.perf_counter()
    train_names, val_names = scene_lists(cfg)
    log(f"torchpt: {len(train_names)} training and {len(val_names)} validation scene(s), "
        f"{cfg.data.inputs_per_scene} x {cfg.data.spps} spp each, on {device}")
    train_ex = cached_examples(cfg, load_scenes(cfg, train_names), device, log)
    val_ex = cached_examples(cfg, load_scenes(cfg, val_names, "data.validation"), device, log)
    data_s = time.perf_counter() - t0

    torch.manual_seed(t.seed)
    model = LearnedATrous(levels=start.levels, **net).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=t.lr)
    gen = torch.Generator().manual_seed(t.seed)
    history: list[float] = []
    step = 0
    if resuming:
        state = load_checkpoint(ckpt, CHECKPOINT_FORMAT, config_dict(cfg))
        model.net.load_state_dict(state["net"])
        opt.load_state_dict(state["optimizer"])
        gen.set_state(state["generator"])
        history, step = list(state["history"]), int(state["step"])
        log(f"torchpt: resuming {ckpt} at step {step}")

    def checkpoint_now() -> Path:
        return save_checkpoint(ckpt, out, CHECKPOINT_FORMAT, config_dict(cfg),
                                {"step": step, "net": model.net.state_dict(), "optimizer": opt.state_dict(),
                                 "generator": gen.get_state(), "history": history})

    def validation_loss() -> float:
        with torch.no_grad():
            return float(np.mean([float(loss_fn(model(e.color, e.normal, e.position, e.albedo), e.reference))
                                  for e in val_ex]))

    best: dict[str, Any] | None = None  # {"step", "loss", "net"}: the weights the job writes
    val_history: list[tuple[int, float]] = []
    t1 = time.perf_counter()
    interrupted = False
    model.train()
    try:
        while step < t.steps:
            b, _ = _batch(train_ex, t.crop, t.batch, gen)
            loss = loss_fn(model(b["color"], b["normal"], b["position"], b["albedo"]), b["reference"])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            value = float(loss.detach())
            if not math.isfinite(value):
                raise TorchptError(f"step {step + 1}: the {t.loss} loss is {value}; the weights were left at step "
                                   f"{step} (lower train.lr)")
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            step += 1
            history.append(value)
            if step % t.log_every == 0 or step == t.steps:
                recent = float(np.mean(history[-t.log_every:]))
                log(f"step {step:5d}/{t.steps}  {t.loss} {recent:.5g}  {time.perf_counter() - t1:.1f} s")
            if t.validate_every and val_ex and (step % t.validate_every == 0 or step == t.steps):
                v = validation_loss()
                val_history.append((step, v))
                if best is None or v < best["loss"]:
                    best = {"step": step, "loss": v,
                            "net": {k: x.detach().clone() for k, x in model.net.state_dict().items()}}
                log(f"  validation {t.loss} {v:.5g} at step {step} (best: step {best['step']})")
            if step % t.checkpoint_every == 0:
                checkpoint_now()
            if on_step is not None:
                on_step(step)
    except KeyboardInterrupt:
        interrupted = True
        log(f"torchpt: interrupted at step {step}/{t.steps}; saving the checkpoint and the outputs")
    train_s = time.perf_counter() - t1
    model.eval()
    files = [checkpoint_now()]
    if best is not None:
        model.net.load_state_dict(best["net"])
        log(f"torchpt: writing the weights of step {best['step']} (lowest validation loss)")
    weights = model.save(out / WEIGHTS_NAME)
    files.append(weights)
    # Scored from the file as written, so that the figures are the file's.
    model = LearnedATrous.load(weights, device).to(device).eval()
    scores: dict[str, Any] = {}
    for role, exs in (("train", train_ex), ("validation", val_ex)):
        for scene, per in _scores(model, exs, start).items():
            scores[scene] = {"role": role, **per}
    settings = dataclasses.replace(start, model="learned", weights=str(weights))
    result = TrainResult(settings=settings, start=start, scores=scores, history=history, step=step,
                         interrupted=interrupted, files=files, seconds={"data": data_s, "train": train_s})

    from torchpt.bench.error import machine_info
    from torchpt.io.atomic import write_text_atomic
    from torchpt.denoise import atrous

    when = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    doc = {"date": when, "machine": machine_info(device), "config": config_dict(cfg), "step": step,
           "interrupted": interrupted, "seconds": result.seconds,
           "ms_per_step": train_s * 1e3 / max(len(history), 1), "network": model.net.config(),
           "parameters": sum(p.numel() for p in model.parameters()), "scores": scores, "history": history,
           "validation_history": val_history, "weights_step": best["step"] if best is not None else step}
    files.append(write_text_atomic(out / "metrics.json", json.dumps(doc, indent=2) + "\n"))
    shown = val_ex or train_ex
    ex = min(shown, key=lambda e: (e.scene != shown[0].scene, e.spp))
    with torch.no_grad():
        panels = [ex.color, atrous(ex.color, ex.normal, ex.position, albedo=ex.albedo, settings=start),
                  model(ex.color, ex.normal, ex.position, ex.albedo), ex.reference]
    files.append(strip_png(out / "comparison.png", [p[0].permute(1, 2, 0) for p in panels]))
    return result


def score_table(result) -> str:
    """PSNR (dB, sRGB after clamp) per scene and spp: noisy, default filter, learned."""
    lines = [f"{'scene':24} {'role':10} {'spp':>5} {'noisy':>7} {'default':>8} {'learned':>8}"]
    for scene, s in result.scores.items():
        for key, r in s.items():
            if key == "role":
                continue
            lines.append(f"{scene:24} {s['role']:10} {key[3:]:>5} {r['psnr_noisy']:7.2f} {r['psnr_default']:8.2f} "
                         f"{r['psnr_learned']:8.2f}")
    return "\n".join(lines)
