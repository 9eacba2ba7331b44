"""The C level (torchpt.denoise.cpu_level) against the torch reference, every form the
filter calls, and the filter falling back to the reference where no compiler works."""

from pathlib import Path

import pytest
import torch

from torchpt.denoise import atrous, cpu_level
from torchpt.denoise.learned import LearnedATrous
from torchpt.denoise.level import atrous_level
from tests.no_compiler import run_python

pytestmark = pytest.mark.skipif(not cpu_level.available(), reason=f"no C level: {cpu_level.unavailable_reason()}")

B, H, W = 2, 23, 37


def _inputs(seed=0):
    g = torch.Generator().manual_seed(seed)
    color = torch.rand(B, 3, H, W, generator=g) * 3
    geom = torch.randn(B, 6, H, W, generator=g)
    mask = (torch.rand(B, 1, H, W, generator=g) > 0.2).float()
    var = torch.rand(B, 1, H, W, generator=g)
    lis = torch.rand(B, 1, H, W, generator=g) * 2
    inv = torch.rand(B, 3, H, W, generator=g) * 2
    return color, geom, mask, var, lis, inv


FORMS = {
    "scalar": dict(color_scale=torch.tensor(0.7)),
    "scalar+mask": dict(color_scale=torch.tensor(0.7), mask="mask"),
    "svgf+variance": dict(color_scale=None, lum_inv_scale="lis", variance="var"),
    "svgf+variance+mask": dict(color_scale=None, lum_inv_scale="lis", variance="var", mask="mask"),
    "per-pixel": dict(color_scale=None, pixel_inv_phi="inv", geometry_groups=(3, 3)),
    "per-pixel+mask": dict(color_scale=None, pixel_inv_phi="inv", geometry_groups=(3, 3), mask="mask"),
    "per-pixel+svgf": dict(color_scale=None, lum_inv_scale="lis", variance="var", pixel_inv_phi="inv",
                           geometry_groups=(3, 3)),
    # unscaled guides, the groups' scales passed (what the filter's levels hand it)
    "scalar+scales": dict(color_scale=torch.tensor(0.7), geometry_groups=(3, 3), geometry_scales=(0.3, 2.5)),
    "svgf+mask+scales": dict(color_scale=None, lum_inv_scale="lis", variance="var", mask="mask",
                             geometry_groups=(2, 4), geometry_scales=(torch.tensor(4.0), 0.01)),
    "per-pixel+scales": dict(color_scale=None, pixel_inv_phi="inv", geometry_groups=(3, 3),
                             geometry_scales=(1 / 16, 1.0)),
}


@pytest.mark.parametrize("form", sorted(FORMS))
@pytest.mark.parametrize("step", [1, 4, 64])
def test_the_c_level_gives_the_reference_sums(form, step):
    color, geom, mask, var, lis, inv = _inputs()
    named = {"mask": mask, "var": var, "lis": lis, "inv": inv}
    kw = {k: named.get(v, v) if isinstance(v, str) else v for k, v in FORMS[form].items()}
    with torch.no_grad():
        ref = atrous_level(color, geom, step, **kw)
        fast = atrous_level(color, geom, step, **kw, fast=True)
    for r, f, what in zip(ref, fast, ("colour", "weight sum", "variance")):
        if r is None:
            assert f is None
            continue
        assert f.shape == r.shape and f.dtype == torch.float32
        torch.testing.assert_close(f, r, rtol=2e-5, atol=2e-6, msg=f"{form}, step {step}: {what}")


def test_geometry_scales_weigh_each_groups_squared_distance():
    # the reference with scales is the reference on features scaled by √k (scalar form) or
    # with its per-pixel factors times k, and the scales get their gradient
    color, geom, mask, var, lis, inv = _inputs(3)
    k0, k1 = torch.tensor(0.3, requires_grad=True), 2.5
    got = atrous_level(color, geom, 2, color_scale=torch.tensor(0.7), geometry_groups=(3, 3),
                       geometry_scales=(k0, k1))
    scaled = torch.cat([geom[:, :3] * 0.3 ** 0.5, geom[:, 3:] * 2.5 ** 0.5], 1)
    want = atrous_level(color, scaled, 2, color_scale=torch.tensor(0.7))
    for a, b in zip(got[:2], want[:2]):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)
    got[0].sum().backward()
    assert k0.grad is not None and float(k0.grad.abs()) > 0
    got = atrous_level(color, geom, 2, color_scale=None, pixel_inv_phi=inv, geometry_groups=(3, 3),
                       geometry_scales=(0.25, 3.0))
    want = atrous_level(color, geom, 2, color_scale=None, geometry_groups=(3, 3),
                        pixel_inv_phi=inv * torch.tensor([1.0, 0.25, 3.0]).view(1, 3, 1, 1))
    torch.testing.assert_close(got[0], want[0], rtol=0, atol=0)
    with pytest.raises(Exception, match="geometry_scales"):
        atrous_level(color, geom, 2, color_scale=torch.tensor(0.7), geometry_scales=(1.0, 1.0))


def test_the_c_level_is_not_the_identity_and_depends_on_each_feature():
    # The comparison above would pass for any kernel that happened to copy the
    # reference's input through; here each input moves the output.
    color, geom, *_ = _inputs(1)
    geom = geom * 0.1  # close enough for the taps to mix
    with torch.no_grad():
        base, _, _ = atrous_level(color, geom, 2, color_scale=torch.tensor(0.3), fast=True)
        assert (base - color).abs().max() > 0.5
        for ch in range(6):
            g2 = geom.clone()
            g2[:, ch, :, : W // 2] += 1.0
            moved, _, _ = atrous_level(color, g2, 2, color_scale=torch.tensor(0.3), fast=True)
            assert (moved - base).abs().max() > 1e-3, ch


def test_infinite_feature_distances_give_weight_zero_not_nan():
    color, geom, *_ = _inputs(2)
    geom[:, 0, 5, 5] = 3e38
    geom[:, 1, 7, 9] = -3e38
    with torch.no_grad():
        ref = atrous_level(color, geom, 1, color_scale=torch.tensor(1.0))[0]
        fast = atrous_level(color, geom, 1, color_scale=torch.tensor(1.0), fast=True)[0]
    assert torch.isfinite(fast).all()
    torch.testing.assert_close(fast, ref, rtol=2e-5, atol=2e-6)


def test_atrous_on_the_cpu_matches_the_reference_backend():
    g = torch.Generator().manual_seed(3)
    c = torch.rand(1, 3, 40, 56, generator=g)
    c[0, :, 3, 4] = float("nan")  # level 0 runs masked
    n = torch.nn.functional.normalize(torch.randn(1, 3, 40, 56, generator=g), dim=1)
    x = torch.rand(1, 3, 40, 56, generator=g) * 5
    a = torch.rand(1, 3, 40, 56, generator=g)
    v = torch.rand(1, 1, 40, 56, generator=g) * 0.1
    with torch.no_grad(), pytest.warns(RuntimeWarning):
        for kw in ({}, {"albedo": a}, {"variance": v}, {"features": "raw"}, {"levels": 8}):
            fast = atrous(c, n, x, **kw)
            ref = atrous(c, n, x, backend="torch", **kw)
            torch.testing.assert_close(fast, ref, rtol=1e-4, atol=1e-5, msg=str(kw))
        model = LearnedATrous.pretrained()
        fast = model(c, n, x, a)
        model.backend = "torch"
        torch.testing.assert_close(fast, model(c, n, x, a), rtol=1e-4, atol=1e-5)


def test_a_gradient_still_runs_the_reference():
    c = torch.rand(1, 3, 16, 16, requires_grad=True)
    n = torch.nn.functional.normalize(torch.randn(1, 3, 16, 16), dim=1)
    x = torch.rand(1, 3, 16, 16)
    atrous(c, n, x).sum().backward()
    assert c.grad is not None and torch.isfinite(c.grad).all() and c.grad.abs().sum() > 0


def test_the_library_is_cached_by_source_and_built_atomically(tmp_path):
    code = ("from torchpt.denoise import cpu_level; print(cpu_level.available()); "
            "print(cpu_level.cache_dir())")
    (ok, folder), _ = run_python(code, tmp_path, compiler=True)
    assert ok == "True" and Path(folder) == tmp_path / "torchpt" / "kernels"
    built = sorted(p.name for p in Path(folder).iterdir())
    assert len(built) == 1 and built[0].startswith("atrous_level_") and built[0].endswith(".so"), built


def test_without_a_compiler_the_reference_runs(tmp_path):
    # No cc/gcc/clang on PATH and an empty cache: the C level is unavailable, says why,
    # and atrous gives the reference's image.
    code = ("import torch; from torchpt.denoise import atrous, cpu_level\n"
            "print(cpu_level.available()); print(cpu_level.unavailable_reason())\n"
            "g = torch.Generator().manual_seed(0); c = torch.rand(1, 3, 12, 12, generator=g)\n"
            "n = torch.nn.functional.normalize(torch.randn(1, 3, 12, 12, generator=g), dim=1); x = torch.rand(1, 3, 12, 12, generator=g)\n"
            "with torch.no_grad(): print(float((atrous(c, n, x) - atrous(c, n, x, backend='torch')).abs().max()))")
    lines, stderr = run_python(code, tmp_path)
    assert lines[0] == "False" and "compiler" in lines[1]
    assert float(lines[2]) == 0.0
    assert stderr.count("C level is unavailable") == 1, stderr  # said once, with the reason
