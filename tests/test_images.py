import os

import numpy as np
import OpenImageIO as oiio
import pytest

from torchpt.errors import TorchptError
from torchpt.io.images import read_image, write_image


def test_exr_roundtrip_float_and_metadata(tmp_path):
    a = (np.random.default_rng(0).random((6, 7, 3)) * 10).astype(np.float32)
    p = write_image(tmp_path / "a.exr", a, {"torchpt:spp": 64, "torchpt:phi": 0.25, "torchpt:scene": "box"})
    np.testing.assert_array_equal(read_image(p), a)
    spec = oiio.ImageInput.open(str(p)).spec()
    assert spec.format == "float"
    assert spec.getattribute("torchpt:spp") == 64
    assert spec.getattribute("torchpt:phi") == pytest.approx(0.25)
    assert spec.getattribute("torchpt:scene") == "box"
    assert [f for f in os.listdir(tmp_path) if f.startswith(".")] == []  # no temp left


def test_exr_half_and_single_channel(tmp_path):
    a = np.random.default_rng(1).random((4, 5)).astype(np.float32)
    p = write_image(tmp_path / "v.exr", a, half=True)
    assert oiio.ImageInput.open(str(p)).spec().format == "half"
    np.testing.assert_allclose(read_image(p)[..., 0], a, rtol=1e-3)


def test_exr_half_clips_values_beyond_half_range_with_a_warning(tmp_path):
    a = np.array([[[1.5, 7e4, -1e30], [np.inf, np.nan, 65504.0]]], np.float32)
    with pytest.warns(RuntimeWarning) as record:
        p = write_image(tmp_path / "v.exr", a, half=True)
    messages = [str(w.message) for w in record]
    assert any("v.exr: 2 non-finite value(s) written as finite ones" in m for m in messages)
    assert any("v.exr: 3 values beyond ±65504" in m for m in messages)  # 7e4, -1e30 and the inf
    b = read_image(p)
    np.testing.assert_array_equal(b[0, 0], [1.5, 65504.0, -65504.0])  # not ±inf
    np.testing.assert_array_equal(b[0, 1], [65504.0, 0.0, 65504.0])  # no output file holds inf or NaN


def test_float_exr_never_holds_a_non_finite_value(tmp_path):
    a = np.array([[[np.inf, -np.inf, np.nan]]], np.float32)
    with pytest.warns(RuntimeWarning, match=r"3 non-finite value\(s\)"):
        p = write_image(tmp_path / "v.exr", a)
    b = read_image(p)
    assert np.isfinite(b).all() and b[0, 0, 0] > 1e38 and b[0, 0, 1] < -1e38 and b[0, 0, 2] == 0


def test_png_8bit(tmp_path):
    a = np.array([[[0.0, 0.5, 1.0], [2.0, -1.0, np.nan]]], np.float32)
    p = write_image(tmp_path / "a.png", a)
    assert oiio.ImageInput.open(str(p)).spec().format == "uint8"
    np.testing.assert_allclose(read_image(p), [[[0, 128 / 255, 1], [1, 0, 0]]], atol=1e-6)


def test_atomic_replace_keeps_old_file_on_failure(tmp_path):
    p = tmp_path / "a.exr"
    write_image(p, np.ones((2, 2, 3), np.float32))
    with pytest.raises(TorchptError, match="metadata"):
        write_image(p, np.zeros((2, 2, 3), np.float32), {"bad": [1, 2]})
    np.testing.assert_array_equal(read_image(p), 1.0)
    assert sorted(os.listdir(tmp_path)) == ["a.exr"]


def test_read_errors_name_the_path(tmp_path):
    with pytest.raises(TorchptError, match="missing.exr: image file not found"):
        read_image(tmp_path / "missing.exr")
    bad = tmp_path / "bad.exr"
    bad.write_bytes(b"not an exr")
    with pytest.raises(TorchptError, match="bad.exr"):
        read_image(bad)
    with pytest.raises(TorchptError, match="does not exist"):
        write_image(tmp_path / "nodir" / "x.exr", np.zeros((2, 2, 3), np.float32))
