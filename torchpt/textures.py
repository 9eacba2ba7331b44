"""Image textures: loading, on-device storage and bilinear lookup.

A :class:`TextureSet` holds every texture of a scene as a list of (H, W, 3) float
tensors (linear values). :meth:`TextureSet.lookup` takes per-ray texture ids and
UVs and returns bilinear-filtered texels; it is differentiable with respect to the
texels (the bilinear weights are constants), so a texture can be optimised.

UV convention (OBJ): u runs left to right, v runs bottom to top, so ``v = 0`` is
the *bottom* row of the image and ``(0, 0)`` is the bottom-left corner. Texel
centres sit at ``((i + 0.5) / W, 1 - (j + 0.5) / H)`` for column i, row j (row 0
is the top row of the file). glTF's UVs (v = 0 at the top) map onto this with
``v -> 1 - v`` at load.

Colour handling at load (:func:`load_texture`):

- 8-bit (integer) images holding colours (base colour, emission, background) are
  sRGB-decoded to linear;
- data maps (normal, roughness/metallic) are used as stored (linear);
- floating-point files (EXR, HDR) are read as linear floats in every case.

Tensors and arrays handed over in code follow the same rule by dtype (:func:`check_image`):
uint8 is an 8-bit encoded image (divided by 255, and sRGB-decoded in colour slots),
any other dtype holds linear values.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field

import numpy as np
import torch

from torchpt.errors import ShapeError, TorchptError
from torchpt.tonemap import srgb_to_linear
from torchpt.vector import dot

WRAP, CLAMP = "wrap", "clamp"
MODES = (WRAP, CLAMP)

#: Texture slots a material may have; data slots are not sRGB-decoded.
SLOTS = ("base_color", "normal", "roughness_metallic", "emission")
DATA_SLOTS = ("normal", "roughness_metallic")


def to_rgb(arr: np.ndarray) -> np.ndarray:
    """(H, W, C) -> (H, W, 3): grey is repeated, alpha (4th channel) dropped, 2 channels padded."""
    c = arr.shape[2]
    if c == 1:
        return np.repeat(arr, 3, axis=2)
    if c == 2:
        return np.concatenate([arr, np.zeros_like(arr[:, :, :1])], axis=2)
    return arr[:, :, :3]


def load_texture(path: str | os.PathLike | bytes, srgb: bool = True, limits=None) -> tuple[torch.Tensor, bool]:
    """Read an image file (or the bytes of an encoded image) as an (H, W, 3) float32 linear tensor.

    ``srgb``: decode 8-bit images from sRGB (colour maps); ignored for float files.
    ``limits``: a :class:`~torchpt.limits.Limits` (its ``max_texture_pixels``, checked from
    the file's header). Returns (tensor, is_float_file).
    """
    from torchpt.io.images import read_image_info

    arr, is_float = read_image_info(path, limits)
    t = torch.from_numpy(np.ascontiguousarray(to_rgb(arr))).float()
    if srgb and not is_float:
        t = srgb_to_linear(t)
    return t, is_float


def bilinear(image: torch.Tensor, uv: torch.Tensor, mode: str = WRAP) -> torch.Tensor:
    """Bilinear lookup of ``image`` (H, W, C) at ``uv`` (N, 2) (OBJ convention, see module doc).

    ``wrap`` repeats the image (u and v taken modulo 1), ``clamp`` repeats the edge
    texels. Differentiable in ``image``. Returns (N, C).
    """
    if mode not in MODES:
        raise ValueError(f"texture mode must be one of {MODES}, got {mode!r}")
    H, W = image.shape[0], image.shape[1]
    uv = torch.nan_to_num(uv.to(image.dtype), nan=0.0, posinf=0.0, neginf=0.0)
    x = uv[:, 0] * W - 0.5
    y = (1.0 - uv[:, 1]) * H - 0.5
    x0f, y0f = torch.floor(x), torch.floor(y)
    fx, fy = (x - x0f)[:, None], (y - y0f)[:, None]
    x0, y0 = x0f.long(), y0f.long()
    x1, y1 = x0 + 1, y0 + 1
    if mode == WRAP:
        x0, x1, y0, y1 = x0 % W, x1 % W, y0 % H, y1 % H
    else:
        x0, x1 = x0.clamp(0, W - 1), x1.clamp(0, W - 1)
        y0, y1 = y0.clamp(0, H - 1), y1.clamp(0, H - 1)
    flat = image.reshape(H * W, -1)
    t00, t01 = flat[y0 * W + x0], flat[y0 * W + x1]
    t10, t11 = flat[y1 * W + x0], flat[y1 * W + x1]
    return (t00 * (1 - fx) + t01 * fx) * (1 - fy) + (t10 * (1 - fx) + t11 * fx) * fy


class ImageValueError(TorchptError, ValueError):
    """An image (texture or environment) holds values it may not: NaN, inf or negative, or
    (lighting the scene) radiance past MAX_RADIANCE."""


def check_image(image, what: str, channels: int = 3, srgb: bool = False) -> torch.Tensor:
    """``image`` as a float tensor of shape (H, W, ``channels``), H, W >= 1, with finite values
    (negative ones clamped to 0, with a warning); otherwise a :class:`~torchpt.errors.ShapeError` (shape, dtype) or an
    :class:`ImageValueError` (values), both ValueErrors, naming ``what`` and the shape or
    the offending values.

    A uint8 tensor or array is an 8-bit encoded image, as an 8-bit file would be: its
    values are divided by 255 and, with ``srgb`` (colour slots), decoded from sRGB.
    Every other dtype holds linear values and is used as it is.

    Values above 1 are allowed (float textures and HDR images may hold them). Negative
    values are clamped to 0 with a warning. Otherwise the check only reads the values, so
    a tensor that requires grad stays the same leaf.
    """
    if not isinstance(image, torch.Tensor):
        try:
            image = torch.as_tensor(np.ascontiguousarray(image) if isinstance(image, np.ndarray) else image)
            if not (image.is_floating_point() or image.dtype == torch.uint8):
                image = image.to(torch.float32)
        except (TypeError, ValueError, RuntimeError):
            raise ShapeError(f"{what}: expected an (H, W, {channels}) image, got {type(image).__name__}") from None
    if image.ndim != 3 or image.shape[2] != channels or image.shape[0] < 1 or image.shape[1] < 1:
        raise ShapeError(f"{what}: expected an (H, W, {channels}) image with H, W >= 1, got shape {tuple(image.shape)}")
    if not (image.is_floating_point() or image.dtype in (torch.uint8, torch.int16, torch.int32, torch.int64)):
        raise ShapeError(f"{what}: expected real values, got dtype {image.dtype}")
    if image.dtype == torch.uint8:
        image = image.to(torch.float32) / 255.0
        return srgb_to_linear(image) if srgb else image
    with torch.no_grad():
        finite = torch.isfinite(image)
        if not bool(finite.all()):
            bad = int((~finite).sum())
            raise ImageValueError(f"{what}: {bad} non-finite value(s) (NaN or inf), e.g. {image[~finite][0].item()}")
        negative = image < 0
        if bool(negative.any()):
            # Renderers' negative-lobe reconstruction filters (Mitchell, Lanczos) leave
            # small negative pixels in real EXR files; they carry no light, so they go to 0.
            warnings.warn(f"{what}: {int(negative.sum())} negative value(s) (minimum {float(image.min()):g}) "
                          "clamped to 0", stacklevel=3)
    return image.clamp_min(0) if bool(negative.any()) else image


#: The largest texel value each slot takes, as the scalar it stands for: base colour,
#: roughness and metallic are reflectances or fractions in [0, 1], a normal map encodes
#: directions in [0, 1]. (Emission is bounded by MAX_RADIANCE with the material's own
#: emission, where the texture is set.)
SLOT_MAX = {"base_color": 1.0, "normal": 1.0, "roughness_metallic": 1.0}


def clamp_to_slot(image: torch.Tensor, slot: str, what: str) -> torch.Tensor:
    """``image`` with texels above ``SLOT_MAX[slot]`` clamped to it, with one warning naming
    ``what`` (a float file may hold any value: a base colour of 1e38 would overflow the
    film). Slots without a bound, and images within it, come back unchanged."""
    top = SLOT_MAX.get(slot)
    if top is None:
        return image
    with torch.no_grad():
        over = image > top
        if not bool(over.any()):
            return image
        peak = float(image.max())
    warnings.warn(f"{what}: {int(over.sum())} texel value(s) above {top:g} (at most {peak:g}) clamped to {top:g}: "
                  f"a {slot} texture holds values in [0, {top:g}], as the material's own value does", stacklevel=3)
    return image.clamp_max(top)


@dataclass
class TextureSet:
    """The scene's textures: ``images[i]`` is texture id i, an (H_i, W_i, 3) tensor.

    ``paths[i]`` names its source (for messages); ``modes[i]`` is ``wrap`` or
    ``clamp``; ``is_float[i]`` tells whether it came from a float file (EXR/HDR).
    """

    images: list[torch.Tensor] = field(default_factory=list)
    paths: list[str] = field(default_factory=list)
    modes: list[str] = field(default_factory=list)
    is_float: list[bool] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.images)

    def add(self, image: torch.Tensor, path: str = "", mode: str = WRAP, is_float: bool = True) -> int:
        """Append an (H, W, 3) image; returns its texture id."""
        if image.ndim != 3 or image.shape[2] != 3 or image.shape[0] < 1 or image.shape[1] < 1:
            raise ValueError(f"texture {path or len(self.images)}: expected (H, W, 3) with H, W >= 1, "
                             f"got {tuple(image.shape)}")
        if mode not in MODES:
            raise ValueError(f"texture mode must be one of {MODES}, got {mode!r}")
        self.images.append(image)
        self.paths.append(str(path))
        self.modes.append(mode)
        self.is_float.append(bool(is_float))
        return len(self.images) - 1

    def to(self, device, dtype: torch.dtype = torch.float32) -> "TextureSet":
        return TextureSet([im.to(device=device, dtype=dtype) for im in self.images], list(self.paths),
                          list(self.modes), list(self.is_float))

    def lookup(self, tex_id: torch.Tensor, uv: torch.Tensor, default: torch.Tensor | float = 1.0,
               mode: str | None = None, masked: bool = False) -> torch.Tensor:
        """Texels (N, 3) for ``tex_id`` (N,) int64 and ``uv`` (N, 2); rows with id -1 get ``default``
        (a number, or a (3,) tensor on ``uv``'s device).

        One vectorised bilinear lookup per texture present (a loop over the few
        textures, never over rays). ``mode`` overrides each texture's own mode.
        ``masked``: each texture looks up every row and a mask picks its rows (the same
        values; no host sync, so a CUDA graph can hold it) instead of gathering them.
        """
        n = tex_id.shape[0]
        dtype = self.images[0].dtype if self.images else uv.dtype
        if isinstance(default, torch.Tensor):
            out = default.to(dtype).expand(n, 3).clone()
        else:  # made on the device: no copy from the host
            out = torch.full((n, 3), float(default), dtype=dtype, device=uv.device)
        for i, image in enumerate(self.images):
            if masked:
                mine = tex_id == i
                vals = bilinear(image, torch.where(mine[:, None], uv, 0.0), mode or self.modes[i])
                out = torch.where(mine[:, None], vals.to(out.dtype), out)
                continue
            idx = (tex_id == i).nonzero().squeeze(1)
            if idx.numel() == 0:
                continue
            vals = bilinear(image, uv[idx], mode or self.modes[i])
            out = out.index_copy(0, idx, vals.to(out.dtype))
        return out


# ---- normal mapping -----------------------------------------------------------------------------
#: Decoded normal-map components this close to 0 count as exactly 0, so an 8-bit flat
#: map (128, 128, 255) is the identity just like a float (0.5, 0.5, 1.0) one.
NORMAL_SNAP = 1.5 / 255.0
#: Mapped normals are kept at least this far (cosine) above the geometric horizon.
HORIZON_COS = 0.01


def apply_normal_map(n: torch.Tensor, ng: torch.Tensor, tangent: torch.Tensor, texel: torch.Tensor) -> torch.Tensor:
    """Perturb shading normals ``n`` (N, 3) by tangent-space normal-map ``texel`` (N, 3) in [0, 1].

    OpenGL convention: m = 2 * texel - 1 gives (x along the tangent T = dP/du,
    y along the bitangent B = dP/dv (up in the image), z along n). ``tangent`` (N, 4)
    is (T, sign) with B = sign * cross(n, T); T is first made orthogonal to n (where it
    vanishes, any orthogonal direction is used). A flat texel (0.5, 0.5, 1) returns
    ``n`` exactly.

    Leak fix: a mapped normal that falls below the horizon of the geometric normal
    ``ng`` (outward, like n) is pushed back along ng until its cosine with ng is
    :data:`HORIZON_COS`; the integrator also zeroes any sample whose side disagrees
    with the true surface.
    """
    from torchpt.sampling import orthonormal_basis

    m = 2.0 * texel - 1.0
    m = torch.where(m.abs() < NORMAL_SNAP, 0.0, m)
    t = tangent[:, :3]
    t = t - n * dot(n, t)[:, None]
    tl = t.norm(dim=-1, keepdim=True)
    fb, _ = orthonormal_basis(n)
    t = torch.where(tl > 1e-6, t / tl.clamp_min(1e-30), fb)
    b = tangent[:, 3:4] * torch.linalg.cross(n, t)
    p = m[:, 0:1] * t + m[:, 1:2] * b + m[:, 2:3] * n
    p = p / p.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    c = dot(p, ng)[:, None]
    fixed = p + (HORIZON_COS - c) * ng
    fixed = fixed / fixed.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    p = torch.where(c < HORIZON_COS, fixed, p)
    flat = (m[:, 0] == 0) & (m[:, 1] == 0) & (m[:, 2] > 0)
    return torch.where(flat[:, None], n, p)


def height_to_normal(height: torch.Tensor, scale: float = 1.0, mode: str = WRAP) -> torch.Tensor:
    """A tangent-space normal map (H, W, 3) in [0, 1] from a height map ``height`` (H, W).

    For meshes whose material has a bump (height) map only (OBJ ``map_bump``). Central
    differences per texel, n = normalise(-scale dh/dx, -scale dh/dy, 1), with x to the
    right (+u) and y up (+v, towards row 0), the OpenGL convention of
    :func:`apply_normal_map`. The slope is per texel, as in the usual height-to-normal
    tools, so the result depends on the texture's resolution (a true bump map would
    scale it by the surface's dP/du). ``mode`` ``wrap`` differences across the edges,
    ``clamp`` repeats the edge texels. A flat height map gives (0.5, 0.5, 1) exactly.
    """
    if mode not in MODES:
        raise ValueError(f"texture mode must be one of {MODES}, got {mode!r}")
    h = torch.nn.functional.pad(height[None, None].float(), (1, 1, 1, 1),
                                mode="circular" if mode == WRAP else "replicate")[0, 0]
    dx = 0.5 * (h[1:-1, 2:] - h[1:-1, :-2])
    dy = 0.5 * (h[:-2, 1:-1] - h[2:, 1:-1])  # the row above minus the row below: +v
    n = torch.stack([-scale * dx, -scale * dy, torch.ones_like(dx)], dim=-1)
    return 0.5 * n / n.norm(dim=-1, keepdim=True) + 0.5
