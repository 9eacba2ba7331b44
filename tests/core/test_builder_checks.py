"""Bad input to the scene-building API is rejected at the call that received it,
with a ValueError/TypeError naming the argument, never deep inside a render."""

import math

import pytest
import torch

from torchpt.scene import Camera, SceneBuilder


# ---- camera -------------------------------------------------------------------------------------
@pytest.mark.parametrize("kw, words", [
    ({"eye": (math.nan, 2, 8)}, "eye"),
    ({"eye": (math.inf, 2, 8)}, "eye"),
    ({"lookat": (0, -math.inf, 0)}, "lookat"),
    ({"up": (0, math.nan, 0)}, "up"),
    ({"eye": (0, 1)}, "eye"),
    ({"eye": (0, 1, 2, 3)}, "eye"),
    ({"eye": "abc"}, "eye"),
    ({"eye": 3.0}, "eye"),
    ({"aperture": math.nan}, "aperture"),
    ({"aperture": math.inf}, "aperture"),
    ({"aperture": -1.0}, "aperture"),
    ({"focal_distance": math.nan}, "focal"),
    ({"focal_distance": math.inf}, "focal"),
    ({"fov_y": math.nan}, "fov"),
    ({"fov_y": "90"}, "fov"),
    ({"width": 32.7}, "width"),
    ({"width": 32.0}, "width"),
    ({"width": "32"}, "width"),
    ({"width": True}, "width"),
    ({"height": 0}, "height"),
    ({"height": -4}, "height"),
])
def test_camera_rejects_bad_values(kw, words):
    with pytest.raises(ValueError, match=words):
        Camera(**kw)


def test_camera_accepts_good_values():
    import numpy as np
    cam = Camera(eye=torch.tensor([0.0, 1.0, 5.0]), lookat=[0, 1, 0], width=np.int64(16), height=8,
                 aperture=0, focal_distance=2)
    assert cam.eye == (0.0, 1.0, 5.0) and cam.width == 16 and isinstance(cam.width, int)
    assert cam.aperture == 0.0 and cam.focal_distance == 2.0
