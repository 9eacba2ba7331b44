"""Learn the À-Trous denoiser's φ's from the tracer's own renders (``torchpt train-denoiser``).

A job (``configs/train/denoiser.yaml``; every key in :class:`TrainDenoiserConfig`):

1. renders every training and validation scene ``data.inputs_per_scene`` times at
   ``data.input_spp`` (one seed each): colour, variance and the first-hit G-buffer,
   exactly as ``torchpt render --denoise`` hands them to the denoiser
   (:func:`torchpt.api.denoise_inputs`); and once at ``data.reference_spp``, cached by a
   content hash of the scene and settings like the benchmark's references;
2. fits the log-φ's of :class:`~torchpt.denoise.ATrous` (one set, or one per level)
   with Adam on random crops of the training renders, minimising relMSE (or SMAPE, or
   L1) against the reference;
3. scores the noisy input, the starting settings and the learned ones on every scene,
   whole images: relMSE on linear HDR, PSNR and SSIM on tone-mapped sRGB;
4. writes to ``out``: ``denoise.yaml`` (a render config holding only the learned
   ``denoise:`` block, so ``torchpt render --config denoise.yaml`` uses it and the block
   pastes into any config; ``torchpt denoise --settings denoise.yaml`` reads it too),
   ``metrics.json``, ``comparison.png`` (noisy | start | learned | reference, first
   validation scene) and ``checkpoint.pt``.

The checkpoint holds the Module, the optimiser, the crop generator's state, the step
and the loss history. It is written atomically every ``train.checkpoint_every`` steps,
at the end and when the job is interrupted (Ctrl-C); ``--resume`` continues it and
reaches the φ's an uninterrupted run reaches.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from torchpt.errors import ConfigError, TorchptError
from torchpt.training.jobs import (LOSSES, check_loss, checkpoint_to_resume, load_checkpoint, load_job,
                                   save_checkpoint, strip_png)

__all__ = ["TrainData", "TrainSchedule", "TrainDenoiserConfig", "Example", "TrainResult", "DENOISER_LOSSES",
           "load_train_config", "validate_train_config", "load_scenes", "scene_lists", "build_examples", "train_denoiser"]

CHECKPOINT_FORMAT = "torchpt-train-denoiser"
DENOISER_LOSSES = ("relmse", "smape", "l1")


@dataclass
class TrainData:
    """What the denoiser learns from.

    scenes / validation: built-in names or scene files (validation scenes are only
    scored, never trained on: how well the φ's carry over to a scene they never saw).
    resolution: [W, H] or "WxH" for every scene (None: each scene's own).
    input_spp, inputs_per_scene: the noisy renders, seeds ``seed`` … ``seed + n − 1``.
    reference_spp: the converged target (NEE), cached under ``cache`` (None:
    ``<out>/cache``). integrator: of the noisy renders ('nee' | 'naive').
    max_depth: None = each scene's DEPTH.
    input_spps: several spp (one render each per input; replaces ``input_spp``).
    procedural_train, procedural_validation: that many random scenes
    (:mod:`torchpt.training.procedural`) added to ``scenes`` / ``validation``, seeds
    ``procedural_seed`` … and 1000 + ``procedural_seed`` …, written under the cache.
    """

    scenes: list[str] = field(default_factory=lambda: ["cornell-spheres"])
    validation: list[str] = field(default_factory=lambda: ["cornell"])
    resolution: tuple[int, int] | None = (64, 64)
    input_spp: int = 4
    inputs_per_scene: int = 4
    reference_spp: int = 1024
    integrator: str = "nee"
    max_depth: int | None = None
    seed: int = 1
    cache: str | None = None
    input_spps: list[int] | None = None
    procedural_train: int = 0
    procedural_validation: int = 0
    procedural_seed: int = 0

    @property
    def spps(self) -> list[int]:
        return list(self.input_spps) if self.input_spps else [self.input_spp]


@dataclass
class TrainSchedule:
    """How the φ's are fitted.

    steps: optimiser steps in all (a resumed job runs up to this many). lr: Adam's
    learning rate on the log-φ's. loss: 'relmse' | 'smape' | 'l1', on linear HDR.
    crop: the side of the square crops a step takes (None: whole images, every
    training render each step, and ``batch`` is unused). batch: crops per step.
    per_level: one φ set per level rather than one for all. checkpoint_every,
    log_every: in steps. seed: of the crop choice. validate_every (learned model
    only): every that many steps the loss on the validation scenes is measured and the
    weights with the lowest one are what the job writes (early stopping on scenes never
    trained on); None: the last weights.
    """

    steps: int = 200
    lr: float = 0.05
    loss: str = "relmse"
    crop: int | None = 32
    batch: int = 8
    per_level: bool = True
    checkpoint_every: int = 50
    log_every: int = 10
    seed: int = 0
    validate_every: int | None = None


@dataclass
class TrainDenoiserConfig:
    """A training job, as in ``configs/train/denoiser.yaml``. ``denoise``: the starting
    settings (keys of :class:`~torchpt.denoise.DenoiseSettings`; None: the defaults);
    their ``demodulate_albedo`` and ``use_variance`` choose the inputs the filter gets.
    ``model``: 'phis' (fit the φ's of :class:`~torchpt.denoise.ATrous`) or 'learned'
    (train the parameter network of :class:`~torchpt.denoise.LearnedATrous`, see
    :mod:`torchpt.training.learned`); ``network``: its shape (``width``, ``downsample``;
    the levels are ``denoise.levels``). ``threads``: torch CPU threads for the learned
    model's training (None: torch's default; on a shared 2-core machine one thread ran
    its small crops 9× faster than two)."""

    device: str = "auto"
    out: str = "out/train-denoiser"
    data: TrainData = field(default_factory=TrainData)
    train: TrainSchedule = field(default_factory=TrainSchedule)
    denoise: dict[str, Any] | None = None
    model: str = "phis"
    network: dict[str, Any] | None = None
    threads: int | None = None

    @property
    def cache_dir(self) -> Path:
        return Path(self.data.cache) if self.data.cache else Path(self.out) / "cache"

    @property
    def checkpoint_path(self) -> Path:
        return Path(self.out) / "checkpoint.pt"


# ---------------------------------------------------------------------------- config
def validate_train_config(cfg: TrainDenoiserConfig) -> TrainDenoiserConfig:
    """Check every value; a ConfigError names the key. Returns ``cfg``."""
    from torchpt.api import denoise_settings

    d, t = cfg.data, cfg.train
    for key in ("scenes", "validation"):
        names = getattr(d, key)
        if not isinstance(names, list) or not all(isinstance(n, str) and n for n in names):
            raise ConfigError(f"data.{key}: expected a list of scene names or files, got {names!r}")
    for key in ("procedural_train", "procedural_validation", "procedural_seed"):
        if getattr(d, key) < 0:
            raise ConfigError(f"data.{key}: must be 0 or more, got {getattr(d, key)}")
    if not d.scenes and not d.procedural_train:
        raise ConfigError("data.scenes: needs at least one scene to train on (or data.procedural_train)")
    for key in ("input_spp", "inputs_per_scene", "reference_spp"):
        if getattr(d, key) < 1:
            raise ConfigError(f"data.{key}: must be at least 1, got {getattr(d, key)}")
    if d.input_spps is not None and (not d.input_spps or min(d.input_spps) < 1):
        raise ConfigError(f"data.input_spps: a non-empty list of spp, each at least 1 (or null), got {d.input_spps}")
    if d.reference_spp <= max(d.spps):
        spp_key = "data.input_spps" if d.input_spps else "data.input_spp"
        raise ConfigError(f"data.reference_spp ({d.reference_spp}) must exceed {spp_key} ({max(d.spps)}): "
                          "the reference is the converged image the filter learns to reach")
    if cfg.model not in ("phis", "learned"):
        raise ConfigError(f"model: expected phis or learned, got {cfg.model!r}")
    if cfg.threads is not None and cfg.threads < 1:
        raise ConfigError(f"threads: must be at least 1 (or null), got {cfg.threads}")
    net = cfg.network or {}
    if not isinstance(net, dict) or set(net) - {"width", "downsample"}:
        raise ConfigError(f"network: a mapping with keys width, downsample, got {cfg.network!r}")
    if d.integrator not in ("nee", "naive"):
        raise ConfigError(f"data.integrator: expected nee or naive, got {d.integrator!r}")
    if d.max_depth is not None and d.max_depth < 1:
        raise ConfigError(f"data.max_depth: must be at least 1 (or null), got {d.max_depth}")
    for key in ("out", "device"):
        if not isinstance(getattr(cfg, key), str) or not getattr(cfg, key):
            raise ConfigError(f"{key}: expected a non-empty string, got {getattr(cfg, key)!r}")
    if d.cache is not None and (not isinstance(d.cache, str) or not d.cache):
        raise ConfigError(f"data.cache: expected a folder name or null, got {d.cache!r}")
    if t.steps < 0:
        raise ConfigError(f"train.steps: must be 0 or more, got {t.steps}")
    if not (math.isfinite(t.lr) and t.lr > 0):
        raise ConfigError(f"train.lr: must be a positive finite number, got {t.lr}")
    check_loss(t.loss, "train.loss", DENOISER_LOSSES + (("srgb",) if cfg.model == "learned" else ()))
    if t.crop is not None and t.crop < 4:
        raise ConfigError(f"train.crop: must be at least 4 pixels (or null for whole images), got {t.crop}")
    if t.validate_every is not None and (t.validate_every < 1 or cfg.model != "learned"):
        raise ConfigError(f"train.validate_every: at least 1, with model: learned only; got {t.validate_every}")
    for key in ("batch", "checkpoint_every", "log_every"):
        if getattr(t, key) < 1:
            raise ConfigError(f"train.{key}: must be at least 1, got {getattr(t, key)}")
    start = denoise_settings(cfg.denoise)  # strict keys and values, before any rendering
    lists = [k for k in ("phi_color", "phi_normal", "phi_position", "sigma_luminance")
             if isinstance(getattr(start, k), tuple)]
    if lists and not t.per_level:
        raise ConfigError(f"denoise.{lists[0]} holds one value per level, which only a per-level fit can start "
                          "from: set train.per_level: true (or give one value)")
    return cfg


def load_train_config(path: str | Path | None = None, overrides: list[str] = ()) -> TrainDenoiserConfig:
    """The job in ``path`` (None: the defaults) with ``key=value`` overrides applied."""
    return load_job(TrainDenoiserConfig(), path, list(overrides), validate_train_config)


def config_dict(cfg: TrainDenoiserConfig) -> dict[str, Any]:
    d = dataclasses.asdict(cfg)
    if d["data"]["resolution"] is not None:
        d["data"]["resolution"] = list(d["data"]["resolution"])
    return d


# ---------------------------------------------------------------------------- data
@dataclass
class Example:
    """One noisy render of a scene and its reference, as the denoiser takes them.

    color, normal, position, albedo, reference: (1, 3, H, W); variance (1, 1, H, W),
    all float32 on the training device.
    """

    scene: str
    seed: int
    color: torch.Tensor
    normal: torch.Tensor
    position: torch.Tensor
    albedo: torch.Tensor
    variance: torch.Tensor
    reference: torch.Tensor
    spp: int = 0

    def crop(self, y: int, x: int, size: int) -> "Example":
        sl = (slice(None), slice(None), slice(y, y + size), slice(x, x + size))
        return dataclasses.replace(self, **{k: getattr(self, k)[sl] for k in _IMAGES})


_IMAGES = ("color", "normal", "position", "albedo", "variance", "reference")


def _bchw(img: torch.Tensor, device: torch.device) -> torch.Tensor:
    from torchpt.denoise.layout import hwc_to_bchw

    return hwc_to_bchw(img.detach().float()).to(device)


def scene_lists(cfg: TrainDenoiserConfig) -> tuple[list[str], list[str]]:
    """(training, validation) scene names or files: ``data.scenes`` / ``data.validation``
    and the procedural scenes asked for, written under the cache folder."""
    from torchpt.training.procedural import scene_files

    d = cfg.data
    res = d.resolution or (64, 64)
    folder = cfg.cache_dir / "scenes"
    train = list(d.scenes) + scene_files(list(range(d.procedural_seed, d.procedural_seed + d.procedural_train)),
                                         folder, res)
    base = 1000 + d.procedural_seed
    val = list(d.validation) + scene_files(list(range(base, base + d.procedural_validation)), folder, res)
    return train, val


def load_scenes(cfg: TrainDenoiserConfig, names: list[str], key: str = "data.scenes") -> list[Any]:
    """The scenes of ``names`` (the config's ``key``) at ``data.resolution``; a bad name
    or file fails here, before anything is rendered, with an error naming ``key``."""
    from torchpt.bench.error import prepare_scene
    from torchpt.errors import TorchptError

    scenes = []
    for name in names:
        try:
            scenes.append(prepare_scene(name, cfg.data.resolution))
        except TorchptError as e:
            raise type(e)(f"{key}: {e}") from None
    return scenes


def build_examples(cfg: TrainDenoiserConfig, scenes: list[Any], device: torch.device,
                   log: Callable[[str], None] = print) -> list[Example]:
    """Render (or read from the cache) every scene of ``scenes`` (Scenes, or names for
    :func:`load_scenes`): ``inputs_per_scene`` :class:`Example` s each. Raises
    KeyboardInterrupt if a render was interrupted (an interrupted reference is not
    cached)."""
    from torchpt.api import denoise_inputs, render
    from torchpt.bench.error import ReferenceSpec, reference_image
    from torchpt.config import RenderSettings

    d = cfg.data
    spec = ReferenceSpec(spp=d.reference_spp, integrator="nee", cache=str(cfg.cache_dir))
    settings = RenderSettings(integrator=d.integrator, max_depth=d.max_depth)
    examples = []
    for scene in scenes:
        if isinstance(scene, str):
            scene = load_scenes(cfg, [scene])[0]
        ref, meta = reference_image(scene, spec, device, max_depth=d.max_depth, log=log)
        if not meta["cache_hit"]:
            log(f"  reference {scene.name}: {d.reference_spp} spp in {meta['seconds']:.1f} s")
        reference = _bchw(ref, device)
        for k, spp in enumerate(d.spps):
            for i in range(d.inputs_per_scene):
                seed = d.seed + i + 1000 * k
                res = render(scene, spp=spp, seed=seed, device=device, settings=settings)
                if res.interrupted:
                    raise KeyboardInterrupt
                inp = {k: _bchw(v, device) for k, v in denoise_inputs(res).items()}
                examples.append(Example(scene=scene.name, seed=seed, reference=reference, spp=spp, **inp))
    return examples


# ---------------------------------------------------------------------------- the fit
@dataclass
class TrainResult:
    """What a job did: the learned settings, scores per scene, loss per step, files."""

    settings: Any                      # DenoiseSettings
    start: Any                         # DenoiseSettings it started from
    scores: dict[str, dict[str, Any]]  # scene -> role, noisy / start / learned metrics
    history: list[float]
    step: int
    interrupted: bool
    files: list[Path]
    seconds: dict[str, float]


def _filter(model, ex: Example, settings) -> torch.Tensor:
    albedo, variance = settings.inputs(ex.albedo, ex.variance)  # the rule of denoise_image
    return model(ex.color, ex.normal, ex.position, albedo=albedo, variance=variance)


def _stack(examples: list[Example]) -> list[Example]:
    """Examples of one size stacked along B, so that a step filters each size once."""
    groups: dict[tuple[int, int], list[Example]] = {}
    for ex in examples:
        groups.setdefault(tuple(ex.color.shape[-2:]), []).append(ex)
    return [dataclasses.replace(g[0], **{k: torch.cat([getattr(e, k) for e in g]) for k in _IMAGES})
            for g in groups.values()]


def _draw_batch(train_ex: list[Example], t: TrainSchedule, gen: torch.Generator) -> list[Example]:
    if t.crop is None:
        return _stack(train_ex)
    picks = torch.randint(len(train_ex), (t.batch,), generator=gen).tolist()
    crops = []
    for i in picks:
        ex = train_ex[i]
        h, w = ex.color.shape[-2:]
        y = int(torch.randint(h - t.crop + 1, (1,), generator=gen))
        x = int(torch.randint(w - t.crop + 1, (1,), generator=gen))
        crops.append(ex.crop(y, x, t.crop))
    return _stack(crops)


def _score(model, examples: list[Example], settings) -> dict[str, dict[str, float]]:
    """Per scene: relMSE, PSNR and SSIM of the filtered renders (of the noisy ones with
    ``model`` None), means over the scene's renders."""
    from torchpt.bench.error import metrics

    per: dict[str, dict[str, list[float]]] = {}
    with torch.no_grad():
        for ex in examples:
            img = ex.color if model is None else _filter(model, ex, settings)
            for m, v in metrics(img[0].permute(1, 2, 0), ex.reference[0].permute(1, 2, 0), use_flip=False).items():
                if v is not None:
                    per.setdefault(ex.scene, {}).setdefault(m, []).append(v)
    return {s: {k: float(np.mean(v)) for k, v in d.items()} for s, d in per.items()}


def _save_checkpoint(cfg, model, opt, gen, step: int, history: list[float]) -> Path:
    return save_checkpoint(cfg.checkpoint_path, cfg.out, CHECKPOINT_FORMAT, config_dict(cfg),
                           {"step": step, "model": model.state_dict(), "optimizer": opt.state_dict(),
                            "generator": gen.get_state(), "history": list(history)})


def _as_written(learned, start):
    """The learned settings as ``denoise.yaml`` holds them: φ's to 6 significant digits
    (far below what changes an image), and σ_l as it started unless the variance guide
    is on (without it σ_l gets no gradient, so its per-level copies say nothing)."""
    def short(v):
        return tuple(float(f"{x:.6g}") for x in v) if isinstance(v, tuple) else float(f"{v:.6g}")

    values = {k: short(getattr(learned, k)) for k in ("phi_color", "phi_normal", "phi_position", "sigma_luminance")}
    if not start.use_variance:
        values["sigma_luminance"] = start.sigma_luminance
    return dataclasses.replace(learned, **values)


def _phi_summary(settings) -> str:
    def mean(v):
        return float(np.exp(np.mean(np.log(v)))) if isinstance(v, tuple) else float(v)

    return "  ".join(f"{k.removeprefix('phi_').removeprefix('sigma_')} {mean(getattr(settings, k)):.3g}"
                     for k in ("phi_color", "phi_normal", "phi_position"))


def train_denoiser(cfg: TrainDenoiserConfig, *, resume: bool = False, fresh: bool = False,
                   log: Callable[[str], None] = print,
                   on_step: Callable[[int], None] | None = None) -> TrainResult:
    """Run the job ``cfg`` (see the module docstring); returns what it did.

    An existing checkpoint in ``cfg.out`` is continued with ``resume``, replaced with
    ``fresh``, and otherwise a ConfigError (a finished job is not overwritten by
    accident). A KeyboardInterrupt while training saves the checkpoint and the outputs
    and returns with ``interrupted=True``; while rendering the data it propagates (the
    references finished so far stay cached). ``on_step(step)`` is called after each step.
    """
    from torchpt.api import denoise_settings, resolve_device
    from torchpt.denoise import ATrous
    from torchpt.io.images import prepare_output_folder

    validate_train_config(cfg)
    if cfg.model == "learned":
        from torchpt.training.learned import train_learned

        return train_learned(cfg, resume=resume, fresh=fresh, log=log, on_step=on_step)
    ckpt = cfg.checkpoint_path
    state = (load_checkpoint(ckpt, CHECKPOINT_FORMAT, config_dict(cfg))
             if checkpoint_to_resume(ckpt, resume, fresh) else None)
    if resume and state is None:
        log(f"torchpt: no checkpoint at {ckpt}: starting from step 0")
    prepare_output_folder(cfg.out, "out", keep=False)  # made with the first file written
    device = resolve_device(cfg.device)
    start = denoise_settings(cfg.denoise)
    t = cfg.train

    t0 = time.perf_counter()
    log(f"torchpt: rendering {len(cfg.data.scenes) + len(cfg.data.validation)} scene(s), "
        f"{cfg.data.inputs_per_scene} x {cfg.data.spps} spp each, on {device}")
    train_names, val_names = scene_lists(cfg)
    train_scenes, val_scenes = load_scenes(cfg, train_names), load_scenes(cfg, val_names, "data.validation")
    seen: dict[str, str] = {}
    for entry, scene in zip(train_names + val_names, train_scenes + val_scenes):
        if scene.name in seen:  # scores are kept by scene name, and a scene is trained on or held out
            raise ConfigError(f"data.scenes / data.validation: {entry!r} and {seen[scene.name]!r} are both the "
                              f"scene {scene.name!r}; list each scene once, in one of the two")
        seen[scene.name] = entry
    train_ex = build_examples(cfg, train_scenes, device, log)
    val_ex = build_examples(cfg, val_scenes, device, log)
    if t.crop is not None:
        small = [e for e in train_ex if min(e.color.shape[-2:]) < t.crop]
        if small:
            h, w = small[0].color.shape[-2:]
            raise ConfigError(f"train.crop: {t.crop} pixels is larger than scene {small[0].scene} ({w}x{h}); "
                              "lower it or raise data.resolution")
    data_s = time.perf_counter() - t0

    model = ATrous.from_settings(start, per_level=t.per_level).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=t.lr)
    gen = torch.Generator().manual_seed(t.seed)
    history: list[float] = []
    step = 0
    if state is not None:
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        gen.set_state(state["generator"])
        history, step = list(state["history"]), int(state["step"])
        log(f"torchpt: resuming {ckpt} at step {step}")
    loss_fn = LOSSES[t.loss]

    t1 = time.perf_counter()
    interrupted = False
    try:
        while step < t.steps:
            batch = _draw_batch(train_ex, t, gen)
            n = sum(b.color.shape[0] for b in batch)
            loss = sum(loss_fn(_filter(model, b, start), b.reference) * (b.color.shape[0] / n) for b in batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            value = float(loss.detach())
            bad = [n for n, p in model.named_parameters() if p.grad is not None and not bool(torch.isfinite(p.grad).all())]
            if not math.isfinite(value) or bad:
                # Stop before the step spoils the φ's; the last checkpoint stays as it was.
                raise TorchptError(f"step {step + 1}: the {t.loss} loss is {value} and the gradient of "
                                   f"{', '.join(bad) or 'no parameter'} is not finite; the φ's were left at "
                                   f"step {step} (lower train.lr, or report it: the filter should not do this)")
            opt.step()
            step += 1
            history.append(value)
            if step % t.log_every == 0 or step == t.steps:
                log(f"step {step:5d}/{t.steps}  {t.loss} {history[-1]:.5g}  "
                    f"{_phi_summary(model.to_settings(start))}  {time.perf_counter() - t1:.1f} s")
            if step % t.checkpoint_every == 0:
                _save_checkpoint(cfg, model, opt, gen, step, history)
            if on_step is not None:
                on_step(step)
    except KeyboardInterrupt:
        interrupted = True
        log(f"torchpt: interrupted at step {step}/{t.steps}; saving the checkpoint and the outputs")
    train_s = time.perf_counter() - t1
    files = [_save_checkpoint(cfg, model, opt, gen, step, history)]

    learned = _as_written(model.to_settings(start), start)
    # Scored as written, so that the file's settings give the figures reported.
    learned_model = ATrous.from_settings(learned, per_level=t.per_level).to(device)
    start_model = ATrous.from_settings(start).to(device)
    scores: dict[str, dict[str, Any]] = {}
    for role, exs in (("train", train_ex), ("validation", val_ex)):
        by_kind = {kind: _score(model, exs, start)
                   for kind, model in (("noisy", None), ("start", start_model), ("learned", learned_model))}
        for scene in by_kind["noisy"]:
            scores[scene] = {"role": role, **{kind: s[scene] for kind, s in by_kind.items()}}
    result = TrainResult(settings=learned, start=start, scores=scores, history=history, step=step,
                         interrupted=interrupted, files=files,
                         seconds={"data": data_s, "train": train_s})
    result.files += _write_outputs(cfg, result, start_model, learned_model, val_ex or train_ex, device)
    return result


# ---------------------------------------------------------------------------- outputs
def _write_outputs(cfg, result: TrainResult, start_model, model, shown: list[Example], device) -> list[Path]:
    import yaml

    from torchpt.bench.error import machine_info
    from torchpt.io.atomic import write_text_atomic
    out = Path(cfg.out)
    when = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    val = [s for s, v in result.scores.items() if v["role"] == "validation"] or list(result.scores)
    first = result.scores[val[0]]
    d = cfg.data
    header = (f"# Learned by `torchpt train-denoiser` on {when}: {result.step} of {cfg.train.steps} steps "
              f"on {', '.join(d.scenes)}\n# ({d.input_spp} spp {d.integrator} renders against {d.reference_spp} spp"
              f"{'' if d.resolution is None else f', {d.resolution[0]}x{d.resolution[1]}'}). relMSE on {val[0]}: "
              f"noisy {first['noisy']['relmse']:.4g}, start {first['start']['relmse']:.4g}, "
              f"learned {first['learned']['relmse']:.4g}.\n"
              "# `torchpt render --config THIS_FILE` renders with these settings; the denoise: block pastes\n"
              "# into any render config, and `torchpt denoise --settings THIS_FILE` reads it.\n")
    settings = {k: v for k, v in result.settings.to_dict().items() if v is not None}
    files = [write_text_atomic(out / "denoise.yaml", header + yaml.safe_dump({"denoise": settings}, sort_keys=False,
                                                                             default_flow_style=None))]
    doc = {"date": when, "machine": machine_info(device), "config": config_dict(cfg), "step": result.step,
           "interrupted": result.interrupted, "seconds": result.seconds,
           "ms_per_step": (result.seconds["train"] * 1e3 / max(len(result.history), 1)),
           "start": result.start.to_dict(), "learned": result.settings.to_dict(),
           "scores": result.scores, "history": result.history}
    files.append(write_text_atomic(out / "metrics.json", json.dumps(doc, indent=2) + "\n"))
    ex = next(e for e in shown if e.scene == val[0])
    with torch.no_grad():
        panels = [ex.color, _filter(start_model, ex, result.start), _filter(model, ex, result.start), ex.reference]
    files.append(strip_png(out / "comparison.png", [p[0].permute(1, 2, 0) for p in panels]))
    return files


def score_table(result: TrainResult) -> str:
    """The per-scene scores as a fixed-width table (relMSE, PSNR in dB)."""
    lines = [f"{'scene':24} {'role':10} {'relMSE noisy':>12} {'start':>10} {'learned':>10}   "
             f"{'PSNR start':>10} {'learned':>8}"]
    for scene, s in result.scores.items():
        lines.append(f"{scene:24} {s['role']:10} {s['noisy']['relmse']:12.4g} {s['start']['relmse']:10.4g} "
                     f"{s['learned']['relmse']:10.4g}   {s['start']['psnr']:10.2f} {s['learned']['psnr']:8.2f}")
    return "\n".join(lines)
