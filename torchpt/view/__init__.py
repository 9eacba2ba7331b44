"""``torchpt view``: a progressive viewer in the browser, with live denoiser controls.

The render is the library's own tracer in small batches (:mod:`torchpt.view.state`),
run by two threads that never wait on the network (:mod:`torchpt.view.loop`); the page
is a ``viser`` GUI (:mod:`torchpt.view.ui`, the ``view`` extra). Everything but the
page works without ``viser``. Names are loaded lazily, so that the command-line parser
(:mod:`torchpt.view.cli`) imports nothing heavy.
"""

from __future__ import annotations

import importlib

_LAZY = {
    "Accumulator": "torchpt.view.state",
    "CameraPose": "torchpt.view.state",
    "Compositor": "torchpt.view.display",
    "DisplaySettings": "torchpt.view.display",
    "Frame": "torchpt.view.display",
    "VIEWS": "torchpt.view.display",
    "ViewerLoop": "torchpt.view.loop",
    "load_denoise_yaml": "torchpt.view.denoise_yaml",
    "save_denoise_yaml": "torchpt.view.denoise_yaml",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'torchpt.view' has no attribute {name!r}")
