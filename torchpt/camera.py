"""Camera ray generation: pinhole and thin lens, with stochastic anti-aliasing.

Row 0 of the image is the top (towards ``up``), column 0 the left as seen from the
camera; camera right = normalise(cross(view, up)).
"""

from __future__ import annotations

import math

import torch

from torchpt.sampling import SampleStream, concentric_disk
from torchpt.scene import Camera


def camera_frame(cam: Camera, device, dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Unit view, right and up vectors (each (3,)), up orthonormalised against view."""
    eye = torch.tensor(cam.eye, dtype=torch.float64)
    view = torch.tensor(cam.lookat, dtype=torch.float64) - eye
    view = view / view.norm()
    right = torch.linalg.cross(view, torch.tensor(cam.up, dtype=torch.float64))
    right = right / right.norm()
    up = torch.linalg.cross(right, view)
    return tuple(v.to(device=device, dtype=dtype) for v in (view, right, up))


def generate_rays(cam: Camera, pixel: torch.Tensor, rng: SampleStream, *, antialias: bool = True,
                  dtype: torch.dtype = torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """Primary rays for flat pixel indices ``pixel`` (N,).

    Returns origin (N, 3) and unit direction (N, 3). Uses random dimensions 0-1
    (pixel jitter) and 2-3 (lens) of bounce 0. The thin lens focuses on the plane at
    ``cam.focus`` along the view direction.
    """
    device = pixel.device
    view, right, up = camera_frame(cam, device, dtype)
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
    eye = torch.tensor(cam.eye, device=device, dtype=dtype).expand_as(d)
    if not use_lens:
        return eye.contiguous(), d / d.norm(dim=-1, keepdim=True)
    # Points on the focal plane stay sharp: aim from a lens point through them.
    focus_point = eye + d * cam.focus  # d has unit component along view
    lens = concentric_disk(u[:, 2:4]) * cam.aperture
    origin = eye + lens[:, :1] * right + lens[:, 1:2] * up
    d = focus_point - origin
    return origin, d / d.norm(dim=-1, keepdim=True)
