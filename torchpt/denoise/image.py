"""The one call every route to the denoiser makes: :func:`denoise_image`.

``torchpt render --denoise``, ``torchpt denoise``, ``torchpt bench`` (``denoise:``) and
``torchpt train-denoiser`` (for its scores) all filter through it, with a
:class:`~torchpt.denoise.DenoiseSettings`, so that they run the same filter with the
same defaults.
"""

from __future__ import annotations

import threading

import numpy as np
import torch

from torchpt.denoise.functional import atrous
from torchpt.denoise.settings import DenoiseSettings
from torchpt.errors import ShapeError

__all__ = ["denoise_image", "warm_denoiser"]


def _to_bchw(name: str, a, device, h: int | None, w: int | None, dtype: torch.dtype | None) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(a) if not isinstance(a, torch.Tensor) else a)
    if t.dim() == 2:
        t = t.unsqueeze(-1)
    if t.dim() != 3:
        raise ShapeError(f"{name}: expected H×W×C, got shape {tuple(t.shape)}")
    if h is not None and (t.shape[0] != h or t.shape[1] != w):
        raise ShapeError(f"{name}: expected H×W×C with H={h}, W={w} (as color), got shape {tuple(t.shape)}")
    if not t.is_floating_point():
        t = t.float()
    if dtype is not None:
        t = t.to(dtype)
    return t.to(device).permute(2, 0, 1).unsqueeze(0)


def denoise_image(
    color,
    normal,
    position,
    albedo=None,
    variance=None,
    settings: DenoiseSettings | None = None,
    device: str | torch.device | None = None,
    dtype: torch.dtype | None = None,
):
    """Denoise one H×W×C image (numpy array or tensor); returns the same kind, H×W×C.

    ``albedo`` is used only if ``settings.demodulate_albedo``, ``variance`` only if
    ``settings.use_variance`` (:meth:`DenoiseSettings.inputs`). With ``settings.model ==
    "learned"`` the :class:`~torchpt.denoise.LearnedATrous` of ``settings.weights``
    (default: the shipped weights) filters instead. ``dtype``: the dtype the
    inputs are handed to the filter in (default: as given; the output has the colour's).
    """
    settings = settings or DenoiseSettings()
    is_np = not isinstance(color, torch.Tensor)
    if device is None:
        device = color.device if isinstance(color, torch.Tensor) else "cpu"
    c = _to_bchw("color", color, device, None, None, dtype)
    h, w = c.shape[-2:]
    n = _to_bchw("normal", normal, device, h, w, dtype)
    x = _to_bchw("position", position, device, h, w, dtype)
    albedo, variance = settings.inputs(albedo, variance)
    a = _to_bchw("albedo", albedo, device, h, w, dtype) if albedo is not None else None
    v = _to_bchw("variance", variance, device, h, w, dtype) if variance is not None else None
    with torch.no_grad():
        if settings.model == "learned":
            from torchpt.denoise.learned import learned_model

            out = learned_model(settings.weights, c.device)(c, n, x, a)
        else:
            out = atrous(c, n, x, albedo=a, variance=v, settings=settings)
    out = out[0].permute(1, 2, 0)
    return out.cpu().numpy() if is_np else out


def warm_denoiser(width: int, height: int, device: str | torch.device,
                  settings: DenoiseSettings | None = None) -> threading.Thread | None:
    """Start, on a thread of its own, the first :func:`denoise_image` call of a
    ``width`` × ``height`` render on ``device`` (zero images in the film's float32 with
    ``settings``), so that the fused kernels compile while the render runs; the thread,
    to join before the real call, or None where nothing compiles (not CUDA). A real
    call that comes first waits for the kernels this one is compiling. Any failure is
    left to the real call, which meets it again where it belongs."""
    dev = torch.device(device)
    if dev.type != "cuda":
        return None
    settings = settings or DenoiseSettings()

    def run() -> None:
        try:
            # A stream of its own and no device-wide synchronisation: work on the legacy
            # default stream, or a device sync, would spoil a CUDA graph that the render
            # thread may be capturing meanwhile.
            with torch.cuda.device(dev):
                stream = torch.cuda.Stream(dev)
                with torch.cuda.stream(stream):
                    zeros = torch.zeros(height, width, 3, device=dev)
                    denoise_image(zeros, zeros, zeros, albedo=zeros, variance=zeros[..., :1], settings=settings)
                stream.synchronize()
        except Exception:  # noqa: BLE001 - see the docstring
            pass

    thread = threading.Thread(target=run, name="torchpt-denoise-warmup")
    thread.start()
    return thread
