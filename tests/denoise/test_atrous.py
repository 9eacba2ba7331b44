"""Tests of torchpt.denoise.atrous / ATrous against a naive reference written from the formula."""

from __future__ import annotations

import math
import re
import subprocess
import sys
import warnings

import pytest
import torch

from torchpt.denoise import ATrous, NonFiniteInputWarning, atrous, levels_for_filter_size
from torchpt.denoise.params import MAX_VALUE
from torchpt.errors import ConfigError, ShapeError

K = [1 / 16, 1 / 4, 3 / 8, 1 / 4, 1 / 16]


def naive_atrous(c, n, x, levels, phi_c, phi_n, phi_x, decay=0.5):
    """Per tap, per level, straight from the issue's formula (three exps, min(1, ·), clamp)."""
    c = c.double()
    n = n.double()
    x = x.double()
    B, C, H, W = c.shape
    ys = torch.arange(H).view(H, 1).expand(H, W)
    xs = torch.arange(W).view(1, W).expand(H, W)
    for i in range(levels):
        s = 2**i
        pc = (phi_c[i] if isinstance(phi_c, (list, tuple)) else phi_c) * decay**i
        pn = phi_n[i] if isinstance(phi_n, (list, tuple)) else phi_n
        px = phi_x[i] if isinstance(phi_x, (list, tuple)) else phi_x
        num = torch.zeros_like(c)
        den = torch.zeros(B, 1, H, W, dtype=c.dtype)
        for a in range(5):
            for b in range(5):
                h = K[a] * K[b]
                qy = (ys + (a - 2) * s).clamp(0, H - 1)
                qx = (xs + (b - 2) * s).clamp(0, W - 1)
                cq = c[:, :, qy, qx]
                nq = n[:, :, qy, qx]
                xq = x[:, :, qy, qx]
                wc = torch.exp(-((c - cq) ** 2).sum(1, keepdim=True) / pc).clamp(max=1)
                wn = torch.exp(-(((n - nq) ** 2).sum(1, keepdim=True) / s**2) / pn).clamp(max=1)
                wx = torch.exp(-((x - xq) ** 2).sum(1, keepdim=True) / px).clamp(max=1)
                w = h * wc * wn * wx
                num += w * cq
                den += w
        c = num / den
    return c


def naive_b3(c, levels):
    """Plain à-trous B3 blur (no edge stopping), replicate borders."""
    c = c.double()
    B, C, H, W = c.shape
    ys = torch.arange(H).view(H, 1).expand(H, W)
    xs = torch.arange(W).view(1, W).expand(H, W)
    for i in range(levels):
        s = 2**i
        out = torch.zeros_like(c)
        for a in range(5):
            for b in range(5):
                qy = (ys + (a - 2) * s).clamp(0, H - 1)
                qx = (xs + (b - 2) * s).clamp(0, W - 1)
                out += K[a] * K[b] * c[:, :, qy, qx]
        c = out
    return c


def inputs(B=1, C=3, H=12, W=15, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    c = torch.rand(B, C, H, W, generator=g) * 2
    n = torch.nn.functional.normalize(torch.randn(B, 3, H, W, generator=g), dim=1)
    x = torch.rand(B, 3, H, W, generator=g) * 2
    return c.to(dtype), n.to(dtype), x.to(dtype)


PHI = dict(phi_color=0.8, phi_normal=0.5, phi_position=0.9, features="raw")  # the original formula


class TestReference:
    @pytest.mark.parametrize("levels", [1, 2, 4])
    def test_matches_naive_nograd(self, levels):
        c, n, x = inputs(B=2, H=11, W=23, seed=levels)
        with torch.no_grad():
            out = atrous(c, n, x, levels=levels, backend="torch", **PHI)
        ref = naive_atrous(c, n, x, levels, 0.8, 0.5, 0.9)
        torch.testing.assert_close(out.double(), ref, rtol=1e-5, atol=1e-5)

    def test_matches_naive_autograd_path(self):
        c, n, x = inputs(H=9, W=10, seed=3)
        c.requires_grad_(True)
        out = atrous(c, n, x, levels=3, backend="torch", **PHI)
        ref = naive_atrous(c.detach(), n, x, 3, 0.8, 0.5, 0.9)
        torch.testing.assert_close(out.detach().double(), ref, rtol=1e-5, atol=1e-5)

    def test_per_level_phis_and_no_decay(self):
        c, n, x = inputs(H=10, W=10, seed=4)
        pcs, pns, pxs = [0.5, 1.0, 2.0], [0.3, 0.6, 0.2], [1.0, 0.4, 0.8]
        out = atrous(
            c, n, x, levels=3, phi_color=torch.tensor(pcs), phi_normal=torch.tensor(pns),
            phi_position=torch.tensor(pxs), color_decay=1.0, backend="torch", features="raw",
        )  # fmt: skip
        ref = naive_atrous(c, n, x, 3, pcs, pns, pxs, decay=1.0)
        torch.testing.assert_close(out.double(), ref, rtol=1e-5, atol=1e-5)

    def test_reference_can_fail(self):
        # Guard against a vacuous comparison: a different φ must change the answer.
        c, n, x = inputs(seed=5)
        out = atrous(c, n, x, levels=2, backend="torch", **PHI)
        ref = naive_atrous(c, n, x, 2, 0.4, 0.5, 0.9)
        assert (out.double() - ref).abs().max() > 1e-3

    def test_single_channel_colour(self):
        c, n, x = inputs(C=1, seed=6)
        out = atrous(c, n, x, levels=2, backend="torch", **PHI)
        torch.testing.assert_close(out.double(), naive_atrous(c, n, x, 2, 0.8, 0.5, 0.9), rtol=1e-5, atol=1e-5)


class TestBehaviour:
    def test_constant_stays_constant(self):
        _, n, x = inputs(H=20, W=20)
        c = torch.full((1, 3, 20, 20), 0.7)
        out = atrous(c, n, x, levels=5)
        torch.testing.assert_close(out, c, rtol=0, atol=1e-6)

    @pytest.mark.parametrize("which", ["normal", "position"])
    def test_step_edge_preserved(self, which):
        H, W = 16, 16
        c = torch.zeros(1, 3, H, W)
        c[..., W // 2 :] = 1.0
        n = torch.zeros(1, 3, H, W)
        n[:, 2] = 1.0
        x = torch.zeros(1, 3, H, W)
        if which == "normal":
            n[:, 2, :, W // 2 :] = 0.0
            n[:, 0, :, W // 2 :] = 1.0  # 90° crease
            levels = 1  # the normal term is divided by s², so it bites at the finest level
        else:
            x[:, 2, :, W // 2 :] = 1.0  # one world unit depth step
            levels = 5
        # the colour difference must not be what stops the filter
        out = atrous(c, n, x, levels=levels, phi_color=1e6, color_decay=1.0, features="raw")
        assert out[..., : W // 2].max() < 1e-3
        assert (1 - out[..., W // 2 :]).max() < 1e-3

    def test_infinite_phis_equal_b3_blur(self):
        c, n, x = inputs(H=20, W=21, seed=7)
        out = atrous(c, n, x, levels=3, phi_color=1e30, phi_normal=1e30, phi_position=1e30, color_decay=1.0)
        torch.testing.assert_close(out.double(), naive_b3(c, 3), rtol=1e-5, atol=1e-5)

    def test_filter_size_mapping(self):
        assert levels_for_filter_size(1) == 0
        assert levels_for_filter_size(5) == 1
        assert levels_for_filter_size(6) == 2
        assert levels_for_filter_size(13) == 2
        assert levels_for_filter_size(125) == 5
        assert levels_for_filter_size(126) == 6
        c, n, x = inputs()
        a = atrous(c, n, x, filter_size=20)
        b = atrous(c, n, x, levels=3)
        torch.testing.assert_close(a, b)

    def test_albedo_demodulation_keeps_texture(self):
        # colour = texture × smooth lighting: demodulation filters only the lighting
        H, W = 16, 16
        _, n, x = inputs(H=H, W=W)
        albedo = (torch.rand(1, 3, H, W, generator=torch.Generator().manual_seed(1)) * 0.9 + 0.1)
        c = albedo * 0.5
        out = atrous(c, n, x, albedo=albedo, levels=4)
        torch.testing.assert_close(out, c, rtol=1e-5, atol=1e-6)
        blurred = atrous(c, n, x, levels=4)
        assert (blurred - c).abs().max() > 1e-2

    def test_variance_guided_reduces_noise_and_is_finite(self):
        H, W = 32, 32
        g = torch.Generator().manual_seed(2)
        clean = torch.full((1, 3, H, W), 0.5)
        sigma = 0.2
        noisy = clean + sigma * torch.randn(1, 3, H, W, generator=g)
        var = torch.full((1, 1, H, W), sigma**2)
        n = torch.zeros(1, 3, H, W)
        n[:, 2] = 1
        x = torch.zeros(1, 3, H, W)
        out = atrous(noisy, n, x, variance=var, levels=4)
        assert torch.isfinite(out).all()
        assert ((out - clean) ** 2).mean() < 0.25 * ((noisy - clean) ** 2).mean()
        # zero variance: the luminance term stops everything except equal luminance
        out0 = atrous(noisy, n, x, variance=torch.zeros_like(var), levels=2)
        assert (out0 - noisy).abs().mean() < 1e-3

    def test_return_levels(self):
        c, n, x = inputs()
        out, lv = atrous(c, n, x, levels=3, return_levels=True)
        assert len(lv) == 3
        torch.testing.assert_close(lv[-1], out)
        torch.testing.assert_close(lv[0], atrous(c, n, x, levels=1))


class TestNonFinite:
    def test_nan_inf_never_spread(self):
        c, n, x = inputs(H=16, W=16)
        c[0, 0, 3, 4] = float("nan")
        c[0, 1, 10, 10] = float("inf")
        c[0, 2, 0, 0] = float("-inf")
        with pytest.warns(NonFiniteInputWarning, match="3 non-finite"):
            out = atrous(c, n, x, levels=4)
        assert torch.isfinite(out).all()

    def test_invalid_neighbour_gets_zero_weight(self):
        # With one level, a NaN pixel must not change a finite neighbour's result compared
        # with the same computation where that neighbour is excluded from the sums.
        c, n, x = inputs(H=9, W=9)
        bad = c.clone()
        bad[0, :, 4, 4] = float("nan")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NonFiniteInputWarning)
            out = atrous(bad, n, x, levels=1, **PHI)
        # reference: naive sums with the bad tap's weight forced to 0
        ref = torch.empty(3)
        p = (4, 6)
        num = torch.zeros(3, dtype=torch.float64)
        den = 0.0
        cd, nd, xd = c.double(), n.double(), x.double()
        for a in range(5):
            for b in range(5):
                qy, qx = min(max(p[0] + a - 2, 0), 8), min(max(p[1] + b - 2, 0), 8)
                if (qy, qx) == (4, 4):
                    continue
                e = ((cd[0, :, p[0], p[1]] - cd[0, :, qy, qx]) ** 2).sum() / 0.8
                e = e + ((nd[0, :, p[0], p[1]] - nd[0, :, qy, qx]) ** 2).sum() / 0.5
                e = e + ((xd[0, :, p[0], p[1]] - xd[0, :, qy, qx]) ** 2).sum() / 0.9
                w = K[a] * K[b] * math.exp(-float(e))
                num += w * cd[0, :, qy, qx]
                den += w
        ref = num / den
        torch.testing.assert_close(out[0, :, p[0], p[1]].double(), ref, rtol=1e-5, atol=1e-6)

    def test_all_invalid_gives_zero(self):
        c, n, x = inputs(H=6, W=6)
        c[:] = float("nan")
        with pytest.warns(NonFiniteInputWarning):
            out = atrous(c, n, x, levels=2)
        assert (out == 0).all()

    def test_nan_geometry_does_not_spread(self):
        c, n, x = inputs(H=8, W=8)
        n[0, :, 2, 2] = float("nan")
        x[0, :, 5, 5] = float("inf")
        assert torch.isfinite(atrous(c, n, x, levels=3)).all()

    @pytest.mark.parametrize("mode", ["nograd", "grad", "variance-grad", "traced", "float64"])
    def test_extreme_finite_values_are_clamped_never_nan(self, monkeypatch, mode):
        """Colours, guides and variance up to float32's max, beside a NaN pixel (its
        colour term is switched off: a where, since 0·inf is NaN) and under tiny φ's
        (1/√φ scales them past float32): the output and the gradient stay finite, the
        colour saturates at ±MAX_VALUE, and a value under the bound passes unchanged."""
        from torchpt.denoise import functional as Fn

        c, n, x = inputs(H=11, W=12, seed=5)
        c[0, :, 2, 2], c[0, :, 2, 3], c[0, :, 8, 8] = 3e38, -3e38, 1e27
        c[0, :, 3, 2] = float("nan")  # beside the extremes: its neighbours' Σ‖Δc‖² is inf
        x[0, :, 6, 1], x[0, :, 6, 2] = 3e38, -3e38
        n[0, :, 9, 4] = 1e37
        kw = dict(levels=3, phi_color=1e-4, phi_normal=1e-20, phi_position=1e-20, backend="torch", features="raw")
        if mode == "variance-grad":
            var = torch.rand(1, 1, 11, 12, generator=torch.Generator().manual_seed(6))
            var[0, 0, 5, 5] = 3e38
            kw.update(variance=var, albedo=torch.full_like(c, 1e-6))  # var/ε² overflows
        if mode == "traced":  # the level-0 mask always on, as under compile/export
            monkeypatch.setattr(Fn, "_is_tracing", lambda: True)
        if mode == "float64":
            c, n, x = c.double(), n.double(), x.double()
        if mode.endswith("grad") and mode != "nograd":
            c = c.clone().requires_grad_()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NonFiniteInputWarning)
            out = atrous(c, n, x, **kw)
        assert torch.isfinite(out).all()
        if c.requires_grad:
            (g,) = torch.autograd.grad(out.sum(), c)
            assert torch.isfinite(g).all()
            assert (g[0, :, 2, 2] == 0).all()  # clamped: no gradient
        if mode != "variance-grad":  # (demodulated by 1e-6 the colour saturates sooner)
            assert (out[0, :, 2, 2] == MAX_VALUE).all() and (out[0, :, 2, 3] == -MAX_VALUE).all()
            torch.testing.assert_close(out[0, :, 8, 8].double(), torch.full((3,), 1e27, dtype=torch.float64), rtol=1e-6, atol=0)
            far = out[0, :, :, 6:].clone()
            far[:, 8, 2] = 0  # the 1e27 pixel (column 8)
            assert far.abs().max() <= 2.0  # the extremes never leak into other pixels

    def test_variance_of_an_isolated_invalid_pixel_has_finite_gradients(self):
        # an invalid centre whose neighbours all weigh ~0 (tiny φ_x): Σw ≈ 0 there and
        # Σw²·Var/(Σw)² was 0/0, a NaN hidden from the output but not from the gradient
        c, n, x = inputs(H=10, W=10, seed=7)
        c[0, :, 5, 5] = float("nan")
        c = c.requires_grad_()
        var = torch.rand(1, 1, 10, 10, generator=torch.Generator().manual_seed(8))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NonFiniteInputWarning)
            out = atrous(c, n, x, variance=var, levels=3, phi_position=1e-4, backend="torch", features="raw")
        (g,) = torch.autograd.grad(out.sum(), c)
        assert torch.isfinite(out).all() and torch.isfinite(g).all()


class TestDtypeDevice:
    @pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float64])
    def test_dtypes(self, dtype):
        c, n, x = inputs(H=10, W=12)
        ref = atrous(c, n, x, levels=3)
        out = atrous(c.to(dtype), n.to(dtype), x.to(dtype), levels=3)
        assert out.dtype == dtype
        assert torch.isfinite(out).all()
        tol = {torch.float16: 1e-2, torch.bfloat16: 5e-2, torch.float64: 1e-5}[dtype]
        torch.testing.assert_close(out.float(), ref, rtol=tol, atol=tol)

    def test_half_extremes_no_nan(self):
        c, n, x = inputs(H=8, W=8, dtype=torch.float16)
        c[0, 0, 0, 0] = 60000.0  # near fp16 max: squared distances overflow fp16, not fp32
        c[0, 1, 1, 1] = 1e-7
        out = atrous(c, n, x, levels=3, phi_color=1e-4)
        assert torch.isfinite(out).all()

    def test_non_contiguous(self):
        c, n, x = inputs(H=10, W=14)
        cn = c.transpose(2, 3).contiguous().transpose(2, 3)
        nn_ = torch.cat([n, n], 1)[:, ::2]
        xn = x.contiguous(memory_format=torch.channels_last)
        torch.testing.assert_close(atrous(cn, n, x), atrous(c, n, x))
        torch.testing.assert_close(atrous(c, nn_[:, :3] * 0 + n, xn), atrous(c, n, x))

    def test_batch_independent(self):
        c, n, x = inputs(B=3, H=9, W=9)
        full = atrous(c, n, x, levels=2)
        for b in range(3):
            torch.testing.assert_close(full[b : b + 1], atrous(c[b : b + 1], n[b : b + 1], x[b : b + 1], levels=2))


class TestErrors:
    def test_shape_errors(self):
        c, n, x = inputs()
        with pytest.raises(ShapeError, match=r"normal: expected B×C×H×W with B=1, H=12, W=15.*got shape \(1, 3, 12, 14\)"):
            atrous(c, n[..., :14], x)
        with pytest.raises(ShapeError, match="expected 4 dims"):
            atrous(c[0], n, x)
        with pytest.raises(ShapeError, match="albedo: expected 1 or 3 channels"):
            atrous(c, n, x, albedo=torch.ones(1, 2, 12, 15))
        with pytest.raises(ShapeError, match="floating-point"):
            atrous(c.long(), n, x)
        with pytest.raises(ShapeError, match="expected a torch.Tensor"):
            atrous(c.numpy(), n, x)

    def test_config_errors(self):
        c, n, x = inputs()
        with pytest.raises(ConfigError, match="either levels or filter_size"):
            atrous(c, n, x, levels=2, filter_size=9)
        with pytest.raises(ConfigError, match="phi_color must be a positive"):
            atrous(c, n, x, phi_color=-1.0)
        with pytest.raises(ConfigError, match="filter_size"):
            atrous(c, n, x, filter_size=0)
        with pytest.raises(ConfigError, match="backend"):
            atrous(c, n, x, backend="cuda")
        with pytest.raises(ConfigError, match="CUDA"):
            atrous(c, n, x, backend="triton")

    @pytest.mark.parametrize("bad", [float("inf"), float("-inf"), float("nan"), 0.0, -1.0, True, "1"])
    @pytest.mark.parametrize("name", ["phi_color", "phi_normal", "phi_position", "color_decay", "sigma_luminance"])
    def test_params_must_be_finite_and_positive(self, name, bad):
        c, n, x = inputs()
        # levels=0 too: a bad value is an error even when no level would use it
        for levels in (2, 0):
            with pytest.raises(ConfigError, match=rf"{name} must be a positive (finite )?number.*got {re.escape(repr(bad))}"):
                atrous(c, n, x, levels=levels, **{name: bad})
        with pytest.raises(ConfigError, match=rf"{name} must be a positive finite number, got {re.escape(repr(bad))}"):
            ATrous(levels=2, **{name: bad})

    @pytest.mark.parametrize(
        "kw",
        [
            dict(color_decay=1e300),
            dict(color_decay=1e-300),
            dict(color_decay=2.0**-1074),
            dict(phi_color=1e-300),
            dict(phi_color=1e39),  # finite in float64, inf in float32
            dict(phi_normal=1e-300, phi_position=1e300),
            dict(phi_color=1e-300, color_decay=1e300),
            dict(sigma_luminance=1e300, variance=True),
            dict(sigma_luminance=1e-300, variance=True),
        ],
        ids=repr,
    )
    def test_extreme_finite_params_never_nan(self, kw):
        c, n, x = inputs()
        kw = dict(kw)
        if kw.pop("variance", False):
            kw["variance"] = torch.rand(1, 1, 12, 15, generator=torch.Generator().manual_seed(3))
        assert torch.isfinite(atrous(c, n, x, levels=5, **kw)).all()  # no-grad path
        cg = c.clone().requires_grad_(True)
        out = atrous(cg, n, x, levels=5, backend="torch", **kw)  # autograd path
        out.sum().backward()
        assert torch.isfinite(out).all() and torch.isfinite(cg.grad).all()

    def test_extreme_phis_act_as_the_clamp_bounds(self):
        # beyond [PHI_MIN, PHI_MAX] a φ acts as the bound (same weights in float32)
        from torchpt.denoise.params import PHI_MAX, PHI_MIN

        c, n, x = inputs()
        torch.testing.assert_close(atrous(c, n, x, levels=3, phi_color=1e-300), atrous(c, n, x, levels=3, phi_color=PHI_MIN))
        per_level = torch.tensor([1.0, PHI_MAX, PHI_MAX])  # decay 1e300: φ_c,1 and φ_c,2 hit the bound
        torch.testing.assert_close(
            atrous(c, n, x, levels=3, phi_color=1.0, color_decay=1e300),
            atrous(c, n, x, levels=3, phi_color=per_level, color_decay=1.0),
        )

    def test_levels_bounded(self):
        from torchpt.denoise.params import MAX_FILTER_SIZE, MAX_LEVELS

        c, n, x = inputs()
        assert MAX_LEVELS == 16 and MAX_FILTER_SIZE == 4 * (2**16 - 1) + 1
        for bad in (17, 40, -1, 2.0, True):
            with pytest.raises(ConfigError, match=rf"levels must be an integer from 0 to 16, got {re.escape(repr(bad))}"):
                atrous(c, n, x, levels=bad)
            with pytest.raises(ConfigError, match=rf"levels must be an integer from 0 to 16, got {re.escape(repr(bad))}"):
                ATrous(levels=bad)
        for bad in (MAX_FILTER_SIZE + 1, 10**30):
            with pytest.raises(ConfigError, match=rf"filter_size must be at most {MAX_FILTER_SIZE}.*got {bad}"):
                atrous(c, n, x, filter_size=bad)
            with pytest.raises(ConfigError, match=rf"filter_size must be at most {MAX_FILTER_SIZE}"):
                ATrous(filter_size=bad)
        assert levels_for_filter_size(MAX_FILTER_SIZE) == MAX_LEVELS

    def test_levels_coarser_than_the_image(self):
        # steps 16 … 64 exceed the 12×15 image: taps read at spacing max(H, W) are the same
        # border pixels, so the result still matches the reference (and the buffers stay small)
        c, n, x = inputs(seed=5)
        ref = naive_atrous(c, n, x, 7, PHI["phi_color"], PHI["phi_normal"], PHI["phi_position"])
        torch.testing.assert_close(atrous(c, n, x, levels=7, **PHI).double(), ref, rtol=1e-4, atol=1e-5)
        cg = c.clone().requires_grad_(True)
        out = atrous(cg, n, x, levels=7, backend="torch", **PHI)
        torch.testing.assert_close(out.double(), ref, rtol=1e-4, atol=1e-5)
        # the most levels allowed run in little memory on a small image
        assert torch.isfinite(atrous(c, n, x, levels=16)).all()



class TestModule:
    def test_module_equals_function(self):
        c, n, x = inputs(H=10, W=10)
        m = ATrous(levels=3, **PHI)
        torch.testing.assert_close(m(c, n, x), atrous(c, n, x, levels=3, **PHI))
        m2 = ATrous(filter_size=13, per_level=True, **PHI)
        assert m2.log_phi_color.shape == (2,)
        torch.testing.assert_close(m2(c, n, x), atrous(c, n, x, levels=2, **PHI))

    def test_only_parameters(self):
        m = ATrous(levels=4, per_level=True)
        names = {k for k, _ in m.named_parameters()}
        assert names == {"log_phi_color", "log_phi_normal", "log_phi_position", "log_sigma_luminance"}
        assert len(list(m.buffers())) == 0
        assert set(m.state_dict()) == names

    def test_gradients_reach_inputs_and_phis(self):
        c, n, x = inputs(H=8, W=8, dtype=torch.float64)
        alb = torch.rand(1, 3, 8, 8, dtype=torch.float64) + 0.5
        var = torch.rand(1, 1, 8, 8, dtype=torch.float64) * 0.1 + 0.01
        for t in (c, n, x, alb, var):
            t.requires_grad_(True)
        m = ATrous(levels=2, per_level=True).double()
        (m(c, n, x, albedo=alb) ** 2).sum().backward()
        for name, t in [("color", c), ("normal", n), ("position", x), ("albedo", alb)]:
            assert t.grad is not None and t.grad.abs().sum() > 0, name
        for name in ("log_phi_color", "log_phi_normal", "log_phi_position"):
            g = getattr(m, name).grad
            assert g is not None and torch.isfinite(g).all() and g.abs().sum() > 0, name
        m.zero_grad()
        (m(c, n, x, variance=var) ** 2).sum().backward()
        assert m.log_sigma_luminance.grad.abs().sum() > 0
        assert var.grad is not None and var.grad.abs().sum() > 0

    def test_zero_variance_regions_give_finite_gradients(self):
        # A render's variance is exactly 0 wherever every sample agreed (a black border, an
        # unlit wall at low spp): √0 must not turn into a NaN gradient for the φ's.
        c, n, x = inputs(H=8, W=8)
        var = torch.rand(1, 1, 8, 8) * 0.1
        var[..., :4, :] = 0.0
        c.requires_grad_(True)
        m = ATrous(levels=3, per_level=True)
        out = m(c, n, x, variance=var)
        (out**2).sum().backward()
        assert torch.isfinite(out).all() and torch.isfinite(c.grad).all()
        for name in ("log_phi_normal", "log_phi_position", "log_sigma_luminance"):
            g = getattr(m, name).grad
            assert torch.isfinite(g).all() and g.abs().sum() > 0, name

    def test_log_phis_driven_far_out_stay_finite(self):
        # exp(±200) is 0 / inf in float32; the filter clamps φ, so output and gradients stay finite
        c, n, x = inputs(H=8, W=8)
        c.requires_grad_(True)
        m = ATrous(levels=3, per_level=True)
        with torch.no_grad():
            m.log_phi_color[0] = -200.0
            m.log_phi_normal.fill_(200.0)
            m.log_phi_position[0] = -200.0
        out = m(c, n, x)
        (out**2).sum().backward()
        assert torch.isfinite(out).all() and torch.isfinite(c.grad).all()
        for name in ("log_phi_color", "log_phi_normal", "log_phi_position"):
            assert torch.isfinite(getattr(m, name).grad).all(), name
        assert m.log_phi_position.grad[1:].abs().sum() > 0  # in range: still learning

    def test_gradcheck(self):
        c, n, x = inputs(H=4, W=5, dtype=torch.float64)
        pc = torch.tensor(0.8, dtype=torch.float64)
        pn = torch.tensor(0.5, dtype=torch.float64)
        px = torch.tensor(0.9, dtype=torch.float64)
        args = [t.clone().requires_grad_(True) for t in (c, n, x, pc, pn, px)]

        def f(c, n, x, pc, pn, px):
            return atrous(c, n, x, levels=2, phi_color=pc, phi_normal=pn, phi_position=px)

        assert torch.autograd.gradcheck(f, args, eps=1e-6, atol=1e-5)


class TestTracing:
    # ~26 s of tracing on 2 cores; test_torch_export checks the same full-graph trace
    # in the default run.
    @pytest.mark.slow
    def test_torch_compile(self):
        c, n, x = inputs(H=8, W=8)
        m = ATrous(levels=2)
        cm = torch.compile(m, backend="aot_eager", fullgraph=True)
        torch.testing.assert_close(cm(c, n, x), m(c, n, x), rtol=1e-5, atol=1e-6)

    @pytest.mark.slow
    def test_torch_compile_inductor(self):
        c, n, x = inputs(H=8, W=8)
        m = ATrous(levels=2)
        cm = torch.compile(m)
        torch.testing.assert_close(cm(c, n, x), m(c, n, x), rtol=1e-5, atol=1e-6)

    def test_torch_export(self):
        c, n, x = inputs(H=8, W=8)
        m = ATrous(levels=2)
        ep = torch.export.export(m, (c, n, x))
        c2, n2, x2 = inputs(H=8, W=8, seed=9)
        torch.testing.assert_close(ep.module()(c2, n2, x2), m(c2, n2, x2), rtol=1e-5, atol=1e-6)


class TestTorchPaths:
    """What compile/export trace (the level-0 mask always applied, no data-dependent
    branch) equals the eager reference."""

    @pytest.mark.parametrize("mode", ["plain", "albedo", "nonfinite", "variance", "grad"])
    def test_traced_form_matches_eager(self, monkeypatch, mode):
        from torchpt.denoise import functional as Fn

        c, n, x = inputs(B=2, H=13, W=21, seed=4)
        kw = dict(levels=3, **PHI)
        if mode == "albedo":
            kw["albedo"] = torch.rand_like(c) + 0.05
        if mode == "nonfinite":
            c = c.clone()
            c[0, :, 3, 4] = float("nan")
            c[1, 1, 7, 9] = float("inf")
        if mode == "variance":
            kw["variance"] = torch.rand_like(c[:, :1]) * 0.1
        if mode == "grad":
            c = c.clone().requires_grad_()

        def run(grid: bool):
            monkeypatch.setattr(Fn, "_is_tracing", lambda: grid)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", NonFiniteInputWarning)
                out = atrous(c, n, x, backend="torch", **kw)
            if mode != "grad":
                return out, None
            (g,) = torch.autograd.grad((out * torch.linspace(0, 1, out.numel()).view_as(out)).sum(), c)
            return out, g

        want, want_g = run(False)
        got, got_g = run(True)
        assert torch.isfinite(got).all()
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
        if mode == "grad":
            torch.testing.assert_close(got_g, want_g, rtol=1e-4, atol=1e-6)


def test_import_pulls_in_nothing_of_the_tracer():
    code = (
        "import sys\n"
        "from torchpt.denoise import ATrous\n"
        "bad = [m for m in sys.modules if m.startswith('torchpt.') and not m.startswith(('torchpt.denoise', 'torchpt.errors', 'torchpt.native'))]\n"
        "assert not bad, bad\n"
        "print('ok')\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "ok"


def test_tensor_phis_on_the_cpu_are_checked():
    c, n, x = (torch.rand(1, 3, 8, 8) for _ in range(3))
    for bad in (float("nan"), -1.0, float("inf"), 0.0):
        with pytest.raises(ConfigError, match="phi_color must hold positive finite values"):
            atrous(c, n, x, levels=2, phi_color=torch.tensor(bad))
    with pytest.raises(ConfigError, match="phi_normal"):
        atrous(c, n, x, levels=2, phi_normal=torch.tensor([0.1, float("nan")]))
    atrous(c, n, x, levels=2, phi_normal=torch.tensor([0.1, 0.2, float("nan")]))  # only the first L count


def _plane_scene(H=24, W=32, seed=11):
    """A floor plane seen at an angle with a box edge (a depth step) and a background
    strip (normal 0): positions in world units, noisy colour."""
    g = torch.Generator().manual_seed(seed)
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    x = torch.stack([xs * 0.05, ys * 0.03, 2.0 + ys * 0.02], 0)[None]
    x[..., :, W // 2 :] += torch.tensor([0.0, 0.0, 1.5]).view(1, 3, 1, 1)  # a depth step
    n = torch.zeros(1, 3, H, W)
    n[:, 1] = 1.0
    n[..., :3, :] = 0.0  # background rows: no hit
    x[..., :3, :] = 0.0
    c = 0.3 + 0.2 * (xs >= W // 2).float() + 0.1 * torch.rand(1, 3, H, W, generator=g)
    return c, n, x


class TestNormalizedFeatures:
    """features="normalized" (the default) is scale-free; features="raw" is not."""

    def test_positions_in_any_units_give_the_same_image(self):
        c, n, x = _plane_scene()
        a = torch.rand_like(c) * 0.5 + 0.3
        base = atrous(c, n, x, albedo=a)
        for k in (0.04, 25.0, 1e3):
            torch.testing.assert_close(atrous(c, n, x * k, albedo=a), base, rtol=1e-4, atol=1e-5)
        # the raw formula depends on the units: the test can fail
        raw = atrous(c, n, x, albedo=a, features="raw")
        assert (atrous(c, n, x * 25, albedo=a, features="raw") - raw).abs().max() > 1e-2

    def test_exposure_scales_the_output(self):
        c, n, x = _plane_scene()
        base = atrous(c, n, x)
        for k in (1e-3, 40.0):
            torch.testing.assert_close(atrous(c * k, n, x), base * k, rtol=1e-4, atol=1e-6 * k)
        assert (atrous(c * 40, n, x, features="raw") - atrous(c, n, x, features="raw") * 40).abs().max() > 1e-2

    def test_background_and_depth_steps_do_not_mix(self):
        c, n, x = _plane_scene()
        c = torch.where(torch.arange(24).view(1, 1, 24, 1) < 3, torch.full_like(c, 5.0), c)  # bright sky
        out = atrous(c, n, x, phi_color=1e6, color_decay=1.0)  # colour does not stop it
        assert (out[..., :3, :] - 5.0).abs().max() < 1e-4  # the sky stays the sky
        assert out[..., 3:, :].max() < 0.8  # and none of it leaks onto the floor
        left, right = out[..., 6:, :14], out[..., 6:, 18:]
        assert left.mean() < 0.42 and right.mean() > 0.52  # the depth step is kept

    def test_specular_pixels_are_filtered_not_divided_by_epsilon(self):
        # a mirror (first-hit albedo 0) facing another way: raw demodulation divides it by
        # ε, so its colour is 1000× its neighbours' and nothing is averaged into it
        c, n, x = _plane_scene()
        g = torch.Generator().manual_seed(3)
        c = c.clone()
        n[..., 8:18, 4:12] = torch.tensor([1.0, 0.0, 0.0]).view(1, 3, 1, 1)
        truth = 0.35
        c[..., 8:18, 4:12] = truth + 0.2 * (torch.rand(1, 3, 10, 8, generator=g) - 0.5)
        a = torch.full_like(c, 0.5)
        a[..., 8:18, 4:12] = 0.0
        err_new = (atrous(c, n, x, albedo=a) - truth)[..., 9:17, 5:11].abs().mean()
        err_raw = (atrous(c, n, x, albedo=a, features="raw") - truth)[..., 9:17, 5:11].abs().mean()
        assert err_new < 0.7 * err_raw  # raw leaves the noise (err ≈ 0.05) as it is

    def test_an_isolated_firefly_is_clamped(self):
        c, n, x = _plane_scene()
        c = c.clone()
        c[0, :, 15, 8] = 200.0
        out = atrous(c, n, x)
        raw = atrous(c, n, x, features="raw")
        assert raw[0, :, 15, 8].min() > 50.0  # the raw filter leaves it (its colour term isolates it)
        assert out[0, :, 15, 8].max() < 5.0  # clamped against the local mean
        assert out.mean() < c.mean()  # its energy is not spread into a blotch

    def test_gradients_flow(self):
        c, n, x = _plane_scene(H=12, W=14)
        c = c.double().requires_grad_()
        m = ATrous(levels=2, per_level=True).double()
        out = m(c, n.double(), x.double())
        out.sum().backward()
        assert torch.isfinite(c.grad).all()
        assert all(torch.isfinite(p.grad).all() for p in m.parameters() if p.grad is not None)
        assert m.log_phi_position.grad.abs().sum() > 0
