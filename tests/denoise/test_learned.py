"""The learned À-Trous: per-pixel φ maps in the filter, the parameter network, its weights files."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from torchpt.denoise import ATrous, DenoiseSettings, LearnedATrous, WeightsError, atrous, denoise_image
from torchpt.denoise.learned import AMPLITUDE, N_FEATURES, PRETRAINED, ParamNet, learned_model, net_features
from torchpt.denoise.safetensors_file import read_safetensors, write_safetensors
from torchpt.errors import ConfigError, ShapeError

K = [1 / 16, 1 / 4, 3 / 8, 1 / 4, 1 / 16]


def _inputs(b=1, h=12, w=10, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    c = torch.rand(b, 3, h, w, generator=g, dtype=dtype)
    n = torch.nn.functional.normalize(torch.randn(b, 3, h, w, generator=g, dtype=dtype), dim=1)
    x = torch.randn(b, 3, h, w, generator=g, dtype=dtype)
    a = torch.rand(b, 3, h, w, generator=g, dtype=dtype) * 0.8 + 0.1
    return c, n, x, a


def naive_per_pixel(c, n, x, levels, pc, pn, px, decay=0.5):
    """Per tap and level from the formula, with p's own φ's weighing p's taps (raw form)."""
    B, C, H, W = c.shape
    ys = torch.arange(H).view(H, 1).expand(H, W)
    xs = torch.arange(W).view(1, W).expand(H, W)
    for i in range(levels):
        s = 2**i
        num = torch.zeros_like(c)
        den = torch.zeros(B, 1, H, W, dtype=c.dtype)
        for a in range(5):
            for b in range(5):
                qy = (ys + (a - 2) * s).clamp(0, H - 1)
                qx = (xs + (b - 2) * s).clamp(0, W - 1)
                cq, nq, xq = c[:, :, qy, qx], n[:, :, qy, qx], x[:, :, qy, qx]
                e = (((c - cq) ** 2).sum(1, keepdim=True) / (pc[:, i : i + 1] * decay**i)
                     + ((n - nq) ** 2).sum(1, keepdim=True) / s**2 / pn[:, i : i + 1]
                     + ((x - xq) ** 2).sum(1, keepdim=True) / px[:, i : i + 1])
                w = K[a] * K[b] * torch.exp(-e)
                num += w * cq
                den += w
        c = num / den
    return c


# ------------------------------------------------------------------- per-pixel φ maps
def test_per_pixel_maps_match_a_naive_reference():
    c, n, x, _ = _inputs(b=2, h=11, w=9)
    g = torch.Generator().manual_seed(3)
    pc, pn, px = (torch.rand(2, 3, 11, 9, generator=g, dtype=torch.float64) * k + 0.05 for k in (2.0, 0.5, 3.0))
    got = atrous(c, n, x, levels=3, features="raw", phi_color=pc, phi_normal=pn, phi_position=px)
    want = naive_per_pixel(c, n, x, 3, pc, pn, px)
    assert torch.allclose(got, want, atol=1e-10, rtol=1e-10)
    # ... and the maps matter: the mean φ's give another image
    flat = atrous(c, n, x, levels=3, features="raw", phi_color=pc.mean(), phi_normal=pn.mean(), phi_position=px.mean())
    assert (flat - got).abs().max() > 1e-3


@pytest.mark.parametrize("features", ["raw", "normalized"])
@pytest.mark.parametrize("with_variance", [False, True])
def test_constant_maps_equal_per_level_phis(features, with_variance):
    c, n, x, a = _inputs(b=2, h=14, w=13)
    var = torch.rand(2, 1, 14, 13, dtype=torch.float64) if with_variance else None
    per = dict(phi_color=torch.tensor([3.0, 2, 1, 0.5], dtype=torch.float64),
               phi_normal=torch.tensor([0.1, 0.2, 0.3, 0.4], dtype=torch.float64),
               phi_position=torch.tensor([1.0, 2, 3, 4], dtype=torch.float64),
               sigma_luminance=torch.tensor([4.0, 3, 2, 1], dtype=torch.float64))
    maps = {k: v.view(1, 4, 1, 1).expand(2, 4, 14, 13).clone() for k, v in per.items()}
    ref = atrous(c, n, x, albedo=a, variance=var, features=features, levels=4, **per)
    got = atrous(c, n, x, albedo=a, variance=var, features=features, levels=4, **maps)
    assert torch.allclose(got, ref, atol=1e-12, rtol=1e-12)


def test_maps_with_nonfinite_colour_match_scalars():
    c, n, x, _ = _inputs(h=10, w=10)
    c[0, :, 3, 4] = float("nan")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = atrous(c, n, x, phi_color=2.0, levels=3)
        got = atrous(c, n, x, phi_color=torch.full((1, 3, 10, 10), 2.0, dtype=torch.float64), levels=3)
    assert torch.isfinite(got).all() and torch.allclose(got, ref, atol=1e-12)


def test_map_shapes_and_backend_are_checked():
    c, n, x, _ = _inputs(h=8, w=8)
    with pytest.raises(ShapeError, match="phi_color"):
        atrous(c, n, x, levels=3, phi_color=torch.ones(1, 2, 8, 8, dtype=torch.float64))  # 2 planes < 3 levels
    with pytest.raises(ShapeError, match="phi_normal"):
        atrous(c, n, x, levels=2, phi_normal=torch.ones(1, 2, 8, 7, dtype=torch.float64))  # W differs
    with pytest.raises(ConfigError, match="positive"):
        atrous(c, n, x, levels=2, phi_color=-torch.ones(1, 2, 8, 8, dtype=torch.float64))
    with pytest.raises(ConfigError, match="needs CUDA"):  # the fused kernels take maps, on CUDA
        atrous(c.float(), n.float(), x.float(), levels=2, backend="triton", phi_color=torch.ones(1, 2, 8, 8))


def test_gradcheck_through_per_pixel_maps():
    c, n, x, a = _inputs(h=6, w=5)
    pc = torch.rand(1, 2, 6, 5, dtype=torch.float64) + 0.5
    pc.requires_grad_(True)
    c.requires_grad_(True)
    px = torch.rand(1, 2, 6, 5, dtype=torch.float64, requires_grad=True)

    def f(c_, pc_, px_):
        return atrous(c_, n, x, albedo=a, levels=2, features="raw", phi_color=pc_, phi_position=px_ + 0.5)

    assert torch.autograd.gradcheck(f, (c, pc, px), eps=1e-6, atol=1e-5)


# ------------------------------------------------------------------- the network
def test_paramnet_shapes_and_ranges():
    net = ParamNet(levels=4, width=8, downsample=2)
    torch.nn.init.normal_(net.head.weight, std=3.0)  # far from the zero start, to see the bounds
    f = torch.randn(2, N_FEATURES, 37, 29) * 10
    with torch.no_grad():
        logm, blend = net(f)
    assert logm.shape == (2, 12, 37, 29) and blend.shape == (2, 5, 37, 29)
    assert float(logm.abs().max()) <= AMPLITUDE + 1e-6 and float(logm.abs().max()) > 1.0
    assert (blend >= 0).all() and torch.allclose(blend.sum(1), torch.ones(2, 37, 29), atol=1e-5)


def test_features_are_scale_free():
    c, n, x, a = _inputs(h=16, w=16, dtype=torch.float32)
    f = net_features(c, n, x, a)
    assert f.shape == (1, N_FEATURES, 16, 16) and torch.isfinite(f).all()
    # a scene scaled by 25 and lit 3x brighter has the same features
    assert torch.allclose(net_features(3 * c, n, 25 * x, a), f, atol=1e-4)


def test_untrained_model_is_the_default_filter_blended():
    c, n, x, a = _inputs(h=16, w=14, dtype=torch.float32)
    m = LearnedATrous(levels=3, width=8)
    maps = m.parameter_maps(c, n, x, a)
    for k in ("phi_color", "phi_normal", "phi_position"):
        assert torch.allclose(maps[k], torch.full_like(maps[k], maps[k].flatten()[0].item()))
    w_last = math.exp(4.0) / (math.exp(4.0) + 3)
    assert torch.allclose(maps["blend"][:, -1], torch.full_like(maps["blend"][:, -1], w_last), atol=1e-6)


def test_module_equals_the_function_it_composes():
    c, n, x, a = _inputs(h=18, w=15, dtype=torch.float32)
    m = LearnedATrous(levels=3, width=8)
    torch.nn.init.normal_(m.net.head.weight, std=0.5)
    maps = m.parameter_maps(c, n, x, a)
    blend = maps.pop("blend")
    res = atrous(c, n, x, albedo=a, levels=3, return_levels=True, backend="torch", **maps)
    want = blend[:, :1] * c + sum(blend[:, i + 1 : i + 2] * lv for i, lv in enumerate(res.levels))
    assert torch.allclose(m(c, n, x, a), want, atol=1e-6)


def test_gradcheck_of_the_model_float64():
    """Through the features, the network, the maps and the filter: to the colour and to
    the head's weights (the ones training moves first)."""
    c, n, x, a = _inputs(h=6, w=6)
    m = LearnedATrous(levels=2, width=4, downsample=1).double()
    torch.nn.init.normal_(m.net.head.weight, std=0.3)
    weight = m.net.head.weight.detach().clone().requires_grad_(True)
    c = c.requires_grad_(True)

    def f(c_, w_):
        return torch.func.functional_call(m, {"net.head.weight": w_}, (c_, n, x, a))

    assert torch.autograd.gradcheck(f, (c, weight), eps=1e-6, atol=1e-5)


# ------------------------------------------------------------------- weights files
def test_pretrained_loads_from_both_constructors():
    m = LearnedATrous.pretrained()
    assert not m.training and m.levels >= 1
    assert ATrous.pretrained().state()["config"] == m.state()["config"]
    assert PRETRAINED.suffix == ".safetensors"
    assert PRETRAINED.stat().st_size < 200_000  # a small file in the package


#: Sums (float64) of the shipped tensors and the shipped model's float64 output on
#: _golden_inputs(): figures of the weights as first trained (saved then by torch.save).
GOLDEN_SUMS = {"body.0.weight": -43.798914835628, "body.0.bias": 0.478666758514, "body.2.weight": 55.290678920668,
               "body.2.bias": 0.208344179206, "body.4.weight": 95.15004908849, "body.4.bias": 2.12296148017,
               "head.weight": -0.9977601664, "head.bias": 4.191893515177}
GOLDEN_OUT = {"sum": 749.2363042256607, "sum_sq": 1167.5903032207627,
              (3, 5): [2.192410330408, 2.071390050958, 2.118992702291],
              (10, 2): [0.567822151196, 3.303135859567, 1.268123564957]}


def _golden_inputs():
    g = torch.Generator().manual_seed(1234)
    c = torch.rand(1, 3, 16, 12, generator=g, dtype=torch.float64) * 2
    n = torch.nn.functional.normalize(torch.randn(1, 3, 16, 12, generator=g, dtype=torch.float64), dim=1)
    x = torch.randn(1, 3, 16, 12, generator=g, dtype=torch.float64)
    a = torch.rand(1, 3, 16, 12, generator=g, dtype=torch.float64) * 0.8 + 0.1
    return c, n, x, a


def test_pretrained_gives_the_golden_output():
    m = ATrous.pretrained()
    assert m.state()["config"] == {"levels": 5, "width": 24, "downsample": 2}
    sd = m.net.state_dict()
    assert set(sd) == set(GOLDEN_SUMS) and all(v.dtype == torch.float32 for v in sd.values())
    for k, want in GOLDEN_SUMS.items():
        assert abs(sd[k].double().sum().item() - want) < 1e-9, k
    with torch.no_grad():
        out = m.double()(*_golden_inputs())
    assert abs(out.sum().item() - GOLDEN_OUT["sum"]) < 1e-6
    assert abs(out.square().sum().item() - GOLDEN_OUT["sum_sq"]) < 1e-6
    for (y, x), want in ((k, v) for k, v in GOLDEN_OUT.items() if isinstance(k, tuple)):
        assert torch.allclose(out[0, :, y, x], torch.tensor(want, dtype=torch.float64), rtol=0, atol=1e-6)


def test_save_load_roundtrip(tmp_path):
    m = LearnedATrous(levels=3, width=6, downsample=1)
    torch.nn.init.normal_(m.net.head.weight)
    p = m.save(tmp_path / "w.safetensors")
    m2 = LearnedATrous.load(p)
    assert m2.state()["config"] == {"levels": 3, "width": 6, "downsample": 1}
    assert read_safetensors(p).metadata == {"format": "torchpt-learned-atrous", "version": "1", "levels": "3",
                                            "width": "6", "downsample": "1"}
    c, n, x, a = _inputs(h=10, w=10, dtype=torch.float32)
    assert torch.equal(m(c, n, x, a), m2(c, n, x, a))


def _weights(tmp_path, name, tensors, metadata):
    p = tmp_path / f"{name}.safetensors"
    write_safetensors(p, tensors, metadata)
    return p


def test_bad_weight_files_are_refused(tmp_path):
    with pytest.raises(WeightsError, match="not found"):
        LearnedATrous.load(tmp_path / "missing.safetensors")
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a weights file at all")
    with pytest.raises(WeightsError, match="junk.safetensors: not a safetensors file"):
        LearnedATrous.load(junk)
    good = LearnedATrous(levels=3, width=6)
    sd, meta = good.state()["state_dict"], good.metadata()
    cases = {
        "format": (sd, {**meta, "format": "something-else"}, "not a learned"),
        "nometa": (sd, None, "not a learned"),
        "version": (sd, {**meta, "version": "99"}, "version '99'"),
        "extra": (sd, {**meta, "step": "3"}, "metadata 'step' is not one of"),
        "missing": (sd, {k: v for k, v in meta.items() if k != "width"}, "'width'.*missing"),
        "number": (sd, {**meta, "width": "6.0"}, "'width' must be a whole number"),
        "fit": (sd, {**meta, "width": "7"}, "do not fit"),
        "finite": ({k: v.clone().fill_(float("nan")) if k == "head.bias" else v for k, v in sd.items()}, meta,
                   "non-finite values in head.bias"),
        "levels": (sd, {**meta, "levels": "99"}, "levels"),
        "unknown": ({**sd, "head.extra": torch.zeros(2)}, meta, "do not fit"),
    }
    for name, (tensors, metadata, message) in cases.items():
        p = _weights(tmp_path, name, tensors, metadata)
        with pytest.raises(WeightsError, match=message) as e:
            LearnedATrous.load(p)
        assert str(e.value).startswith(str(p)), name
    # a torch.save (pickle) file is never unpickled: refused, with a hint
    pickled = tmp_path / "old.pt"
    torch.save(good.state(), pickled)
    with pytest.raises(WeightsError, match="old.pt: not a safetensors file.*torch.save file") as e:
        LearnedATrous.load(pickled)
    assert "Traceback" not in str(e.value)


def test_settings_select_the_learned_model(tmp_path):
    with pytest.raises(ConfigError, match="denoise.model"):
        DenoiseSettings(model="unet")
    with pytest.raises(ConfigError, match="denoise.weights"):
        DenoiseSettings(weights="w.safetensors")  # only with model: learned
    c, n, x, a = (t[0].permute(1, 2, 0).float() for t in _inputs(h=16, w=16))
    out = denoise_image(c, n, x, a, settings=DenoiseSettings(model="learned"))
    bchw = [t.permute(2, 0, 1).unsqueeze(0) for t in (c, n, x, a)]
    with torch.no_grad():
        want = learned_model()(*bchw)[0].permute(1, 2, 0)
    assert torch.equal(out, want)
    with pytest.raises(WeightsError, match="nope.safetensors"):
        denoise_image(c, n, x, a, settings=DenoiseSettings(model="learned", weights=str(tmp_path / "nope.safetensors")))


# ------------------------------------------------------------------- it denoises
def _psnr(img, ref):
    from torchpt.bench.denoise_quality import score_psnr

    return score_psnr(img.numpy(), ref.numpy())


def test_pretrained_beats_noisy_and_the_defaults_on_a_held_out_procedural_scene(tmp_path):
    """A procedural scene of a seed range never trained on (training uses 0 … 999,
    validation 1000 …), rendered at 2 spp against 128 spp."""
    from torchpt.api import denoise_inputs, render
    from torchpt.io.loaders import load_scene
    from torchpt.training.procedural import write_scene

    torch.manual_seed(0)
    scene = load_scene(write_scene(5003, tmp_path, (32, 32)))
    res = render(scene, spp=2, seed=1, device="cpu")
    ref = render(scene, spp=128, seed=2, device="cpu").color
    inp = denoise_inputs(res)
    learned = denoise_image(inp["color"], inp["normal"], inp["position"], inp["albedo"],
                            settings=DenoiseSettings(model="learned"))
    default = denoise_image(inp["color"], inp["normal"], inp["position"], inp["albedo"])
    p_noisy, p_default, p_learned = _psnr(inp["color"], ref), _psnr(default, ref), _psnr(learned, ref)
    assert p_learned > p_noisy + 3.0, (p_noisy, p_default, p_learned)
    assert p_learned > p_default, (p_noisy, p_default, p_learned)
    assert np.isfinite(learned.numpy()).all()


def test_bench_timing_tiles_the_data_and_times_each_method():
    from torchpt.bench.denoise_quality import time_full_size

    c, n, x, a = (t[0].permute(1, 2, 0).float().numpy() for t in _inputs(h=16, w=16))
    data = {"color4": c, "normal": n, "position": x, "albedo": a}
    rows = time_full_size(data, (40, 30), "cpu", 1, log=lambda m: None)
    methods = [r["method"] for r in rows]
    assert "defaults, cpu" in methods and "learned, cpu" in methods
    assert all(r["seconds"] > 0 for r in rows)
