"""torchpt.denoise: edge-avoiding À-Trous wavelet denoiser on image tensors only.

Nothing here imports the tracer; ``from torchpt.denoise import ATrous`` pulls in torch
and this package alone.
"""

from __future__ import annotations

from torchpt.denoise.functional import (
    DEFAULT_PHI_COLOR,
    DEFAULT_PHI_NORMAL,
    DEFAULT_PHI_POSITION,
    DEFAULT_SIGMA_LUMINANCE,
    NonFiniteInputWarning,
    atrous,
    atrous_level,
    count_nonfinite,
    filter_size_for_levels,
    levels_for_filter_size,
)
from torchpt.denoise.graph import AtrousGraph, atrous_graph
from torchpt.denoise.module import ATrous
from torchpt.denoise.settings import DenoiseSettings, denoise_image

__all__ = [
    "ATrous",
    "AtrousGraph",
    "DenoiseSettings",
    "NonFiniteInputWarning",
    "atrous",
    "atrous_graph",
    "atrous_level",
    "count_nonfinite",
    "denoise_image",
    "filter_size_for_levels",
    "levels_for_filter_size",
    "DEFAULT_PHI_COLOR",
    "DEFAULT_PHI_NORMAL",
    "DEFAULT_PHI_POSITION",
    "DEFAULT_SIGMA_LUMINANCE",
]
