"""The committed example scenes (examples/) load and render finite images."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest
import torch

import torchpt
from torchpt.config import RenderSettings
from torchpt.io.loaders import load_scene

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


@pytest.mark.parametrize("name", ["pbr_showcase.yaml", "textured_torus.yaml", "textured_room.txt",
                                  "imported_materials.yaml"])
def test_example_renders(name):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        scene = load_scene(EXAMPLES / name)
    assert scene.textures is not None and scene.background is not None
    scene.camera.width, scene.camera.height = 6, 4
    out = torchpt.render(scene, spp=1, settings=RenderSettings(max_depth=3, seed=0)).color
    assert torch.isfinite(out).all() and out.mean() > 0
