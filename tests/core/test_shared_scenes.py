"""Every example .txt scene renders, finite, deterministically."""

import pytest
import torch

import torchpt
from torchpt.config import RenderSettings

SCENES = ["cornell.txt", "cornell_spheres.txt", "cornell_bunny.txt",
          pytest.param("cornell_dragon.txt", marks=pytest.mark.slow)]


@pytest.mark.parametrize("name", SCENES)
def test_example_scene_renders_finite(shared_dir, name):
    scene = torchpt.load_scene(shared_dir / "scenes" / name)
    scene.camera.width, scene.camera.height = 16, 16
    a = torchpt.render(scene, spp=2, settings=RenderSettings(max_depth=4))
    b = torchpt.render(scene, spp=2, settings=RenderSettings(max_depth=4))
    assert torch.isfinite(a.color).all() and a.nonfinite_paths == 0
    assert all(torch.isfinite(v).all() for v in a.aovs.values())
    assert torch.equal(a.color, b.color)
    assert float(a.color.mean()) > 0.05  # lit, not black


def test_txt_iterations_is_the_default_spp(shared_dir):
    scene = torchpt.load_scene(shared_dir / "scenes" / "cornell.txt")
    assert scene.spp == 5000 and scene.max_depth == 8 and scene.name == "cornell"
