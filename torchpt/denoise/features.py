"""Scale-free features for the À-Trous filter (``features="normalized"``, the default).

The original formula compares raw feature values: φ_x is in squared world units and φ_c
in squared linear radiance, so one set of φ's fits one scene scale and one exposure
(scaled by 25, the same scene is filtered worse than not at all). :func:`normalize`
rewrites the inputs so that the unchanged formula sees scale-free quantities, and the
same kernels (reference and fused) run on them:

* **Positions in pixel footprints.** Each pixel's footprint is the distance from its
  first hit to the nearest first hit of its four neighbours; positions are divided by
  the image's median footprint (φ_x,i = φ_x · POSITION_GROWTH^i; growth 1, a constant φ_x
  as in the original, measured best against 2 and 4).
* **Background kept apart.** A pixel without a first hit (normal ≈ 0) gets a position
  far from every hit, so it never mixes with geometry, while background pixels still
  mix with each other.
* **Colour relative to the image's luminance.** The demodulation factor is multiplied
  by the mean luminance of the (demodulated) colour, so φ_c is in units of that mean
  whatever the exposure; the factor is multiplied back after filtering.
* **Specular pixels left undemodulated.** A first hit whose albedo is ≈ 0 (mirror,
  glass, emitter) is filtered as radiance: dividing by ε would make its colour
  thousands of times its neighbours'.
* **Fireflies clamped.** Each pixel's luminance is limited to a multiple of a
  geometry-guided local mean (a colour-blind pass of the same filter over the colour
  with single-pixel spikes cut to their neighbours' maximum, so the spike does not
  raise its own limit), so an isolated sample far above its surroundings cannot
  survive as a speckle (:func:`clamp_fireflies`).

Everything is plain torch on the input tensors and differentiable; nothing syncs with
the host, so the fused CUDA path keeps its launch pattern (plus the pre-pass).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

from torchpt.errors import ConfigError

__all__ = ["NORMALIZED_DEFAULTS", "nanmedian_rows", "FIREFLY_LEVELS", "FIREFLY_RATIO", "SPECULAR_ALBEDO", "Normalized",
           "normalize", "neighbour_clamp", "clamp_fireflies", "footprint"]

#: φ defaults of ``features="normalized"``: colour in units of the image's mean
#: luminance, positions in pixel footprints, normals as in the raw form. Chosen on
#: torchpt's own renders of cornell-spheres (96², 1/4/16 spp against 256 spp), never on
#: the evaluation data of ``torchpt bench denoise-quality`` (docs/denoiser.md).
NORMALIZED_DEFAULTS = {"phi_color": 64.0, "phi_normal": 0.1, "phi_position": 16.0, "sigma_luminance": 4.0}
#: φ_x,i = φ_x · POSITION_GROWTH^i (1, 2 and 4 were measured; 1 won at every spp).
POSITION_GROWTH = 1.0
#: An albedo whose largest channel is below this is treated as specular (not demodulated).
SPECULAR_ALBEDO = 0.02
#: Levels of the colour-blind pre-pass that estimates the local mean for the firefly clamp.
FIREFLY_LEVELS = 3
#: A pixel's luminance is limited to this multiple of its local mean.
FIREFLY_RATIO = 8.0
# Footprints far below the median (creases, grazing hits) and the sentinel distance of
# background pixels, in median footprints.
_FAR = 1e6
_REC709 = (0.2126, 0.7152, 0.0722)


class Normalized(NamedTuple):
    """Inputs rewritten by :func:`normalize` (each B×C×H×W, finite) and the per-level φ_x."""

    color: torch.Tensor
    normal: torch.Tensor
    position: torch.Tensor
    albedo: torch.Tensor  #: B×{1,C}×H×W demodulation factor (already ≥ ε; pass a tiny eps)
    phi_position: torch.Tensor  #: (L,) or B×L×H×W: φ_x,i = φ_x[i]·POSITION_GROWTH^i


def _luminance(c: torch.Tensor) -> torch.Tensor:
    if c.shape[1] == 3:
        return (_REC709[0] * c[:, 0:1] + _REC709[1] * c[:, 1:2] + _REC709[2] * c[:, 2:3])
    return c.mean(dim=1, keepdim=True)


def footprint(position: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Median pixel footprint per image (B×1×1×1): over pixels with a hit, the distance
    from the hit to the nearest hit of its four neighbours (image borders replicate, so a
    border pixel's missing neighbour counts as itself and is skipped)."""
    xp = F.pad(position, (1, 1, 1, 1), mode="replicate")
    vp = F.pad(valid, (1, 1, 1, 1), mode="constant", value=0.0)
    h, w = position.shape[-2:]
    best = None
    for dy, dx in ((0, 1), (1, 0), (1, 2), (2, 1)):
        d = (xp[:, :, dy : dy + h, dx : dx + w] - position).square().sum(1, keepdim=True)
        d = torch.where((vp[:, :, dy : dy + h, dx : dx + w] > 0) & (d > 0), d, float("inf"))
        best = d if best is None else torch.minimum(best, d)
    f = torch.where((valid > 0) & torch.isfinite(best), best, torch.nan).flatten(1)
    med = nanmedian_rows(f)  # NaN if no pixel has a hit with a neighbour
    scale = torch.sqrt(torch.nan_to_num(med, nan=1.0)).clamp_min(1e-30)
    return scale.view(-1, 1, 1, 1)


def nanmedian_rows(f: torch.Tensor, method: str = "auto") -> torch.Tensor:
    """``torch.nanmedian(f, dim=1).values`` of a B×N tensor: the lower median of each row's
    non-NaN values, NaN for a row of NaNs. ``method``: "select" (nanmedian), "sort" (the
    same value from a sort, which puts NaNs last) or "auto": the sort on CUDA, where
    nanmedian reduces a row in one thread block (about 10 ms for a 1080p image), and the
    selection elsewhere, where it beats a sort."""
    if method not in ("auto", "select", "sort"):
        raise ConfigError(f"nanmedian_rows: method must be 'auto', 'select' or 'sort', got {method!r}")
    if method == "select" or (method == "auto" and f.device.type != "cuda"):
        return torch.nanmedian(f, dim=1).values
    k = (~torch.isnan(f)).sum(1, keepdim=True)
    lower = torch.sort(f, dim=1).values.gather(1, ((k - 1) // 2).clamp_min(0)).squeeze(1)
    return torch.where(k.squeeze(1) > 0, lower, torch.nan)


def normalize(color, normal, position, albedo, phi_position: torch.Tensor, *, albedo_eps: float) -> Normalized:
    """The inputs of the scale-free form (see the module doc). ``color`` may hold NaN/Inf
    (the filter masks them later); ``albedo`` may be None; ``phi_position`` is (L,) or a
    B×L×H×W per-pixel map."""
    n = torch.nan_to_num(normal, nan=0.0, posinf=0.0, neginf=0.0)
    x = torch.nan_to_num(position, nan=0.0, posinf=0.0, neginf=0.0)
    valid = (n.square().sum(1, keepdim=True) > 0.25).to(x.dtype)
    scale = footprint(x, valid)
    x = torch.where(valid > 0, x / scale, torch.full_like(x, _FAR))
    per_pixel = phi_position.dim() == 4  # a B×L×H×W map: the growth per level plane
    levels = phi_position.shape[1] if per_pixel else phi_position.shape[0]
    growth = torch.pow(POSITION_GROWTH, torch.arange(levels, device=phi_position.device, dtype=phi_position.dtype))
    px = phi_position * (growth.view(1, -1, 1, 1) if per_pixel else growth)

    if albedo is None:
        a = torch.ones_like(color[:, :1])
    else:
        a = torch.nan_to_num(albedo.to(color.dtype), nan=1.0, posinf=1.0, neginf=1.0)
        specular = (a.amax(1, keepdim=True) < SPECULAR_ALBEDO) | (valid == 0)
        a = torch.where(specular, torch.ones_like(a), a.clamp_min(albedo_eps))
    finite = torch.isfinite(color).all(1, keepdim=True)
    lum = _luminance(torch.where(finite, color, 0.0) / a).clamp_min(0.0)
    count = finite.flatten(1).sum(1).clamp_min(1)
    mean = (lum.flatten(1).sum(1) / count).clamp_min(1e-6).view(-1, 1, 1, 1)
    return Normalized(color, n, x, a * mean, px)


def neighbour_clamp(color: torch.Tensor) -> torch.Tensor:
    """``color`` with each channel limited to the largest value of its 8 neighbours (NaN/Inf
    neighbours ignored): a single-pixel spike is cut to its surroundings. Used only to
    estimate the local mean (at 1 spp it would also cut legitimate isolated samples)."""
    h, w = color.shape[-2:]
    finite = torch.isfinite(color)
    c = torch.where(finite, color, torch.full_like(color, -float("inf")))
    cp = F.pad(c, (1, 1, 1, 1), mode="replicate")
    best = None
    for dy in range(3):
        for dx in range(3):
            if dy == 1 and dx == 1:
                continue
            v = cp[..., dy : dy + h, dx : dx + w]
            best = v if best is None else torch.maximum(best, v)
    return torch.where(finite, torch.minimum(color, best), color)


def clamp_fireflies(color: torch.Tensor, local_mean: torch.Tensor, ratio: float | None = None) -> torch.Tensor:
    """``color`` with each pixel's luminance limited to ``ratio`` × that of
    ``local_mean`` (same shape; the colour is scaled, so its hue is kept). Non-finite
    pixels pass through (the filter masks them)."""
    lum = _luminance(color)
    cap = (FIREFLY_RATIO if ratio is None else ratio) * _luminance(local_mean).clamp_min(0.0)
    factor = torch.where(lum > cap, cap / lum.clamp_min(1e-30), torch.ones_like(lum))
    return torch.where(torch.isfinite(lum), color * factor, color)
