"""The fused Triton path with per-pixel φ maps and the per-pixel blend (what the learned
model hands the filter) equals the torch reference: on CPU through TRITON_INTERPRET=1,
on CUDA with ``-m cuda``. Also that the learned model takes the fused path where it
applies (the profiler labels ``atrous:fused`` / ``atrous:level`` count the calls of each
path), and the host-side pieces (:func:`pixel_factors`, ``blend`` in :func:`atrous`)."""

from __future__ import annotations

import concurrent.futures
import math

import pytest
import torch
from torch.profiler import ProfilerActivity, profile
from triton_interpreter import needs_triton, run_interpreted

from torchpt.denoise import LearnedATrous, atrous
from torchpt.denoise import triton_atrous as T
from torchpt.denoise.params import PHI_MAX, PHI_MIN
from torchpt.errors import ConfigError, ShapeError

LOG2E = 1.4426950408889634

_CODE = r"""
import sys, warnings, torch
from torch.profiler import ProfilerActivity, profile
from torchpt.denoise import LearnedATrous, atrous
from torchpt.denoise.features import FIREFLY_LEVELS

def case(B, H, W, seed):
    g = torch.Generator().manual_seed(seed)
    c = torch.rand(B, 3, H, W, generator=g) * 2
    n = torch.nn.functional.normalize(torch.randn(B, 3, H, W, generator=g), dim=1)
    x = torch.rand(B, 3, H, W, generator=g) * 4
    a = torch.rand(B, 3, H, W, generator=g) * 0.9 + 0.05
    return c, n, x, a, g

def models(levels, seed):
    # a head far from its zero start: every φ multiplier and blend weight varies per pixel
    torch.manual_seed(seed)
    fused = LearnedATrous(levels=levels, width=8, backend="triton")
    torch.nn.init.normal_(fused.net.head.weight, std=1.0)
    ref = LearnedATrous(levels=levels, width=8, backend="torch")
    ref.load_state_dict(fused.state_dict())
    return fused.eval(), ref.eval()

def check(got, ref, what):
    assert got.dtype == ref.dtype and got.shape == ref.shape, (what, got.dtype, ref.dtype, got.shape)
    assert torch.isfinite(got).all(), what + ": non-finite output"
    torch.testing.assert_close(got.float(), ref.float(), rtol=1e-4, atol=1e-5, msg=lambda m: f"{what}: {m}")

def labels(fn):
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        out = fn()
    names = [e.name for e in prof.events()]
    return out, {k: names.count(k) for k in ("learned:network", "atrous:fused", "atrous:level")}

def learned(B, H, W, L, seed, albedo, what):
    c, n, x, a, g = case(B, H, W, seed)
    c[0, :, 2, 3] = float("nan")
    c[B - 1, 1, H - 1, W - 2] = float("inf")
    a = a if albedo else None
    fused, ref = models(L, seed)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        want, on_ref = labels(lambda: ref(c, n, x, a))
        got, on_fused = labels(lambda: fused(c, n, x, a))
    check(got, want, what)
    pre = min(L, FIREFLY_LEVELS)
    # network -> fused filter (pre-pass and main pass) with the blend inside: no reference level
    assert on_fused == {"learned:network": 1, "atrous:fused": 2, "atrous:level": 0}, on_fused
    assert on_ref == {"learned:network": 1, "atrous:fused": 0, "atrous:level": pre + L}, on_ref

def direct(B, H, W, L, seed, what):
    # per-pixel maps and a blend straight into atrous (raw: no pre-pass)
    c, n, x, a, g = case(B, H, W, seed)
    maps = {k: torch.rand(B, L, H, W, generator=g) * s + 0.05
            for k, s in (("phi_color", 2.0), ("phi_normal", 0.5), ("phi_position", 3.0))}
    wb = torch.softmax(torch.randn(B, L + 1, H, W, generator=g) * 2, 1)
    kw = dict(levels=L, features="raw", albedo=a, blend=wb, **maps)
    check(atrous(c, n, x, backend="triton", **kw), atrous(c, n, x, backend="torch", **kw), what)

mode = sys.argv[1]
if mode == "--quick":
    # one program per launch (the interpreter takes ~2 s for each): the learned model at
    # one level (the levels after the first are in --all)
    learned(1, 7, 9, 1, 0, True, "learned quick")
    print("PASS", flush=True)
    sys.exit(0)

# odd sizes, B = 2, steps up to 4 (a partial super-row), with and without albedo
learned(2, 19, 23, 3, 1, True, "learned albedo")
learned(2, 19, 23, 3, 2, False, "learned no albedo")
direct(2, 19, 23, 3, 6, "per-pixel")

# extreme per-pixel φ maps, beyond the clamp both ways (log-uniform 1e-30 … 1e30), with a
# per-level φ_n and scalar φ_c beside them, unnormalised blend weights, NaN colour
c, n, x, a, g = case(1, 13, 17, 3)
c[0, :, 5, 6] = float("nan")
L = 3
def extreme():
    return torch.exp((torch.rand(1, L, 13, 17, generator=g) * 2 - 1) * 69.0)
wb = torch.rand(1, L + 1, 13, 17, generator=g) * 3
wb[0, :, 4, 4] = torch.tensor([1e3, 0.0, 1e-3, 2.0])
all_maps = dict(phi_color=extreme(), phi_normal=extreme(), phi_position=extreme())
mixed = dict(phi_color=0.3, phi_normal=torch.tensor([0.1, 1e-25, 1e25]), phi_position=extreme())
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    for features in ("raw", "normalized"):
        for name, maps in (("maps", all_maps), ("mixed", mixed)):
            kw = dict(maps, levels=L, features=features, albedo=a, blend=wb)
            check(atrous(c, n, x, backend="triton", **kw), atrous(c, n, x, backend="torch", **kw),
                  f"extreme {name} + blend, {features}")
    # every level of the per-pixel filter, no blend
    kw = dict(all_maps, levels=L, features="raw", albedo=a, return_levels=True)
    for i, (gl, wl) in enumerate(zip(atrous(c, n, x, backend="triton", **kw).levels,
                                     atrous(c, n, x, backend="torch", **kw).levels)):
        check(gl, wl, f"extreme maps, level {i + 1}")

# a blend with per-level φ's (the scalar kernels' BLEND), half-precision colour
c, n, x, a, g = case(1, 11, 14, 4)
wb = torch.softmax(torch.randn(1, 3, 11, 14, generator=g), 1)
kw = dict(levels=2, phi_color=torch.tensor([0.5, 2.0]), phi_normal=0.2, phi_position=0.4, blend=wb, features="raw")
check(atrous(c.half(), n, x, backend="triton", **kw), atrous(c.half(), n, x, backend="torch", **kw), "blend fp16")
print("PASS", flush=True)
"""


@needs_triton
def test_learned_model_runs_fused_in_interpreter_quick():
    """The learned model (1 level, 1×7×9 with albedo and a NaN pixel) on the fused path
    equals the torch reference and runs network → 2 fused calls (pre-pass, main) with no
    reference level: ~8 s on 2 cores."""
    r = run_interpreted(_CODE, "--quick")
    assert r.returncode == 0, r.stdout + r.stderr[-4000:]
    assert r.stdout.count("PASS") == 1, r.stdout


@needs_triton
@pytest.mark.slow
def test_per_pixel_fused_matches_torch_in_interpreter():
    # the learned model and per-pixel maps + blend: B = 2, 19×23, 3 levels, with and
    # without albedo; extreme φ maps (blend and every level); the blend with per-level
    # φ's, fp16 colour: ~5 min on 2 cores
    r = run_interpreted(_CODE, "--all", timeout=1800)
    assert r.returncode == 0, r.stdout + r.stderr[-4000:]
    assert r.stdout.count("PASS") == 1, r.stdout


# ------------------------------------------------------------------- host side, no kernels
def _labels(fn) -> dict[str, int]:
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        fn()
    names = [e.name for e in prof.events()]
    return {k: names.count(k) for k in ("learned:network", "atrous:fused", "atrous:level")}


def test_learned_model_backend_is_checked_and_shown():
    assert "backend='auto'" in repr(LearnedATrous(levels=2, width=4))
    assert "backend='torch'" in repr(LearnedATrous(levels=2, width=4, backend="torch"))
    with pytest.raises(ConfigError, match="backend must be one of"):
        LearnedATrous(levels=2, width=4, backend="cuda")


def test_learned_model_with_grad_keeps_the_reference(monkeypatch):
    # training: the maps need a gradient, so "auto" must not pick the kernels (no backward)
    from torchpt.denoise import functional as Fn

    c = torch.rand(1, 3, 4, 4)
    maps = LearnedATrous(levels=2, width=4).parameter_maps(c, c, c)
    assert maps["phi_color"].requires_grad
    monkeypatch.setattr(torch.Tensor, "is_cuda", property(lambda self: True))
    monkeypatch.setattr("torchpt.denoise.triton_atrous.available", lambda: True)
    assert not Fn.triton_wanted("auto", [c, maps["blend"]], [maps["phi_color"]])
    with torch.no_grad():
        maps = LearnedATrous(levels=2, width=4).parameter_maps(c, c, c)
    assert Fn.triton_wanted("auto", [c, maps["blend"]], [maps["phi_color"], maps["phi_normal"]])


def test_pixel_factors_follow_the_formula():
    b, L, h, w = 2, 3, 5, 4
    g = torch.Generator().manual_seed(0)
    pc = torch.rand(b, L + 1, h, w, generator=g) + 0.1  # more planes than levels: the first L count
    px = torch.rand(b, L, h, w, generator=g) + 0.1
    pn = torch.tensor([0.1, 0.2, 0.4])
    f = T.pixel_factors(pc, pn, px, 0.5, L, b, h, w, "cpu")
    assert f.maps.shape == (b, L, 3, h, w) and f.maps.dtype == torch.float32 and f.maps.is_contiguous()
    assert f.levels == L and not f.x_ratio
    for i in range(L):
        torch.testing.assert_close(f.maps[:, i, 0], LOG2E / (pc[:, i] * 0.5**i), rtol=1e-6, atol=0)
        torch.testing.assert_close(f.maps[:, i, 1], torch.full((b, h, w), LOG2E / (4.0**i * float(pn[i]))),
                                   rtol=1e-6, atol=0)
        torch.testing.assert_close(f.maps[:, i, 2], LOG2E / px[:, i], rtol=1e-6, atol=0)
    # features unscaled: every scale and ratio of the table is 1 (the last row is the pack's)
    want = torch.ones(L + 1, 4)
    want[L, 3] = 0.0
    assert torch.equal(f.table, want)


@pytest.mark.parametrize("value", [0.0, 1e-300, 1e300, float("inf")])
def test_pixel_factors_finite_and_positive_for_extreme_phis(value):
    # as on the torch path, every φ acts as its bound beyond [PHI_MIN, PHI_MAX]
    L = 16
    m = torch.full((1, L, 2, 3), value, dtype=torch.float64)
    f = T.pixel_factors(m, value if math.isfinite(value) else 1e300, m, 1e-300 if value > 1 else 1e300, L, 1, 2, 3,
                        "cpu").maps
    assert torch.isfinite(f).all() and (f > 0).all() and (f >= LOG2E / PHI_MAX / 4.0**15 * 0.99).all()
    assert (f <= LOG2E / PHI_MIN * 1.01).all()


def _inputs(b=2, h=9, w=11, seed=0):
    g = torch.Generator().manual_seed(seed)
    c = torch.rand(b, 3, h, w, generator=g, dtype=torch.float64)
    n = torch.nn.functional.normalize(torch.randn(b, 3, h, w, generator=g, dtype=torch.float64), dim=1)
    x = torch.randn(b, 3, h, w, generator=g, dtype=torch.float64)
    return c, n, x, g


@pytest.mark.parametrize("features", ["raw", "normalized"])
def test_blend_is_the_weighted_sum_of_input_and_levels(features):
    c, n, x, g = _inputs()
    c[0, :, 3, 3] = float("nan")
    a = torch.rand(2, 3, 9, 11, generator=g, dtype=torch.float64) + 0.1
    pc = torch.rand(2, 3, 9, 11, generator=g, dtype=torch.float64) + 0.2
    wb = torch.rand(2, 4, 9, 11, generator=g, dtype=torch.float64)
    kw = dict(albedo=a, levels=3, features=features, phi_color=pc, warn_nonfinite=False)
    lv = atrous(c, n, x, return_levels=True, **kw).levels
    want = wb[:, :1] * torch.nan_to_num(c, nan=0.0) + sum(wb[:, i + 1 : i + 2] * t for i, t in enumerate(lv))
    got = atrous(c, n, x, blend=wb, **kw)
    assert torch.allclose(got, want, rtol=1e-12, atol=1e-12)
    one_hot = torch.zeros_like(wb)
    one_hot[:, 3] = 1.0
    assert torch.equal(atrous(c, n, x, blend=one_hot, **kw), lv[-1])


def test_blend_arguments_are_checked():
    c, n, x, _ = _inputs(b=1, h=6, w=5)
    with pytest.raises(ShapeError, match="blend: expected 4 channels"):
        atrous(c, n, x, levels=3, blend=torch.ones(1, 3, 6, 5, dtype=torch.float64))
    with pytest.raises(ShapeError, match="blend"):
        atrous(c, n, x, levels=3, blend=torch.ones(1, 4, 6, 4, dtype=torch.float64))
    with pytest.raises(ConfigError, match="blend or return_levels"):
        atrous(c, n, x, levels=3, blend=torch.ones(1, 4, 6, 5, dtype=torch.float64), return_levels=True)


@needs_triton
def test_atrous_fused_checks_its_per_pixel_arguments():
    # the shapes are checked before any launch
    img = torch.zeros(1, 3, 6, 5)
    f = T.pixel_factors(1.0, 1.0, 1.0, 1.0, 2, 1, 6, 4, "cpu")  # W = 4, not 5
    with pytest.raises(ValueError, match="pixel factors"):
        T.atrous_fused(img, img, img, None, f, albedo_eps=1e-3)
    f = T.pixel_factors(1.0, 1.0, 1.0, 1.0, 2, 1, 6, 5, "cpu")
    with pytest.raises(ValueError, match="blend"):
        T.atrous_fused(img, img, img, None, f, albedo_eps=1e-3, blend=torch.ones(1, 2, 6, 5))
    with pytest.raises(ValueError, match="blend"):
        T.atrous_fused(img, img, img, None, f, albedo_eps=1e-3, blend=torch.ones(1, 3, 6, 5), return_levels=True)


@needs_triton
@pytest.mark.slow
def test_per_pixel_level_kernels_compile_for_sm90_without_spills():
    # The per-pixel form holds 3 more factors per stacked pixel; level 0 (the mask, all 25
    # taps) is the one nearest the register limit. ~30 s on 2 cores.
    pytest.importorskip("triton.backends.nvidia")
    from torchpt.bench.triton_compile import compile_source, denoise_launches, specialised_source

    launches = [(fn, a, kw) for name, fn, a, kw in denoise_launches(96, 160, True, 3, learned=True)
                if name == "level_kernel"]
    assert [kw["PIXEL_PHI"] and kw["BLEND"] for _, _, kw in launches] == [True] * 3
    for fn, args, kwargs in (launches[0], launches[-1]):  # level 0; the last level (output store)
        try:
            out = compile_source(*specialised_source(fn, args, kwargs)[:2], arch=90)
        except Exception as e:  # e.g. a Triton without the NVIDIA backend
            pytest.skip(f"no sm_90 compile here: {e}")
        if "registers" in out:
            assert 0 < out["registers"] <= 255 and out["local_bytes"] == 0, out


# ------------------------------------------------------------------- CUDA
@pytest.mark.cuda
def test_learned_model_cuda_fused_matches_torch():
    """The shipped model on a GPU: "auto" takes the fused path (network → 2 fused calls,
    no reference level) and equals the torch reference to 1e-4 (odd sizes, B = 2, NaN/Inf
    pixels, with and without albedo, fp32 and fp16 inputs)."""
    if not torch.cuda.is_available():
        pytest.skip("no CUDA")
    fused = LearnedATrous.pretrained("cuda")
    ref = LearnedATrous.pretrained("cuda", backend="torch")
    g = torch.Generator(device="cuda").manual_seed(0)
    c = torch.rand(2, 3, 67, 131, device="cuda", generator=g) * 2
    c[0, :, 5, 7] = float("nan")
    c[1, 2, 30:33, 40] = float("inf")
    n = torch.nn.functional.normalize(torch.randn(2, 3, 67, 131, device="cuda", generator=g), dim=1)
    x = torch.rand(2, 3, 67, 131, device="cuda", generator=g) * 5
    a = torch.rand(2, 3, 67, 131, device="cuda", generator=g) * 0.9 + 0.05
    cases = [(albedo, dtype, tol) for albedo in (a, None) for dtype, tol in ((torch.float32, 1e-4), (torch.float16, 1e-3))]

    def inputs(albedo, dtype):
        return c.to(dtype), n.to(dtype), x.to(dtype), None if albedo is None else albedo.to(dtype)

    def warm(albedo, dtype, tol):  # (its non-finite warnings are the test's warnings)
        with torch.no_grad():
            fused(*inputs(albedo, dtype))
        torch.cuda.synchronize()

    # The cases' kernels compile side by side (Triton's compiler releases the GIL): the
    # test is bound by compiles, one core each.
    with concurrent.futures.ThreadPoolExecutor(len(cases)) as pool:
        for f in [pool.submit(warm, *case) for case in cases]:
            f.result()
    for albedo, dtype, tol in cases:
        ins = inputs(albedo, dtype)
        with torch.no_grad(), pytest.warns(Warning):
            want = ref(*ins)
            on = _labels(lambda: fused(*ins))
            got = fused(*ins)
        assert on == {"learned:network": 1, "atrous:fused": 2, "atrous:level": 0}, on
        assert got.dtype == dtype and torch.isfinite(got).all()
        torch.testing.assert_close(got.float(), want.float(), rtol=tol, atol=1e-5)


def test_learned_graph_needs_cuda_tensors():
    m = LearnedATrous.pretrained("cpu")
    c = torch.rand(1, 3, 8, 8)
    with pytest.raises(ConfigError, match="CUDA tensors"):
        m.graph(c, c, c)
    with pytest.raises(ConfigError, match="fused kernels"):
        LearnedATrous.pretrained("cpu", backend="torch").graph(c, c, c)


@pytest.mark.cuda
def test_learned_graph_replays_the_call_on_refilled_inputs():
    # The captured call (network, maps, pre-pass, levels, blend) gives the eager call's
    # image for each frame written into its inputs, and follows the network's weights.
    if not torch.cuda.is_available():
        pytest.skip("no CUDA")

    def frame(seed):
        g = torch.Generator(device="cuda").manual_seed(seed)
        c = torch.rand(1, 3, 45, 70, device="cuda", generator=g) * 2
        n = torch.nn.functional.normalize(torch.randn(1, 3, 45, 70, device="cuda", generator=g), dim=1)
        x = torch.rand(1, 3, 45, 70, device="cuda", generator=g) * 5
        return c, n, x, torch.rand(1, 3, 45, 70, device="cuda", generator=g) * 0.9 + 0.05

    m = LearnedATrous.pretrained("cuda")
    c, n, x, a = frame(0)
    g = m.graph(c, n, x, a)
    assert g.nonfinite is None
    with torch.no_grad():
        for seed in (0, 1, 2):
            for src, dst in zip(frame(seed), (c, n, x, a)):
                dst.copy_(src)
            out = g()
            assert out.data_ptr() == g.output.data_ptr()
            torch.testing.assert_close(out, m(c, n, x, a), rtol=1e-5, atol=1e-6)
        m.net.head.bias.add_(0.5)  # weights are read at replay
        torch.testing.assert_close(g(), m(c, n, x, a), rtol=1e-5, atol=1e-6)
