import numpy as np
import pytest
import torch

from torchpt.errors import ConfigError
from torchpt.tonemap import linear_to_srgb, srgb_to_linear, tonemap


@pytest.mark.parametrize("mode", ["clamp", "reinhard", "aces"])
def test_range_and_types(mode):
    a = np.array([[[-1.0, 0.0, 0.5], [1.0, 100.0, np.nan]]], np.float32)
    out = tonemap(a, mode)
    assert isinstance(out, np.ndarray) and np.isfinite(out).all()
    assert out.min() >= 0 and out.max() <= 1
    t = tonemap(torch.from_numpy(a), mode)
    assert isinstance(t, torch.Tensor)
    np.testing.assert_allclose(t.numpy(), out, rtol=1e-5, atol=1e-6)


def test_srgb_roundtrip_and_known_values():
    x = np.linspace(0, 1, 101, dtype=np.float32)
    np.testing.assert_allclose(srgb_to_linear(linear_to_srgb(x)), x, atol=1e-6)
    assert abs(float(linear_to_srgb(np.float32(0.5))) - 0.7353569) < 1e-5
    assert float(tonemap(np.float32(0.25), "clamp", exposure=1.0)) == pytest.approx(float(linear_to_srgb(np.float32(0.5))))


def test_bad_mode():
    with pytest.raises(ConfigError, match="tonemap mode"):
        tonemap(np.zeros(3), "filmic")
