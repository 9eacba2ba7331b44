"""A chi-square goodness-of-fit test of direction samplers against their pdf (after Mitsuba's chi2.py).

Directions are binned over (cos theta, phi) about an ``up`` axis; the expected count of
each bin is N times the pdf integrated over the bin by midpoint quadrature. Bins
expected to hold fewer than 5 samples are pooled. Samples the sampler marks invalid
(pdf 0) are dropped: the pdf integrates to less than 1 by exactly their share.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.stats import chi2 as chi2_dist


def _frame(d: torch.Tensor, up: int):
    """(cos theta, phi) of directions (N, 3) about axis ``up`` (2 = z, 1 = y)."""
    if up == 2:
        a, b = 0, 1
    elif up == 1:
        a, b = 2, 0
    return d[:, up], torch.atan2(d[:, b], d[:, a]) % (2 * math.pi)


def _dirs(cos_t: torch.Tensor, phi: torch.Tensor, up: int) -> torch.Tensor:
    s = (1 - cos_t * cos_t).clamp_min(0).sqrt()
    x, y = s * torch.cos(phi), s * torch.sin(phi)
    if up == 2:
        return torch.stack([x, y, cos_t], -1)
    return torch.stack([y, cos_t, x], -1)  # up = y: a = z, b = x


def chi2_test(sample_fn, pdf_fn, n: int = 200_000, res=(16, 32), sub: int = 8, up: int = 2,
              seed: int = 0) -> tuple[float, float]:
    """Returns (p-value, integral of the pdf). ``sample_fn(u (n, 2|3))`` -> (dirs, pdf);
    ``pdf_fn(dirs)`` -> pdf."""
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(n, 3, generator=g, dtype=torch.float64)
    d, p = sample_fn(u)
    keep = p > 0
    d = d[keep]
    ct, ph = _frame(d, up)
    nt, nphi = res
    it = ((ct + 1) / 2 * nt).floor().long().clamp(0, nt - 1)
    ip = (ph / (2 * math.pi) * nphi).floor().long().clamp(0, nphi - 1)
    obs = torch.bincount(it * nphi + ip, minlength=nt * nphi).double().numpy()
    # Expected: midpoint quadrature of the pdf in (cos theta, phi), d(omega) = d(cos) d(phi).
    k = torch.arange(nt * sub, dtype=torch.float64)
    cts = -1 + (k + 0.5) * 2 / (nt * sub)
    phs = (torch.arange(nphi * sub, dtype=torch.float64) + 0.5) * 2 * math.pi / (nphi * sub)
    C, P = torch.meshgrid(cts, phs, indexing="ij")
    dq = _dirs(C.reshape(-1), P.reshape(-1), up)
    pq = pdf_fn(dq).reshape(nt * sub, nphi * sub).double()
    cell = (2 / (nt * sub)) * (2 * math.pi / (nphi * sub))
    exp_bins = (pq.reshape(nt, sub, nphi, sub).sum((1, 3)) * cell).numpy().reshape(-1)
    integral = float(exp_bins.sum())
    return chi2_pvalue(obs, exp_bins * n), integral


def chi2_pvalue(obs: np.ndarray, exp: np.ndarray) -> float:
    """p-value of observed vs expected bin counts, pooling bins expected below 5."""
    order = np.argsort(exp)
    chi, dof, pool_o, pool_e = 0.0, 0, 0.0, 0.0
    for i in order:
        if exp[i] < 5:
            pool_o += obs[i]
            pool_e += exp[i]
            if pool_e >= 5:
                chi += (pool_o - pool_e) ** 2 / pool_e
                dof += 1
                pool_o = pool_e = 0.0
        else:
            chi += (obs[i] - exp[i]) ** 2 / exp[i]
            dof += 1
    if pool_e > 0:
        chi += (pool_o - pool_e) ** 2 / pool_e
        dof += 1
    return float(chi2_dist.sf(chi, max(dof - 1, 1)))
