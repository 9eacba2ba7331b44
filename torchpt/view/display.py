"""What the viewer shows of a render so far: one of its views, tone-mapped, as 8-bit
sRGB pixels. The denoised views run the library's denoiser on the current
accumulation, with the inputs ``torchpt render --denoise`` gives it."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from torchpt.api import RenderResult, aov_preview, denoise_inputs
from torchpt.denoise import DenoiseSettings, denoise_image
from torchpt.errors import ConfigError
from torchpt.tonemap import check_tonemap, tonemap

__all__ = ["VIEWS", "DisplaySettings", "Frame", "Compositor"]

#: The view selector's choices: the noisy image, the denoised one, both side by side
#: (noisy left, denoised right), and the first-hit G-buffer.
VIEWS = ("beauty", "denoised", "split", "albedo", "normal", "position", "depth", "material")


@dataclass(frozen=True)
class DisplaySettings:
    """How a frame is drawn. ``view``: one of :data:`VIEWS`; ``exposure`` in stops and
    ``tonemap`` (clamp, reinhard, aces) as ``torchpt render``'s PNG; ``denoise``: the
    denoiser on (off: the denoised half of a view shows the noisy image)."""

    view: str = "beauty"
    exposure: float = 0.0
    tonemap: str = "clamp"
    denoise: bool = True

    def __post_init__(self) -> None:
        if self.view not in VIEWS:
            raise ConfigError(f"view {self.view!r}: one of {', '.join(VIEWS)}")
        check_tonemap(self.tonemap, self.exposure)


@dataclass(frozen=True)
class Frame:
    """One drawn frame: ``image`` (H, W, 3) uint8 sRGB; ``mean`` and ``nonfinite``: the
    mean and the count of NaN/inf values of the linear image it was drawn from (the
    G-buffer preview for those views); ``spp``/``generation`` of the render it shows."""

    image: np.ndarray
    spp: int
    generation: int
    view: str
    mean: float
    nonfinite: int
    denoise_seconds: float = 0.0
    stats: dict = field(default_factory=dict)


class Compositor:
    """Draws frames; keeps the last denoised image, so that a change of exposure or
    view does not filter the same accumulation twice."""

    def __init__(self) -> None:
        self._cache: tuple[int, int, DenoiseSettings, torch.Tensor] | None = None

    def denoised(self, result: RenderResult, generation: int, settings: DenoiseSettings) -> tuple[torch.Tensor, float]:
        """(H, W, 3) the denoised colour of ``result`` and the seconds it took (0 when cached)."""
        key = (id(result), generation, settings)
        if self._cache is not None and self._cache[:3] == key:
            return self._cache[3], 0.0
        t0 = time.perf_counter()
        out = denoise_image(**denoise_inputs(result), settings=settings)
        if out.device.type == "cuda":  # this stream only: the render's batch runs on another
            torch.cuda.current_stream(out.device).synchronize()
        self._cache = (*key, out)
        return out, time.perf_counter() - t0

    def draw(self, result: RenderResult, generation: int, display: DisplaySettings,
             settings: DenoiseSettings) -> Frame:
        view, seconds = display.view, 0.0
        if view in ("beauty", "denoised", "split"):
            linear = result.color.detach().float()
            if display.denoise and view != "beauty":
                den, seconds = self.denoised(result, generation, settings)
                den = den.float()
                if view == "denoised":
                    linear = den
                else:  # noisy | denoised, split down the middle
                    half = linear.shape[1] // 2
                    linear = torch.cat([linear[:, :half], den[:, half:]], dim=1)
            shown = linear * (2.0 ** display.exposure)
            srgb = tonemap(linear, mode=display.tonemap, exposure=display.exposure)
            if view == "split" and linear.shape[1] > 2:
                srgb[:, linear.shape[1] // 2] = 1.0  # a white line between the halves
        else:
            shown = aov_preview(view, result.aovs[view])
            srgb = shown
        finite = torch.isfinite(shown)
        stats = torch.stack([torch.where(finite, shown, 0.0).mean(), (~finite).sum().to(shown.dtype)]).tolist()
        image = (srgb.clamp(0, 1) * 255.0 + 0.5).to(torch.uint8).cpu().numpy()
        return Frame(image=np.ascontiguousarray(image), spp=int(result.spp), generation=generation, view=view,
                     mean=float(stats[0]), nonfinite=int(stats[1]), denoise_seconds=seconds)
