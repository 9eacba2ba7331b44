"""GGX (Trowbridge–Reitz) microfacet helpers, isotropic, in the local frame (+z = normal).

- ``ggx_d``: the normal distribution D(h) for roughness ``alpha``;
- ``smith_lambda``, ``smith_g1``, ``smith_g2``: Smith masking and height-correlated
  masking-shadowing;
- ``sample_vndf``: Heitz 2018, "Sampling the GGX Distribution of Visible Normals"
  (JCGT 7(4)): h is distributed as D_wi(h) = G1(wi) max(0, wi.h) D(h) / wi.z;
- ``vndf_reflect_pdf``: the solid-angle pdf of the reflected direction,
  G1(wi) D(h) / (4 wi.z);
- ``specular_albedo``: a small table of the directional albedo of the GGX lobe with
  Schlick's Fresnel, E(mu, alpha; F0) = F0 * A(mu, alpha) + B(mu, alpha), integrated
  over visible normals (``albedo_table``, shipped as ``ggx_albedo.npz``) and read
  linearly in mu and by Catmull-Rom in the roughness, so its roughness slope is smooth.
  The pbr BSDF uses it to scale its diffuse lobe so that the total albedo never exceeds
  1 (after Kulla & Conty 2017).

All functions expect wi.z > 0 (callers mirror two-sided shading onto the upper side).
``alpha`` is clamped to ``ALPHA_MIN`` so D stays finite in float32.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from torchpt.vector import dot

ALPHA_MIN = 1e-3


def ggx_d(h: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """D(h) (N,) for unit half vectors h (N, 3) and alpha (N,).

    Written as 1 / (pi a^2 ((hx^2 + hy^2) / a^2 + hz^2)^2), which stays accurate for tiny alpha.
    """
    a2 = alpha * alpha
    t = (h[:, 0] ** 2 + h[:, 1] ** 2) / a2 + h[:, 2] ** 2
    d = 1.0 / (math.pi * a2 * (t * t).clamp_min(1e-30))
    return torch.where(h[:, 2] > 0, d, 0.0)


def smith_lambda(w: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    z2 = (w[:, 2] ** 2).clamp_min(1e-30)
    tan2 = (w[:, 0] ** 2 + w[:, 1] ** 2) / z2
    return 0.5 * (torch.sqrt(1.0 + alpha * alpha * tan2) - 1.0)


def smith_g1(w: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    return 1.0 / (1.0 + smith_lambda(w, alpha))


def smith_g2(wi: torch.Tensor, wo: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """Height-correlated masking-shadowing."""
    return 1.0 / (1.0 + smith_lambda(wi, alpha) + smith_lambda(wo, alpha))


def sample_vndf(wi: torch.Tensor, alpha: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """A visible microfacet normal (N, 3) for wi (N, 3) with wi.z > 0; u (N, 2) uniform."""
    a = alpha[:, None]
    vh = torch.cat([wi[:, :2] * a, wi[:, 2:3]], dim=-1)
    vh = vh / vh.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    lensq = vh[:, 0] ** 2 + vh[:, 1] ** 2
    inv = torch.rsqrt(lensq.clamp_min(1e-30))
    has = lensq > 1e-14
    zero = torch.zeros_like(lensq)
    t1 = torch.stack([torch.where(has, -vh[:, 1] * inv, 1.0),
                      torch.where(has, vh[:, 0] * inv, zero), zero], dim=-1)
    t2 = torch.linalg.cross(vh, t1)
    r = u[:, 0].sqrt()
    phi = 2.0 * math.pi * u[:, 1]
    p1, p2 = r * torch.cos(phi), r * torch.sin(phi)
    s = 0.5 * (1.0 + vh[:, 2])
    p2 = (1.0 - s) * (1.0 - p1 * p1).clamp_min(0).sqrt() + s * p2
    p3 = (1.0 - p1 * p1 - p2 * p2).clamp_min(0).sqrt()
    nh = p1[:, None] * t1 + p2[:, None] * t2 + p3[:, None] * vh
    ne = torch.cat([nh[:, :2] * a, nh[:, 2:3].clamp_min(0)], dim=-1)
    return ne / ne.norm(dim=-1, keepdim=True).clamp_min(1e-30)


def reflect(w: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    return 2.0 * dot(w, h)[:, None] * h - w


def half_vector(wi: torch.Tensor, wo: torch.Tensor) -> torch.Tensor:
    h = wi + wo
    return h / h.norm(dim=-1, keepdim=True).clamp_min(1e-30)


def vndf_reflect_pdf(wi: torch.Tensor, h: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """Solid-angle pdf of wo = reflect(wi, h) for h from :func:`sample_vndf`."""
    p = smith_g1(wi, alpha) * ggx_d(h, alpha) / (4.0 * wi[:, 2].clamp_min(1e-30))
    return torch.where(dot(wi, h) > 0, p, 0.0)


def schlick_weight(cos: torch.Tensor) -> torch.Tensor:
    """(1 - cos)^5: Schlick's F = F0 + (1 - F0) * w."""
    return (1.0 - cos.clamp(0.0, 1.0)) ** 5


# ---- directional albedo table -----------------------------------------------------------------
LUT_SIZE = 32  # mu and roughness each sampled at LUT_SIZE points in [0, 1]
#: Visible-normal samples per table entry in the shipped table (ggx_albedo.npz).
LUT_SAMPLES = 16384
LUT_FILE = Path(__file__).with_name("ggx_albedo.npz")
_LUT: dict[tuple, tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]] = {}


def albedo_table(samples: int = LUT_SAMPLES, n: int = LUT_SIZE) -> tuple[torch.Tensor, torch.Tensor]:
    """(A, B), each (n, n) float64 over (mu, roughness): E = F0 A + B, integrated over
    ``samples`` visible normals per entry (a Fibonacci lattice, the same points for every
    entry). A square grid of strata puts its samples on rings that cross the horizon
    together as the roughness grows, which leaves steps in E along the roughness; the
    lattice's samples cross one at a time, so E and its slope are smooth, and the
    roughness gradient of the pbr lobe follows the slope. Rebuilding the shipped table:
    ``python -m torchpt.materials.ggx`` (about a minute)."""
    mu = torch.linspace(0, 1, n, dtype=torch.float64).clamp_min(1e-3)
    alpha = (torch.linspace(0, 1, n, dtype=torch.float64) ** 2).clamp_min(ALPHA_MIN)
    i = torch.arange(samples, dtype=torch.float64)
    u = torch.stack([(i + 0.5) / samples, torch.frac(i * (math.sqrt(5.0) - 1.0) / 2.0)], -1)
    A = torch.empty(n, n, dtype=torch.float64)
    B = torch.empty(n, n, dtype=torch.float64)
    for r in range(n):  # one roughness at a time bounds the temporaries to n * samples rows
        m = mu.repeat_interleave(samples)
        a = alpha[r].expand(m.shape[0])
        wi = torch.stack([(1 - m * m).clamp_min(0).sqrt(), torch.zeros_like(m), m], -1)
        h = sample_vndf(wi, a, u.repeat(n, 1))
        wo = reflect(wi, h)
        # weight of a VNDF sample with F = 1: G2 / G1.
        w = torch.where(wo[:, 2] > 0, smith_g2(wi, wo, a) / smith_g1(wi, a), 0.0)
        sw = schlick_weight((wi * h).sum(-1))
        A[:, r] = (w * (1 - sw)).reshape(n, samples).mean(-1)
        B[:, r] = (w * sw).reshape(n, samples).mean(-1)
    return A, B


def _averages(A: torch.Tensor, B: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Cosine-weighted averages over mu, E_avg = 2 int E(mu) mu dmu (trapezoid on the grid)."""
    n = A.shape[0]
    mu_g = torch.linspace(0, 1, n, dtype=A.dtype)
    wts = torch.full((n,), 1.0 / (n - 1), dtype=A.dtype)
    wts[0] = wts[-1] = 0.5 / (n - 1)
    return 2 * (A * (mu_g * wts)[:, None]).sum(0), 2 * (B * (mu_g * wts)[:, None]).sum(0)


def shipped_albedo_table() -> tuple[torch.Tensor, torch.Tensor]:
    """(A, B) of ``ggx_albedo.npz``, float64 (n, n) over (mu, roughness)."""
    with np.load(LUT_FILE) as f:
        return torch.from_numpy(f["A"]), torch.from_numpy(f["B"])


def _lut(device, dtype):
    key = (str(device), dtype)
    if key not in _LUT:
        A, B = shipped_albedo_table()
        _LUT[key] = tuple(x.to(device=device, dtype=dtype) for x in (A, B, *_averages(A, B)))
    return _LUT[key]


def _catmull_rom(t: torch.Tensor) -> torch.Tensor:
    """(N, 4) weights of the taps at -1, 0, 1, 2 for t in [0, 1]: C1, so the roughness
    derivative has no steps at the table's knots."""
    t2, t3 = t * t, t * t * t
    return 0.5 * torch.stack([-t + 2 * t2 - t3, 2 - 5 * t2 + 3 * t3, t + 4 * t2 - 3 * t3, t3 - t2], -1)


def _rough_taps(rough: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    y = rough.clamp(0, 1) * (n - 1)
    y0 = y.floor().long().clamp(max=n - 2)
    taps = (y0[:, None] + torch.arange(-1, 3, device=y.device)).clamp(0, n - 1)
    return taps, _catmull_rom(y - y0)


def _lerp2(table: torch.Tensor, mu: torch.Tensor, rough: torch.Tensor) -> torch.Tensor:
    """Linear in mu, Catmull-Rom in roughness."""
    n = table.shape[0]
    x = mu.clamp(0, 1) * (n - 1)
    x0 = x.floor().long().clamp(max=n - 2)
    fx = (x - x0)[:, None]
    taps, w = _rough_taps(rough, n)
    rows = table[x0[:, None], taps] * (1 - fx) + table[x0[:, None] + 1, taps] * fx
    return (rows * w).sum(-1)


def _lerp1(table: torch.Tensor, rough: torch.Tensor) -> torch.Tensor:
    taps, w = _rough_taps(rough, table.shape[0])
    return (table[taps] * w).sum(-1)


def specular_albedo(mu: torch.Tensor, rough: torch.Tensor, f0: torch.Tensor | float) -> torch.Tensor:
    """E(mu; F0) = F0 A + B (N,) or (N, 3) for scalar or RGB ``f0``; mu = cos(theta_i)."""
    A, B, _, _ = _lut(mu.device, mu.dtype)
    a, b = _lerp2(A, mu, rough), _lerp2(B, mu, rough)
    if isinstance(f0, torch.Tensor) and f0.ndim == 2:
        return f0 * a[:, None] + b[:, None]
    return f0 * a + b


def specular_albedo_avg(rough: torch.Tensor, f0: float) -> torch.Tensor:
    """Cosine-weighted hemispherical average of :func:`specular_albedo` (N,)."""
    _, _, A_avg, B_avg = _lut(rough.device, rough.dtype)
    return f0 * _lerp1(A_avg, rough) + _lerp1(B_avg, rough)


if __name__ == "__main__":
    A, B = albedo_table()
    np.savez_compressed(LUT_FILE, A=A.numpy(), B=B.numpy())
    print(f"wrote {LUT_FILE} ({LUT_SIZE}x{LUT_SIZE}, {LUT_SAMPLES} samples an entry)")
