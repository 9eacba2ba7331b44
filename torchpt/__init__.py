"""torchpt: a differentiable wavefront path tracer and edge-avoiding A-Trous denoiser.

The tracer's public names are loaded lazily, so that ``import torchpt.denoise``
pulls in nothing of the tracer.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_LAZY = {
    "load_scene": "torchpt.io.loaders",
    "render": "torchpt.api",
    "save": "torchpt.api",
    "RenderResult": "torchpt.api",
    "RenderSettings": "torchpt.config",
    "Scene": "torchpt.scene",
    "TorchptError": "torchpt.errors",
    "SceneError": "torchpt.errors",
    "ShapeError": "torchpt.errors",
}

__all__ = sorted(_LAZY) + ["__version__"]


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'torchpt' has no attribute {name!r}")
