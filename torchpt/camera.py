"""The camera (pinhole or thin lens) and its ray generation, with stochastic anti-aliasing.

Row 0 of the image is the top (towards ``up``), column 0 the left as seen from the
camera; camera right = normalise(cross(view, up)).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Any

import torch

from torchpt.sampling import SampleStream, concentric_disk


def _vec3(value: Any, name: str) -> tuple[float, float, float]:
    """``value`` as 3 finite floats, or a ValueError naming the camera argument ``name``."""
    try:
        if isinstance(value, (str, bytes)):
            raise TypeError
        out = tuple(float(x) for x in value)
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(f"camera {name} must be 3 finite numbers, got {value!r}") from None
    if len(out) != 3 or not all(math.isfinite(x) for x in out):
        raise ValueError(f"camera {name} must be 3 finite numbers, got {value!r}")
    return out


def _scalar(value: Any, name: str) -> float:
    """``value`` as one finite float, or a ValueError naming the camera argument ``name``."""
    try:
        if isinstance(value, (str, bytes, bool)):
            raise TypeError
        out = float(value)
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(f"camera {name} must be a finite number, got {value!r}") from None
    if not math.isfinite(out):
        raise ValueError(f"camera {name} must be a finite number, got {value!r}")
    return out


@dataclass
class Camera:
    """Pinhole or thin-lens camera.

    ``fov_y`` is the full vertical field of view in degrees (the ``.txt`` loader
    converts its FOVY quirk: ``fov_y = 2 * FOVY``). ``aperture`` is the lens radius
    (0 = pinhole). ``focal_distance`` is measured along the view direction; ``None``
    means the distance from ``eye`` to ``lookat``.

    ``pose`` (3, 4) ``[R | t]`` or None (the identity): a differentiable offset of the
    camera, ``Scene.parameters()["camera.pose"]``. Rays are turned by R about the eye
    and the eye is moved by t: origin' = eye + t + R (origin - eye), direction' =
    normalise(R direction).
    """

    eye: tuple[float, float, float] = (0.0, 5.0, 10.5)
    lookat: tuple[float, float, float] = (0.0, 5.0, 0.0)
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    fov_y: float = 90.0
    width: int = 256
    height: int = 256
    aperture: float = 0.0
    focal_distance: float | None = None
    pose: torch.Tensor | None = None

    def __post_init__(self) -> None:
        if self.pose is not None:
            if not isinstance(self.pose, torch.Tensor) or tuple(self.pose.shape) != (3, 4):
                shape = tuple(self.pose.shape) if isinstance(self.pose, torch.Tensor) else type(self.pose).__name__
                raise ValueError(f"camera pose must be a (3, 4) tensor [R | t], got {shape}")
            if not bool(torch.isfinite(self.pose.detach()).all()):
                raise ValueError("camera pose must be finite")
        self.eye = _vec3(self.eye, "eye")
        self.lookat = _vec3(self.lookat, "lookat")
        self.up = _vec3(self.up, "up")
        view = [l - e for l, e in zip(self.lookat, self.eye)]
        if math.sqrt(sum(v * v for v in view)) == 0.0:
            raise ValueError("camera eye and lookat coincide")
        cross = [view[1] * self.up[2] - view[2] * self.up[1],
                 view[2] * self.up[0] - view[0] * self.up[2],
                 view[0] * self.up[1] - view[1] * self.up[0]]
        if math.sqrt(sum(c * c for c in cross)) < 1e-12:
            raise ValueError("camera up is parallel to the view direction (or zero)")
        self.fov_y = _scalar(self.fov_y, "fov_y")
        if not 0.0 < self.fov_y < 180.0:
            raise ValueError(f"vertical field of view must lie in (0, 180) degrees, got {self.fov_y}")
        for key in ("width", "height"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not value >= 1:
                raise ValueError(f"camera {key} must be a positive int, got {value!r}")
            setattr(self, key, int(value))
        self.aperture = _scalar(self.aperture, "aperture")
        if not self.aperture >= 0:
            raise ValueError(f"aperture must be >= 0, got {self.aperture}")
        if self.focal_distance is not None:
            self.focal_distance = _scalar(self.focal_distance, "focal_distance")
            if not self.focal_distance > 0:
                raise ValueError(f"focal distance must be > 0, got {self.focal_distance}")

    @property
    def focus(self) -> float:
        if self.focal_distance is not None:
            return float(self.focal_distance)
        return math.dist(self.eye, self.lookat)



def camera_frame(cam: Camera, device, dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Unit view, right and up vectors (each (3,)), up orthonormalised against view."""
    eye = torch.tensor(cam.eye, dtype=torch.float64)
    view = torch.tensor(cam.lookat, dtype=torch.float64) - eye
    view = view / view.norm()
    right = torch.linalg.cross(view, torch.tensor(cam.up, dtype=torch.float64))
    right = right / right.norm()
    up = torch.linalg.cross(right, view)
    return tuple(v.to(device=device, dtype=dtype) for v in (view, right, up))


def camera_constants(cam: Camera, device, dtype=torch.float32) -> tuple[torch.Tensor, ...]:
    """(view, right, up, eye), each (3,) on ``device``: what :func:`generate_rays` reads of
    the camera's placement. Made once and handed back to it, a batch copies nothing from
    the host (which a CUDA graph could not replay)."""
    view, right, up = camera_frame(cam, device, dtype)
    return view, right, up, torch.tensor(cam.eye, device=device, dtype=dtype)


def camera_layout(cam: Camera) -> tuple:
    """What :func:`generate_rays` reads of ``cam`` besides its placement (eye, lookat,
    up): image size, field of view, lens, and the pose tensor by storage and version
    counter (an in-place edit of it is seen)."""
    pose = None if cam.pose is None else (cam.pose.data_ptr(), cam.pose._version)
    focus = cam.focus if cam.aperture > 0 else None  # the eye-lookat distance, by default
    return (cam.width, cam.height, cam.fov_y, cam.aperture, focus, pose)


class CameraConstants:
    """:func:`camera_constants` of a camera, kept in one place on ``device``: a new
    placement of a camera of the same :func:`camera_layout` is written into the same
    tensors, so that what reads them in place (a CUDA graph of a batch) traces from the
    moved camera. ``rebuilt`` counts the times they were made anew (a new layout)."""

    def __init__(self, device, dtype) -> None:
        self.device, self.dtype = device, dtype
        self.rebuilt = 0
        self._key: tuple | None = None
        self._tensors: tuple[torch.Tensor, ...] = ()

    def of(self, cam: Camera) -> tuple[torch.Tensor, ...]:
        """(view, right, up, eye) of ``cam``, each (3,)."""
        layout, placement = camera_layout(cam), (cam.eye, cam.lookat, cam.up)
        if self._key is None or self._key[0] != layout:
            self._tensors = camera_constants(cam, self.device, self.dtype)
            self.rebuilt += 1
        elif self._key[1] != placement:
            for t, new in zip(self._tensors, camera_constants(cam, self.device, self.dtype)):
                t.copy_(new)
        self._key = (layout, placement)
        return self._tensors


def generate_rays(cam: Camera, pixel: torch.Tensor, rng: SampleStream, *, antialias: bool = True,
                  dtype: torch.dtype = torch.float32, constants: tuple[torch.Tensor, ...] | None = None
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """Primary rays for flat pixel indices ``pixel`` (N,).

    Returns origin (N, 3) and unit direction (N, 3). Uses random dimensions 0-1
    (pixel jitter) and 2-3 (lens) of bounce 0. The thin lens focuses on the plane at
    ``cam.focus`` along the view direction. ``constants``: :func:`camera_constants` of
    ``cam`` (made here when None).
    """
    device = pixel.device
    view, right, up, eye = constants if constants is not None else camera_constants(cam, device, dtype)
    W, H = cam.width, cam.height
    row = torch.div(pixel, W, rounding_mode="floor").to(dtype)
    col = (pixel % W).to(dtype)
    use_lens = cam.aperture > 0
    u = rng.uniform(0, 4 if use_lens else 2, dtype)
    if antialias:
        x, y = col + u[:, 0], row + u[:, 1]
    else:
        x, y = col + 0.5, row + 0.5
    tan_y = math.tan(math.radians(cam.fov_y) / 2.0)
    tan_x = tan_y * W / H
    sx = (2.0 * x / W - 1.0) * tan_x
    sy = (1.0 - 2.0 * y / H) * tan_y
    d = view + sx[:, None] * right + sy[:, None] * up
    eye = eye.expand_as(d)
    if not use_lens:
        origin = eye.contiguous()
    else:
        # Points on the focal plane stay sharp: aim from a lens point through them.
        focus_point = eye + d * cam.focus  # d has unit component along view
        lens = concentric_disk(u[:, 2:4]) * cam.aperture
        origin = eye + lens[:, :1] * right + lens[:, 1:2] * up
        d = focus_point - origin
    if cam.pose is not None:
        pose = cam.pose.to(device=device, dtype=dtype)
        R, t = pose[:, :3], pose[:, 3]
        origin = eye + t + (origin - eye) @ R.T
        d = d @ R.T
    return origin, d / d.norm(dim=-1, keepdim=True)
