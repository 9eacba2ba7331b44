"""The environment: radiance arriving from infinitely far away, for rays that leave the scene.

An :class:`Environment` is either a constant colour or an equirectangular (lat-long)
image. Orientation (+Y up, right-handed):

- a direction d = (x, y, z) has polar angle theta = acos(y) from +Y and azimuth
  phi = atan2(x, -z);
- image column: u = 0.5 + phi / (2 pi), so the image centre (u = 0.5) lies towards
  -Z (what the default camera, looking down -Z, sees straight ahead), +X at u = 0.75
  and +Z at the left/right seam (u = 0 / 1);
- image row: v = theta / pi from the top row (v = 0 is +Y, the zenith) down to the
  bottom row (v = 1 is -Y).

The image is looked up bilinearly (wrapping in u, clamping in v) and scaled by
``scale``. For next-event estimation it is importance-sampled by luminance:
a 2-D piecewise-constant distribution over the pixels, each pixel's weight being its
luminance times sin(theta) at its centre (the solid angle it covers), sampled by a
marginal CDF over rows and conditional CDFs over columns. The density in solid angle
is pdf_uv(u, v) / (2 pi^2 sin theta). A constant environment is sampled uniformly
over the sphere (pdf 1 / (4 pi)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from torchpt.materials.registry import MAX_RADIANCE, too_bright
from torchpt.textures import ImageValueError, bilinear, check_image

#: A tiny floor on each pixel's weight, relative to the mean, so that bilinear
#: filtering into a black pixel next to a bright one never meets a zero pdf.
PDF_FLOOR = 1e-3


def _luminance(rgb: torch.Tensor) -> torch.Tensor:
    return rgb[..., 0] * 0.2126 + rgb[..., 1] * 0.7152 + rgb[..., 2] * 0.0722


def direction_to_uv(d: torch.Tensor) -> torch.Tensor:
    """Unit directions (N, 3) -> (N, 2) image coordinates (u right, v down from the top row)."""
    u = 0.5 + torch.atan2(d[:, 0], -d[:, 2]) / (2 * math.pi)
    v = torch.acos(d[:, 1].clamp(-1, 1)) / math.pi
    return torch.stack([u, v], -1)


def uv_to_direction(uv: torch.Tensor) -> torch.Tensor:
    phi = (uv[:, 0] - 0.5) * 2 * math.pi
    theta = uv[:, 1] * math.pi
    s = torch.sin(theta)
    return torch.stack([s * torch.sin(phi), torch.cos(theta), -s * torch.cos(phi)], -1)


@dataclass
class Environment:
    """Constant colour (``image`` is None) or lat-long ``image`` (H, W, 3) × ``scale``.

    Build with :meth:`constant` or :meth:`from_image` (which rejects an empty image,
    a channel count other than 3 and NaN, inf or negative pixels); the sampling tables
    (``row_cdf`` (H+1,), ``col_cdf`` (H, W+1), ``pixel_pdf`` (H, W) in uv measure)
    are computed there.
    """

    color: torch.Tensor                 # (3,) constant radiance, or the image's scale
    image: torch.Tensor | None = None   # (H, W, 3) linear
    row_cdf: torch.Tensor | None = None
    col_cdf: torch.Tensor | None = None
    pixel_pdf: torch.Tensor | None = None
    source: str = ""

    @classmethod
    def constant(cls, color) -> "Environment":
        c = torch.as_tensor(color, dtype=torch.float32).reshape(-1)
        c = c.expand(3).clone() if c.numel() == 1 else c
        if c.numel() != 3 or not bool(torch.isfinite(c).all()) or bool((c < 0).any()):
            raise ValueError(f"environment colour must be 3 finite values >= 0, got {c.tolist()}")
        if bool((c > MAX_RADIANCE).any()):
            raise ValueError(too_bright(f"environment colour ({', '.join(f'{x:g}' for x in c.tolist())})"))
        return cls(color=c)

    @classmethod
    def from_image(cls, image: torch.Tensor, scale=1.0, source: str = "") -> "Environment":
        # At least 1x1, 3 channels, finite and >= 0 (radiance), checked here rather than
        # failing (or silently turning black) at render time.
        img = torch.as_tensor(check_image(image, f"environment image {source}".rstrip(), srgb=True),
                              dtype=torch.float32)
        H, W = img.shape[0], img.shape[1]
        c = cls.constant(scale).color
        peak = float((img.detach().amax((0, 1)).double() * c.double()).max())
        if not peak <= MAX_RADIANCE:
            raise ImageValueError(too_bright(f"{f'environment image {source}'.rstrip()}: its brightest texel "
                                             f"times the scale is {peak:g}"))
        theta = (torch.arange(H, dtype=torch.float64) + 0.5) / H * math.pi
        w = _luminance(img.double() * c.double()) * torch.sin(theta)[:, None]
        w = w + PDF_FLOOR * w.mean().clamp_min(1e-30) + 1e-30  # (H, W), > 0 everywhere
        row = w.sum(1)
        row_cdf = torch.cat([torch.zeros(1, dtype=torch.float64), torch.cumsum(row, 0)])
        total = row_cdf[-1]
        col_cdf = torch.cat([torch.zeros(H, 1, dtype=torch.float64), torch.cumsum(w, 1)], 1)
        col_cdf = col_cdf / col_cdf[:, -1:]
        pixel_pdf = w / total * (H * W)  # density in (u, v) in [0, 1]^2
        return cls(color=c, image=img, row_cdf=(row_cdf / total).float(), col_cdf=col_cdf.float(),
                   pixel_pdf=pixel_pdf.float(), source=source)

    # ------------------------------------------------------------------------------------------
    @property
    def is_constant(self) -> bool:
        return self.image is None

    def mean_luminance(self) -> float:
        if self.image is None:
            return float(_luminance(self.color.detach()))
        H = self.image.shape[0]
        theta = (torch.arange(H, dtype=self.image.dtype, device=self.image.device) + 0.5) / H * math.pi
        s = torch.sin(theta)[:, None]
        lum = _luminance(self.image.detach() * self.color.detach())
        return float((lum * s).sum() / (s.sum() * self.image.shape[1]))

    def eval(self, direction: torch.Tensor) -> torch.Tensor:
        """Radiance (N, 3) arriving along -direction, i.e. seen looking along ``direction`` (N, 3)."""
        n = direction.shape[0]
        if self.image is None:
            return self.color.to(direction.dtype).expand(n, 3)
        uv = direction_to_uv(direction)
        # textures.bilinear uses the OBJ convention (v up); the lat-long v runs down.
        img_uv = torch.stack([uv[:, 0], 1.0 - uv[:, 1]], -1)
        H = self.image.shape[0]
        # wrap in u; clamp in v by keeping v within the centres of the first and last rows
        half = 0.5 / H
        img_uv = torch.stack([img_uv[:, 0], img_uv[:, 1].clamp(half, 1 - half)], -1)
        return bilinear(self.image, img_uv, "wrap") * self.color.to(self.image.dtype)

    def sample(self, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Directions (N, 3) and their solid-angle pdf (N,) from uniforms ``u`` (N, 2)."""
        if self.image is None:
            z = 1.0 - 2.0 * u[:, 0]
            r = (1.0 - z * z).clamp_min(0).sqrt()
            phi = 2 * math.pi * u[:, 1]
            d = torch.stack([r * torch.cos(phi), z, r * torch.sin(phi)], -1)
            return d, torch.full_like(z, 1.0 / (4 * math.pi))
        H, W = self.pixel_pdf.shape
        u0 = u[:, 0].contiguous().to(self.row_cdf.dtype)
        row = (torch.searchsorted(self.row_cdf, u0, right=True) - 1).clamp(0, H - 1)
        lo, hi = self.row_cdf[row], self.row_cdf[row + 1]
        fv = ((u0 - lo) / (hi - lo).clamp_min(1e-30)).clamp(0, 1)
        cdf = self.col_cdf[row]  # (N, W+1)
        u1 = u[:, 1].to(cdf.dtype)[:, None]
        col = ((cdf <= u1).sum(1) - 1).clamp(0, W - 1)
        clo, chi = cdf.gather(1, col[:, None])[:, 0], cdf.gather(1, (col + 1)[:, None])[:, 0]
        fu = ((u1[:, 0] - clo) / (chi - clo).clamp_min(1e-30)).clamp(0, 1)
        uv = torch.stack([(col.to(u.dtype) + fu.to(u.dtype)) / W, (row.to(u.dtype) + fv.to(u.dtype)) / H], -1)
        d = uv_to_direction(uv)
        return d, self._pdf_uv(uv)

    def pdf(self, direction: torch.Tensor) -> torch.Tensor:
        """Solid-angle density (N,) with which :meth:`sample` returns ``direction``."""
        if self.image is None:
            return torch.full_like(direction[:, 0], 1.0 / (4 * math.pi))
        return self._pdf_uv(direction_to_uv(direction))

    def _pdf_uv(self, uv: torch.Tensor) -> torch.Tensor:
        H, W = self.pixel_pdf.shape
        col = (uv[:, 0] * W).floor().long().clamp(0, W - 1)
        row = (uv[:, 1] * H).floor().long().clamp(0, H - 1)
        p = self.pixel_pdf[row, col].to(uv.dtype)
        sin_t = torch.sin(uv[:, 1] * math.pi)
        out = p / (2 * math.pi * math.pi * sin_t.clamp_min(1e-12))
        return torch.where(sin_t > 1e-7, out, 0.0)
