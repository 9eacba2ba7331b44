"""Recover material parameters from an image by gradient descent through the tracer
(``torchpt fit-materials``): inverse rendering.

A job (``configs/train/materials.yaml``; every key in :class:`FitMaterialsConfig`):

1. the target: an EXR of the scene (``target.image``), or the scene rendered at
   ``target.spp`` with ``target.materials`` applied (then the true values are known and
   the fit's error in them is reported); a rendered target is cached like the
   benchmark's references;
2. each step renders the scene twice at ``fit.spp / 2`` with the current values (new
   seeds every step, so the noise averages out over steps), takes the loss against the
   target (relMSE or L2 as the product of the two renders' errors: unbiased, so the fit
   is not pulled towards less noisy values) and its gradient with respect to the
   fitted material fields, and takes one Adam step;
   values are then projected onto their range (colours and roughness/metallic in
   [0, 1], emission ≥ 0);
3. writes to ``out``: ``materials.yaml`` (the fitted values), ``metrics.json`` (loss and
   values per step, errors against the true values when known) and ``comparison.png``
   (start | fitted | target at ``fit.preview_spp``).

A field with no effect on the image (a gradient of exactly 0 at the first step, e.g.
the roughness of a diffuse material or a material nothing in view uses) is an error
naming it, rather than a fit that silently never moves. Ctrl-C stops the fit and writes
the outputs for the values reached.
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

import torch

from torchpt.config import GRADIENT_MODES
from torchpt.errors import ConfigError, TorchptError
from torchpt.training.jobs import RELMSE_EPS, check_loss, load_job, strip_png

__all__ = ["FitTarget", "FitSchedule", "FitMaterialsConfig", "FitResult", "FIELDS", "load_fit_config",
           "validate_fit_config", "fit_materials"]

def _pair_relmse(x1: torch.Tensor, x2: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    return ((x1 - t) * (x2 - t) / (t * t + RELMSE_EPS)).mean()


def _pair_l2(x1: torch.Tensor, x2: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    return ((x1 - t) * (x2 - t)).mean()


def _pair_l1(x1: torch.Tensor, x2: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    return (0.5 * (x1 + x2) - t).abs().mean()  # no unbiased pair form: the mean image's error


# Losses of two independent renders (x1, x2) against the target t: relmse and l2 are
# unbiased estimates of the error of the expected image (they can be negative).
PAIR_LOSSES = {"relmse": _pair_relmse, "l2": _pair_l2, "l1": _pair_l1}

# Fitted fields of the material table: (components, lower bound, upper bound or None).
FIELDS: dict[str, tuple[int, float, float | None]] = {
    "base_color": (3, 0.0, 1.0), "specular_color": (3, 0.0, 1.0), "emission": (3, 0.0, None),
    "roughness": (1, 0.0, 1.0), "metallic": (1, 0.0, 1.0)}


@dataclass
class FitTarget:
    """The image to match: ``image`` (an EXR of the scene at the job's resolution, or at
    its own when ``resolution`` is null), or, when ``image`` is null, the scene
    rendered at ``spp`` (seed ``seed``, NEE) with ``materials`` applied
    (material name -> field -> value)."""

    image: str | None = None
    spp: int = 256
    seed: int = 1_000_003
    materials: dict[str, dict[str, Any]] | None = field(
        default_factory=lambda: {"red": {"base_color": [0.25, 0.4, 0.8]}})


@dataclass
class FitSchedule:
    """What is fitted and how. ``materials``: material name -> field -> starting value
    (null: the scene's own value); fields: base_color, specular_color, emission (a
    number or [r, g, b]), roughness, metallic. ``spp``: per step; ``lr``: Adam's (for
    emission times its largest starting component, if above 1), decaying exponentially
    to ``lr × final_lr`` at the last step; ``loss``: relmse | l2 | l1 on
    linear HDR; ``preview_spp``: of the comparison image; ``seed``: of the
    first step. ``textures``: texture id -> starting value of every texel (a number or
    [r, g, b]; null: the scene's own), fitted texel by texel; a rendered target uses
    the scene's own textures, so they are the truth (step k renders two independent images of spp/2 each, seeds 2(seed + k)
    and 2(seed + k) + 1: with relmse and l2 the loss is then the product of their errors,
    an unbiased estimate whose gradient is not biased by the renders' noise)."""

    materials: dict[str, dict[str, Any]] | None = field(
        default_factory=lambda: {"red": {"base_color": [0.5, 0.5, 0.5]}})
    textures: dict[Any, Any] | None = None  # texture id -> start (not dict[int, ...]: the loader would cast)
    steps: int = 60
    spp: int = 4
    lr: float = 0.05
    final_lr: float = 0.1  # the learning rate decays exponentially to lr × final_lr at the last step
    loss: str = "relmse"
    log_every: int = 10
    preview_spp: int = 64
    seed: int = 0


@dataclass
class FitMaterialsConfig:
    """An inverse-rendering job, as in ``configs/train/materials.yaml``."""

    device: str = "auto"
    out: str = "out/fit-materials"
    scene: str = "cornell"
    resolution: tuple[int, int] | None = (64, 64)
    max_depth: int | None = None
    integrator: str = "nee"
    gradients: str = "replay"  # replay (memory of one batch, any spp) | autograd: RenderSettings.gradients
    target: FitTarget = field(default_factory=FitTarget)
    fit: FitSchedule = field(default_factory=FitSchedule)


def _values(mapping: Any, key: str) -> dict[tuple[str, str], list[float] | None]:
    """{(material, field): [components] or None} of a material -> field -> value mapping."""
    if not isinstance(mapping, dict) or not mapping:
        raise ConfigError(f"{key}: expected a mapping material -> {{field: value}}, got {mapping!r}")
    out: dict[tuple[str, str], list[float] | None] = {}
    for mat, fields in mapping.items():
        if not isinstance(fields, dict) or not fields:
            raise ConfigError(f"{key}.{mat}: expected a mapping field -> value, got {fields!r}")
        for name, value in fields.items():
            where = f"{key}.{mat}.{name}"
            if name not in FIELDS:
                raise ConfigError(f"{where}: unknown field; fields that can be fitted: {', '.join(FIELDS)}")
            n, lo, hi = FIELDS[name]
            if value is None:
                out[(str(mat), name)] = None
                continue
            vals = value if isinstance(value, list) else [value]
            if len(vals) == 1 and n == 3:
                vals = vals * 3
            ok = len(vals) == n and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                        and math.isfinite(v) for v in vals)
            if not ok or min(vals) < lo or (hi is not None and max(vals) > hi):
                rng = f"[{lo}, {hi}]" if hi is not None else f">= {lo}"
                shape = "a number or [r, g, b]" if n == 3 else "a number"
                raise ConfigError(f"{where}: expected {shape} in {rng}, got {value!r}")
            out[(str(mat), name)] = [float(v) for v in vals]
    return out


def _texture_starts(textures: Any) -> dict[int, list[float] | None]:
    """{texture id: [r, g, b] starting texel value, or None} of ``fit.textures``."""
    if textures is None:
        return {}
    if not isinstance(textures, dict):
        raise ConfigError(f"fit.textures: expected a mapping texture id -> starting value, got {textures!r}")
    out: dict[int, list[float] | None] = {}
    for tid, value in textures.items():
        if isinstance(tid, bool) or not isinstance(tid, int) or tid < 0:
            raise ConfigError(f"fit.textures: texture ids are integers from 0, got {tid!r}")
        if value is None:
            out[tid] = None
            continue
        vals = value if isinstance(value, list) else [value]
        vals = vals * 3 if len(vals) == 1 else vals
        if len(vals) != 3 or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                                     and v >= 0 for v in vals):
            raise ConfigError(f"fit.textures.{tid}: expected a number or [r, g, b], >= 0, or null, got {value!r}")
        out[tid] = [float(v) for v in vals]
    return out


def validate_fit_config(cfg: FitMaterialsConfig) -> FitMaterialsConfig:
    """Check every value; a ConfigError names the key. Returns ``cfg``."""
    for key in ("device", "out", "scene"):
        if not isinstance(getattr(cfg, key), str) or not getattr(cfg, key):
            raise ConfigError(f"{key}: expected a non-empty string, got {getattr(cfg, key)!r}")
    if cfg.integrator not in ("nee", "naive"):
        raise ConfigError(f"integrator: expected nee or naive, got {cfg.integrator!r}")
    if cfg.gradients not in GRADIENT_MODES:
        raise ConfigError(f"gradients: expected {' or '.join(GRADIENT_MODES)}, got {cfg.gradients!r}")
    if cfg.max_depth is not None and cfg.max_depth < 1:
        raise ConfigError(f"max_depth: must be at least 1 (or null), got {cfg.max_depth}")
    t, f = cfg.target, cfg.fit
    if not f.materials and not f.textures:
        raise ConfigError("fit.materials / fit.textures: nothing to fit; give material fields or texture ids")
    _texture_starts(f.textures)
    if t.image is None:
        if t.spp < 1:
            raise ConfigError(f"target.spp: must be at least 1, got {t.spp}")
        if t.materials:
            _values(t.materials, "target.materials")
    elif not isinstance(t.image, str):
        raise ConfigError(f"target.image: expected an image file name or null, got {t.image!r}")
    fitted = _values(f.materials, "fit.materials") if f.materials else {}
    if t.image is None and t.materials:
        missing = [k for k in _values(t.materials, "target.materials") if k not in fitted]
        if missing:
            m, n = missing[0]
            raise ConfigError(f"target.materials.{m}.{n}: the target changes it but fit.materials does not fit "
                              "it, so the fit could never match the target")
    for key, least in (("steps", 0), ("spp", 2), ("log_every", 1), ("preview_spp", 1)):
        if getattr(f, key) < least:
            why = " (a step renders two independent halves)" if key == "spp" else ""
            raise ConfigError(f"fit.{key}: must be at least {least}{why}, got {getattr(f, key)}")
    if not (math.isfinite(f.lr) and f.lr > 0):
        raise ConfigError(f"fit.lr: must be a positive finite number, got {f.lr}")
    if not (math.isfinite(f.final_lr) and 0 < f.final_lr <= 1):
        raise ConfigError(f"fit.final_lr: must be in (0, 1] (a fraction of fit.lr), got {f.final_lr}")
    check_loss(f.loss, "fit.loss", ("relmse", "l2", "l1"))
    return cfg


def load_fit_config(path: str | Path | None = None, overrides: list[str] = ()) -> FitMaterialsConfig:
    """The job in ``path`` (None: the defaults) with ``key=value`` overrides applied."""
    return load_job(FitMaterialsConfig(), path, list(overrides), validate_fit_config)


# ---------------------------------------------------------------------------- the fit
@dataclass
class FitResult:
    """What a job did: fitted and starting values by (material, field), the true ones
    when the target was rendered (else None), loss per step, files."""

    fitted: dict[tuple[str, str], list[float]]
    start: dict[tuple[str, str], list[float]]
    truth: dict[tuple[str, str], list[float]] | None
    history: list[dict[str, Any]]
    step: int
    interrupted: bool
    files: list[Path]
    seconds: float
    textures: dict[int, torch.Tensor] = field(default_factory=dict)       # fitted (H, W, 3) by id
    texture_start: dict[int, torch.Tensor] = field(default_factory=dict)
    texture_truth: dict[int, torch.Tensor] | None = None                   # the scene's own, for a rendered target


def _texture_bounds(scene, starts: dict[int, Any]) -> dict[int, float]:
    """The upper bound of each fitted texture's texels: 1 for colour and data maps, none
    (inf) for emission maps; a ConfigError for an id the scene does not have."""
    n = 0 if scene.textures is None else len(scene.textures)
    bounds = {}
    for tid in starts:
        if tid >= n:
            raise ConfigError(f"fit.textures.{tid}: scene {scene.name} has {n} texture(s)"
                              + (f" (ids 0 to {n - 1})" if n else ""))
        em = scene.materials.tex_emission
        bounds[tid] = math.inf if em is not None and bool((em == tid).any()) else 1.0
    return bounds


def _material_ids(scene, keys, key: str) -> dict[str, int]:
    names = list(scene.materials.names)
    ids = {}
    for mat, _ in keys:
        if mat not in names:
            raise ConfigError(f"{key}.{mat}: scene {scene.name} has no material {mat!r}; "
                              f"its materials: {', '.join(names)}")
        ids[mat] = names.index(mat)
    return ids


def with_values(scene, values: dict[tuple[str, str], torch.Tensor], ids: dict[str, int],
                 textures: dict[int, torch.Tensor] | None = None):
    """A copy of ``scene`` whose material table holds ``values`` (tensors of shape (n,))
    and whose textures ``textures`` (id -> (H, W, 3)) are replaced, written out of place
    so that the render is differentiable in them."""
    if textures:
        from torchpt.textures import TextureSet

        ts = scene.textures
        images = [textures.get(i, im) for i, im in enumerate(ts.images)]
        scene = dataclasses.replace(scene, textures=TextureSet(images, list(ts.paths), list(ts.modes),
                                                               list(ts.is_float)))
    mat = scene.materials
    columns = {}
    for name in {n for _, n in values}:
        col = getattr(mat, name)
        keys = [k for k in values if k[1] == name]
        rows = torch.tensor([ids[m] for m, _ in keys], device=col.device)
        vals = torch.stack([values[k] if col.dim() == 2 else values[k][0] for k in keys]).to(col.dtype)
        columns[name] = col.detach().index_put((rows,), vals)
    return dataclasses.replace(scene, materials=dataclasses.replace(mat, **columns))


def render_fit(scene, spp: int, seed: int, cfg: FitMaterialsConfig, device):
    from torchpt.api import render
    from torchpt.config import RenderSettings

    res = render(scene, spp=spp, seed=seed, device=device,
                 settings=RenderSettings(integrator=cfg.integrator, max_depth=cfg.max_depth, gradients=cfg.gradients))
    if res.interrupted:
        raise KeyboardInterrupt
    return res.color


def _target(cfg: FitMaterialsConfig, scene, ids, device, log) -> torch.Tensor:
    from torchpt.bench.error import ReferenceSpec, reference_image

    if cfg.target.image is not None:
        from torchpt.io.images import read_image

        img = torch.from_numpy(read_image(cfg.target.image))
        if img.shape[2] < 3:
            raise ConfigError(f"target.image {cfg.target.image}: has {img.shape[2]} channel(s); expected RGB")
        img = img[:, :, :3].float()
        bad = int((~torch.isfinite(img)).any(-1).sum())
        if bad:
            raise ConfigError(f"target.image {cfg.target.image}: {bad} pixel(s) are NaN or infinite")
        return img.to(device)
    changes = _values(cfg.target.materials, "target.materials") if cfg.target.materials else {}
    truth = {k: torch.tensor(v, device=device) for k, v in changes.items()}
    spec = ReferenceSpec(spp=cfg.target.spp, integrator="nee", seed=cfg.target.seed, cache=str(Path(cfg.out) / "cache"))
    with torch.no_grad():
        img, _ = reference_image(with_values(scene, truth, ids), spec, device, max_depth=cfg.max_depth, log=log)
    return img.to(device)


def fit_materials(cfg: FitMaterialsConfig, *, log: Callable[[str], None] = print,
                  on_step: Callable[[int], None] | None = None) -> FitResult:
    """Run the job ``cfg`` (see the module docstring); returns what it did. A
    KeyboardInterrupt during the fit stops it and writes the outputs (``interrupted``);
    ``on_step(step)`` is called after each step."""
    from torchpt.api import resolve_device
    from torchpt.bench.error import prepare_scene
    from torchpt.io.images import prepare_output_folder, read_image_info

    validate_fit_config(cfg)
    prepare_output_folder(cfg.out, "out", keep=False)  # made with the first file written
    device = resolve_device(cfg.device)
    resolution = cfg.resolution
    if cfg.target.image is not None:
        img, _ = read_image_info(cfg.target.image)
        size = (img.shape[1], img.shape[0])
        if resolution is not None and tuple(resolution) != size:
            raise ConfigError(f"target.image {cfg.target.image}: is {size[0]}x{size[1]}, but resolution is "
                              f"{resolution[0]}x{resolution[1]}; set resolution: null to use the image's")
        resolution = size
    try:
        scene = prepare_scene(cfg.scene, resolution).to(device)
    except TorchptError as e:
        raise type(e)(f"scene: {e}") from None
    fit_keys = _values(cfg.fit.materials, "fit.materials") if cfg.fit.materials else {}
    truth_keys = (_values(cfg.target.materials, "target.materials")
                  if cfg.target.image is None and cfg.target.materials else {})
    tex_starts = _texture_starts(cfg.fit.textures)
    tex_upper = _texture_bounds(scene, tex_starts)
    ids = {**_material_ids(scene, list(truth_keys), "target.materials"),
           **_material_ids(scene, list(fit_keys), "fit.materials")}
    mat = scene.materials

    def current(k):
        col = getattr(mat, k[1])[ids[k[0]]].detach().float()
        return col.reshape(-1).tolist()

    start = {k: (v if v is not None else current(k)) for k, v in fit_keys.items()}
    truth = {k: truth_keys.get(k, current(k)) for k in fit_keys} if cfg.target.image is None else None

    t0 = time.perf_counter()
    target = _target(cfg, scene, ids, device, log)
    log(_columns_line(cfg.fit, cfg.target.image is None))
    params = {k: torch.tensor(v, device=device, requires_grad=True) for k, v in start.items()}
    own = scene.textures.images if tex_starts else []
    tex_start = {i: (own[i].detach().clone() if v is None else
                     torch.tensor(v, device=device, dtype=own[i].dtype).expand_as(own[i]).clone())
                 for i, v in tex_starts.items()}
    tex_truth = {i: own[i].detach() for i in tex_starts} if cfg.target.image is None else None
    tex_params = {i: t.clone().requires_grad_(True) for i, t in tex_start.items()}
    # Adam's steps are about lr in absolute units; emission is not bounded by 1, so its
    # step is scaled by its starting size (an emission of 5 moves as a colour of 0.5 does).
    groups = [{"params": [p], "lr": cfg.fit.lr * (max(1.0, max(start[k])) if FIELDS[k[1]][2] is None else 1.0)}
              for k, p in params.items()]
    groups += [{"params": [p], "lr": cfg.fit.lr} for p in tex_params.values()]
    opt = torch.optim.Adam(groups, lr=cfg.fit.lr)
    # A decaying step lets the last iterates settle instead of wandering with the noise.
    decay = torch.optim.lr_scheduler.ExponentialLR(opt, cfg.fit.final_lr ** (1.0 / max(cfg.fit.steps - 1, 1)))
    loss_fn = PAIR_LOSSES[cfg.fit.loss]
    history: list[dict[str, Any]] = []
    step, interrupted = 0, False
    f = cfg.fit
    try:
        while step < f.steps:
            # Two independent renders: E[(X1 - t)(X2 - t)] = (E[X] - t)², so the loss and its
            # gradient are unbiased. With one render, (X - t)² also counts X's variance, whose
            # gradient pulls towards darker, less noisy values (a fitted albedo comes out low).
            fitted_scene = with_values(scene, params, ids, tex_params)
            half = f.spp // 2
            x1 = render_fit(fitted_scene, half, 2 * (f.seed + step), cfg, device)
            x2 = render_fit(fitted_scene, f.spp - half, 2 * (f.seed + step) + 1, cfg, device)
            loss = loss_fn(x1, x2, target)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            value = float(loss.detach())
            grads = {f"{m}.{n}": p.grad for (m, n), p in params.items()}
            grads.update({f"textures.{i}": p.grad for i, p in tex_params.items()})
            if step == 0:
                still = [k for k, g in grads.items() if g is None or not bool((g != 0).any())]
                if still:
                    raise ConfigError(f"fit.{'materials.' if not still[0].startswith('textures') else ''}{still[0]}: "
                                      "has no effect on the image (its gradient is 0): the material does not use "
                                      "it, or nothing in view shows it")
            bad = [k for k, g in grads.items() if g is not None and not bool(torch.isfinite(g).all())]
            if not math.isfinite(value) or bad:
                raise TorchptError(f"step {step + 1}: the {f.loss} loss is {value} and the gradient of "
                                   f"{', '.join(bad) or 'no field'} is not finite")
            opt.step()
            decay.step()
            with torch.no_grad():
                for (_, name), p in params.items():
                    _, lo, hi = FIELDS[name]
                    p.clamp_(min=lo, max=hi)
                for i, p in tex_params.items():
                    p.clamp_(min=0.0, max=tex_upper[i])
            step += 1
            entry = {"step": step, "loss": value,
                     "values": {f"{m}.{n}": p.detach().cpu().tolist() for (m, n), p in params.items()}}
            if tex_truth is not None and tex_params:  # a texture's values are too many to log
                entry["texture_mean_abs_error"] = {str(i): float((p.detach() - tex_truth[i]).abs().mean())
                                                   for i, p in tex_params.items()}
            history.append(entry)
            if step % f.log_every == 0 or step == f.steps:
                log(_step_line(step, f, value, x1, x2, target, params, truth, tex_params, tex_truth,
                               time.perf_counter() - t0))
            if on_step is not None:
                on_step(step)
    except KeyboardInterrupt:
        interrupted = True
        log(f"torchpt: interrupted at step {step}/{f.steps}; writing the values reached")
    fitted = {k: p.detach().cpu().tolist() for k, p in params.items()}
    result = FitResult(fitted=fitted, start=start, truth=truth, history=history, step=step,
                       interrupted=interrupted, files=[], seconds=time.perf_counter() - t0,
                       textures={i: p.detach() for i, p in tex_params.items()}, texture_start=tex_start,
                       texture_truth=tex_truth)
    result.files = _write_outputs(cfg, result, scene, ids, target, device)
    return result


# How each step's line names the loss: the pair forms estimate the expected image's
# error without its noise, so a value near the optimum is as often below 0 as above.
_PAIR_NAMES = {"relmse": "pair-relmse", "l2": "pair-l2", "l1": "l1"}


def _columns_line(f: FitSchedule, truth_known: bool) -> str:
    """What the figures of each step's line are (printed once, before the first)."""
    name = _PAIR_NAMES[f.loss]
    what = ("the loss, a two-render estimate of the expected image's error without the renders' noise: "
            "unbiased, so near the optimum it is below 0 as often as above" if f.loss != "l1" else
            "the loss, L1 of the two renders' mean against the target")
    figure = ("max |value - true|: the largest error of the fitted values (the target was rendered from the "
              "true ones)" if truth_known else "relMSE: the step's mean render against the target, noise included")
    return f"torchpt: every {f.log_every} steps: {name}: {what}; {figure}"


def _step_line(step: int, f: FitSchedule, value: float, x1, x2, target, params, truth, tex_params, tex_truth,
               seconds: float) -> str:
    """A progress line: the loss as what it is, and a figure that is never negative."""
    with torch.no_grad():
        figures = []
        if truth and params:
            err = max(abs(a - b) for k, p in params.items() for a, b in zip(p.detach().cpu().tolist(), truth[k]))
            figures.append(f"max |value - true| {err:.4f}")
        if tex_truth and tex_params:
            tex = max(float((p.detach() - tex_truth[i]).abs().mean()) for i, p in tex_params.items())
            figures.append(f"mean |texel - true| {tex:.4f}")
        if not figures:
            mean = 0.5 * (x1.detach() + x2.detach())
            figures.append(f"relMSE {float(((mean - target) ** 2 / (target ** 2 + RELMSE_EPS)).mean()):.4g}")
        figure = "  ".join(figures)
    shown = "  ".join(f"{m}.{n} [{', '.join(f'{x:.3f}' for x in p.detach().cpu().tolist())}]"
                      for (m, n), p in params.items())
    return f"step {step:4d}/{f.steps}  {_PAIR_NAMES[f.loss]} {value:+.3e}  {figure}  {shown}  {seconds:.1f} s"


def _write_outputs(cfg, result: FitResult, scene, ids, target, device) -> list[Path]:
    import yaml

    from torchpt.bench.error import machine_info, relmse
    from torchpt.io.atomic import write_text_atomic
    from torchpt.io.images import prepare_output_folder

    out = prepare_output_folder(cfg.out, "out")
    when = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    per_material: dict[str, dict[str, Any]] = {}
    for (m, n), v in result.fitted.items():
        per_material.setdefault(m, {})[n] = [round(x, 6) for x in v] if len(v) > 1 else round(v[0], 6)
    header = (f"# Fitted by `torchpt fit-materials` on {when}: {result.step} of {cfg.fit.steps} steps on "
              f"{cfg.scene} at {cfg.fit.spp} spp per step.\n"
              "# Material table fields (base_color is a scene file's `color`).\n")
    files = [write_text_atomic(out / "materials.yaml",
                               header + yaml.safe_dump({"materials": per_material}, sort_keys=False,
                                                       default_flow_style=None))]
    with torch.no_grad():
        previews = [render_fit(with_values(scene, {k: torch.tensor(v, device=device) for k, v in vals.items()}, ids,
                                         texs), cfg.fit.preview_spp, 1, cfg, device)
                    for vals, texs in ((result.start, result.texture_start), (result.fitted, result.textures))]
    from torchpt.io.images import write_image

    for i, img in result.textures.items():
        path = out / f"texture_{i}.exr"
        write_image(path, img.float().cpu().numpy())
        files.append(path)
    errors = None
    if result.truth is not None:
        errors = {f"{m}.{n}": {"start": max(abs(a - b) for a, b in zip(result.start[(m, n)], t)),
                               "fitted": max(abs(a - b) for a, b in zip(result.fitted[(m, n)], t))}
                  for (m, n), t in result.truth.items()}
    doc = {"date": when, "machine": machine_info(device), "config": dataclasses.asdict(cfg), "step": result.step,
           "interrupted": result.interrupted, "seconds": result.seconds,
           "start": {f"{m}.{n}": v for (m, n), v in result.start.items()},
           "fitted": {f"{m}.{n}": v for (m, n), v in result.fitted.items()},
           "truth": None if result.truth is None else {f"{m}.{n}": v for (m, n), v in result.truth.items()},
           "max_abs_error": errors,
           "texture_mean_abs_error": None if result.texture_truth is None else {
               str(i): {"start": float((result.texture_start[i] - t).abs().mean()),
                        "fitted": float((result.textures[i] - t).abs().mean())}
               for i, t in result.texture_truth.items()},
           "preview_relmse": {"start": relmse(previews[0], target), "fitted": relmse(previews[1], target)},
           "history": result.history}
    files.append(write_text_atomic(out / "metrics.json", json.dumps(doc, indent=2, default=list) + "\n"))
    files.append(strip_png(out / "comparison.png", [previews[0], previews[1], target]))
    return files


def summary(result: FitResult) -> str:
    """One line per fitted field: start -> fitted (true value when known)."""
    def fmt(v):
        return "[" + ", ".join(f"{x:.3f}" for x in v) + "]"

    lines = []
    for k, v in result.fitted.items():
        truth = f"   true {fmt(result.truth[k])}" if result.truth is not None else ""
        lines.append(f"{k[0]}.{k[1]:16} start {fmt(result.start[k])} -> fitted {fmt(v)}{truth}")
    for i, img in result.textures.items():
        line = f"textures.{i:<12} {img.shape[1]}x{img.shape[0]} texels fitted"
        if result.texture_truth is not None:
            t = result.texture_truth[i]
            line += (f"; mean abs error {float((result.texture_start[i] - t).abs().mean()):.3f} -> "
                     f"{float((img - t).abs().mean()):.3f}")
        lines.append(line)
    return "\n".join(lines)
