"""torchpt.denoise: edge-avoiding À-Trous wavelet denoiser on image tensors only.

Nothing here imports the tracer; ``from torchpt.denoise import ATrous`` pulls in torch
and this package alone. :class:`DenoiseSettings` is the one settings schema;
:func:`denoise_image` is the call every command makes; :class:`LearnedATrous` is the
same filter with per-pixel parameters from a small network (``model: learned``).
"""

from __future__ import annotations

from torchpt.denoise.functional import NonFiniteInputWarning, atrous, atrous_level, count_nonfinite
from torchpt.denoise.graph import AtrousGraph, atrous_graph
from torchpt.denoise.image import denoise_image
from torchpt.denoise.layout import bchw_to_hwc, hwc_to_bchw
from torchpt.denoise.learned import LearnedATrous, WeightsError
from torchpt.denoise.module import ATrous
from torchpt.denoise.params import (
    DEFAULT_PHI_COLOR,
    DEFAULT_PHI_NORMAL,
    DEFAULT_PHI_POSITION,
    DEFAULT_SIGMA_LUMINANCE,
    filter_size_for_levels,
    levels_for_filter_size,
)
from torchpt.denoise.settings import DenoiseSettings

__all__ = [
    "ATrous",
    "AtrousGraph",
    "DenoiseSettings",
    "LearnedATrous",
    "WeightsError",
    "NonFiniteInputWarning",
    "atrous",
    "atrous_graph",
    "atrous_level",
    "bchw_to_hwc",
    "count_nonfinite",
    "denoise_image",
    "filter_size_for_levels",
    "hwc_to_bchw",
    "levels_for_filter_size",
    "DEFAULT_PHI_COLOR",
    "DEFAULT_PHI_NORMAL",
    "DEFAULT_PHI_POSITION",
    "DEFAULT_SIGMA_LUMINANCE",
]
