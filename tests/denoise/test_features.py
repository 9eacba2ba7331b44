"""The scale-free features' helpers: the median of a row that the pixel footprint uses,
and the footprint itself on grids of known spacing."""

from __future__ import annotations

import pytest
import torch

from torchpt.denoise.features import footprint, nanmedian_rows
from torchpt.errors import ConfigError


def test_the_sorted_median_is_nanmedians_value_and_gradient():
    g = torch.Generator().manual_seed(3)
    f = torch.rand(5, 1001, generator=g, dtype=torch.float64)
    f[0, ::3] = float("nan")  # odd and even counts of values, ties, a row of NaNs
    f[1, 500:] = float("nan")
    f[2] = float("nan")
    f[3, :600] = 0.25
    f[4, 1:] = float("nan")
    for rows in (f, f[:, :1000], f.float()):
        a = rows.clone().requires_grad_(True)
        b = rows.clone().requires_grad_(True)
        sel, srt = nanmedian_rows(a, "select"), nanmedian_rows(b, "sort")
        torch.testing.assert_close(srt, sel, rtol=0, atol=0, equal_nan=True)
        assert torch.isnan(srt[2]) and not torch.isnan(srt[[0, 1, 3, 4]]).any()
        w = torch.arange(1.0, 6.0, dtype=rows.dtype)
        (torch.nan_to_num(sel) * w).sum().backward()
        (torch.nan_to_num(srt) * w).sum().backward()
        # one element per row carries the gradient (which of equal values may differ)
        torch.testing.assert_close(b.grad.sum(1), a.grad.sum(1), rtol=0, atol=0)
    torch.testing.assert_close(nanmedian_rows(f), nanmedian_rows(f, "select"), rtol=0, atol=0, equal_nan=True)
    with pytest.raises(ConfigError, match="method"):
        nanmedian_rows(f, "mean")


def test_footprint_is_the_grid_spacing():
    # a plane of hits 0.02 apart (0.05 in y), half of its pixels missing: the median of the
    # nearest-neighbour distances is 0.02 whatever the scene's size
    h, w = 24, 40
    yy, xx = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    for scale in (1.0, 1e4):
        x = torch.stack([0.02 * xx, 0.05 * yy, torch.full_like(xx, 3.0)])[None] * scale
        valid = (torch.rand(1, 1, h, w, generator=torch.Generator().manual_seed(1)) < 0.7).double()
        got = footprint(x, valid)
        assert got.shape == (1, 1, 1, 1)
        assert float(got) == pytest.approx(0.02 * scale, rel=1e-12)
    # no hit anywhere: unit scale
    assert float(footprint(x, torch.zeros_like(valid))) == 1.0


@pytest.mark.cuda
def test_the_median_on_cuda_is_the_cpus():
    if not torch.cuda.is_available():
        pytest.skip("no CUDA")
    g = torch.Generator().manual_seed(5)
    f = torch.rand(3, 1920 * 1080 // 3, generator=g)
    f[0, ::2] = float("nan")
    f[2] = float("nan")
    got = nanmedian_rows(f.cuda())  # the sort
    torch.testing.assert_close(got.cpu(), nanmedian_rows(f), rtol=0, atol=0, equal_nan=True)
