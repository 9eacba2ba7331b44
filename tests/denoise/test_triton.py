"""The fused Triton path equals the torch path (run on CPU through TRITON_INTERPRET=1)."""

from __future__ import annotations

import pytest
import torch
from triton_interpreter import needs_triton, run_interpreted

from torchpt.denoise import triton_atrous as T
from torchpt.errors import ConfigError

_CODE = r"""
import sys, warnings, torch
from torchpt.denoise import atrous, triton_atrous as T
torch.manual_seed(0)

def case(B, H, W, seed):
    g = torch.Generator().manual_seed(seed)
    c = torch.rand(B, 3, H, W, generator=g) * 2
    n = torch.nn.functional.normalize(torch.randn(B, 3, H, W, generator=g), dim=1)
    x = torch.rand(B, 3, H, W, generator=g)
    return c, n, x

def check(got, ref, what):
    for i, (g, r) in enumerate(zip(got, ref)):
        assert g.dtype == r.dtype and g.shape == r.shape, (what, g.dtype, r.dtype)
        torch.testing.assert_close(g.float(), r.float(), rtol=1e-4, atol=1e-5, msg=lambda m: f"{what} level {i}: {m}")

smoke = sys.argv[1] == "--smoke"  # the first two cases only: a quick check
name = "fused"
if True:
    if True:
        # odd sizes, B = 2, steps up to 4 on a 13-row image, per-level φ's, non-contiguous
        # normal, half position, NaN/Inf colour (one centre with no valid neighbour at level 0)
        c, n, x = case(2, 13, 19, 1)
        c[0, :, 4, 5] = float("nan"); c[1, 1, 0, 0] = float("inf")
        c[1, :, 7:12, 14:19] = float("nan")
        nt = n.transpose(2, 3).contiguous().transpose(2, 3)
        kw = dict(levels=3, phi_color=0.6, phi_normal=torch.tensor([0.3, 0.2, 0.5]), phi_position=0.7, return_levels=True,
                  features="raw")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ref = atrous(c, n, x.half().float(), backend="torch", **kw).levels
            got = atrous(c, nt, x.half(), backend="triton", **kw).levels
        check(got, ref, name + " nonfinite")
        # extreme finite inputs: colour and guides up to float32's max (clamped to
        # MAX_VALUE), a NaN centre beside them (0·inf), demodulation by 1e-6, and per-level
        # φ ratios of 1e40 (beyond float32)
        c, n, x = case(1, 9, 10, 3)
        c[0, :, 4, 4] = 3e38; c[0, :, 4, 5] = -3e38; c[0, :, 5, 5] = float("nan")
        x[0, :, 2, 2] = 3e38; x[0, :, 2, 3] = -3e38; n[0, :, 6, 6] = -1e37
        kw = dict(levels=2, phi_color=1e-4, phi_normal=torch.tensor([1e-20, 1e20]), phi_position=torch.tensor([1e20, 1e-20]),
                  albedo=torch.full((1, 1, 9, 10), 1e-6), return_levels=True, features="raw")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ref = atrous(c, n, x, backend="torch", **kw).levels
            got = atrous(c, n, x, backend="triton", **kw).levels
        assert all(torch.isfinite(t).all() for t in got + ref), name + " extremes: non-finite output"
        check(got, ref, name + " extremes")
        if smoke:
            print("PASS", name, flush=True)
            sys.exit(0)
        # albedo demodulation (1 and 3 channels, NaN albedo), channels-last colour, fp16 output
        c, n, x = case(1, 11, 21, 2)
        for alb in (torch.rand(1, 1, 11, 21) + 0.05, torch.rand(1, 3, 11, 21)[:, [2, 0, 1]] + 0.05):
            alb[0, 0, 3, 3] = float("nan")
            kw = dict(levels=2, phi_color=2.0, phi_normal=0.4, phi_position=0.3, albedo=alb, color_decay=1.0,
                      features="raw")
            cl = c.contiguous(memory_format=torch.channels_last)
            check([atrous(cl, n, x, backend="triton", **kw)], [atrous(c, n, x, backend="torch", **kw)], name + " albedo")
        ref = atrous(c.half(), n, x, levels=1, backend="torch", features="raw")
        check([atrous(c.half(), n, x, levels=1, backend="triton", features="raw")], [ref], name + " fp16")
        # the scale-free features (the default): the firefly pre-pass and the per-level φ_x
        # run through the same kernel; a background region (normal 0) and a specular albedo
        c, n, x = case(1, 12, 17, 4)
        n[..., :3, :] = 0.0
        alb = torch.rand(1, 3, 12, 17) + 0.05
        alb[..., 5:7, 2:9] = 0.0
        c[0, :, 8, 8] = 40.0
        check([atrous(c, n, x, albedo=alb, levels=4, backend="triton")], [atrous(c, n, x, albedo=alb, levels=4, backend="torch")],
              name + " normalized")
        print("PASS", name, flush=True)
"""


@needs_triton
def test_fused_matches_torch_in_interpreter_smoke():
    """The kernel on the first two cases (NaN/Inf colour, B = 2, odd sizes, 3 levels, a
    partial super-row; extreme values): ~30 s on 2 cores."""
    r = run_interpreted(_CODE, "--smoke")
    assert r.returncode == 0, r.stdout + r.stderr[-4000:]
    assert r.stdout.count("PASS") == 1, r.stdout


@needs_triton
@pytest.mark.slow
def test_fused_matches_torch_in_interpreter():
    # every case: albedo (1 and 3 channels), channels-last colour, fp16, normalized features
    r = run_interpreted(_CODE, "--all")
    assert r.returncode == 0, r.stdout + r.stderr[-4000:]
    assert r.stdout.count("PASS") == 1, r.stdout


@pytest.mark.parametrize("h", [1, 7, 13, 64, 1080])
@pytest.mark.parametrize("rows", [2, 4, 8])
def test_stacked_rows_tile_every_image_row_once(h, rows):
    # level_kernel's base rows t → y(t) = (t // s)·rows·s + t % s, stacked at +k·s
    for step in (1, 2, 4, 16, 128, 2048):
        n = T.stack_base_rows(h, step, rows)
        ys = [(t // step) * rows * step + t % step + k * step for t in range(n) for k in range(rows)]
        inside = [y for y in ys if y < h]
        assert sorted(inside) == list(range(h)), (h, step, rows)
        assert len(ys) - len(inside) <= (rows - 1) * min(n, step), (h, step, rows)  # waste: the last super-row only


def test_coefficients_host_and_device_agree():
    L = 4
    host = T.coefficients(2.0, 0.3, 0.7, 0.5, L, "cpu")
    dev = T.coefficients(torch.tensor(2.0), torch.full((L,), 0.3), torch.tensor([0.7]), 0.5, L, "cpu")
    log2e = 1.4426950408889634
    sig = [(log2e / (2.0 * 0.5**i)) ** 0.5 for i in range(L + 1)]
    want = [[sig[i + 1] / sig[i], 1 / sig[i], 4.0**-i, 1.0] for i in range(L)]
    want.append([sig[0], (log2e / 0.3) ** 0.5, (log2e / 0.7) ** 0.5, 0.0])
    torch.testing.assert_close(host.table, torch.tensor(want))
    torch.testing.assert_close(dev.table, torch.tensor(want))
    assert host.levels == dev.levels == L and not host.x_ratio and not dev.x_ratio
    per_level = T.coefficients(2.0, torch.tensor([0.3, 0.6]), torch.tensor([0.7, 1.4]), 1.0, 2, "cpu")
    assert per_level.x_ratio
    torch.testing.assert_close(per_level.table[:2, 2:], torch.tensor([[1.0, 1.0], [0.125, 0.5]]))



@pytest.mark.parametrize("pc,decay", [(1e-300, 0.5), (4.0, 1e300), (4.0, 1e-300), (1e39, 2.0), (1e-300, 1e300)])
def test_coefficients_finite_for_extreme_phis(pc, decay):
    # the fused path's table, host and device built, must not overflow or divide by zero
    L = 16
    host = T.coefficients(pc, 1e-300, 1e300, decay, L, "cpu")
    dev = T.coefficients(torch.tensor(pc, dtype=torch.float64), torch.tensor(0.0), torch.tensor(float("inf")), decay, L, "cpu")
    for t in (host.table, dev.table):
        assert torch.isfinite(t).all() and (t[:, :3] > 0).all()
    torch.testing.assert_close(host.table, dev.table)

def test_auto_backend_stays_torch_on_cpu():
    from torchpt.denoise.functional import triton_wanted

    t = torch.zeros(1, 3, 4, 4)
    assert not triton_wanted("auto", [t])
    assert not triton_wanted("torch", [t])


def test_triton_not_chosen_when_phis_need_grad(monkeypatch):
    from torchpt.denoise import functional as Fn

    t = torch.zeros(1, 3, 4, 4)
    phi = torch.ones(1, requires_grad=True)
    monkeypatch.setattr(torch.Tensor, "is_cuda", property(lambda self: True))
    monkeypatch.setattr("torchpt.denoise.triton_atrous.available", lambda: True)
    assert Fn.triton_wanted("auto", [t])
    assert not Fn.triton_wanted("auto", [t, phi])
    assert not Fn.triton_wanted("auto", [t], [0.5, phi])
    with torch.no_grad():
        assert Fn.triton_wanted("auto", [t, phi])


@pytest.mark.cuda
def test_triton_cuda_matches_torch():
    if not torch.cuda.is_available():
        pytest.skip("no CUDA")
    from torchpt.denoise import atrous

    g = torch.Generator(device="cuda").manual_seed(0)
    c = torch.rand(1, 3, 67, 131, device="cuda", generator=g)
    n = torch.nn.functional.normalize(torch.randn(1, 3, 67, 131, device="cuda", generator=g), dim=1)
    x = torch.rand(1, 3, 67, 131, device="cuda", generator=g)
    for features in ("raw", "normalized"):
        b = atrous(c, n, x, levels=6, backend="torch", features=features)
        torch.testing.assert_close(atrous(c, n, x, levels=6, backend="triton", features=features), b, rtol=1e-4, atol=1e-5)


@pytest.mark.cuda
def test_triton_cuda_counts_nonfinite_pixels():
    # the count is read on a side stream once the pack kernel is done; it must still be exact
    if not torch.cuda.is_available():
        pytest.skip("no CUDA")
    from torchpt.denoise import NonFiniteInputWarning, atrous

    c = torch.rand(2, 3, 40, 50, device="cuda")
    c[0, 1, 3, 4] = float("nan")
    c[1, :, 10:12, 7] = float("inf")
    n = torch.nn.functional.normalize(torch.randn(2, 3, 40, 50, device="cuda"), dim=1)
    x = torch.rand(2, 3, 40, 50, device="cuda")
    for _ in range(3):  # back to back, as a render loop calls it
        with pytest.warns(NonFiniteInputWarning, match="3 non-finite"):
            out = atrous(c, n, x, levels=3, backend="triton")
        assert torch.isfinite(out).all()


@pytest.mark.cuda
def test_cuda_graph_replays_the_fused_call_on_refilled_inputs():
    if not torch.cuda.is_available():
        pytest.skip("no CUDA")
    from torchpt.denoise import ATrous, atrous, atrous_graph

    def frame(seed):
        g = torch.Generator(device="cuda").manual_seed(seed)
        c = torch.rand(2, 3, 45, 70, device="cuda", generator=g)
        c[1, :, 5, 6] = float("nan")
        n = torch.nn.functional.normalize(torch.randn(2, 3, 45, 70, device="cuda", generator=g), dim=1)
        return c, n, torch.rand(2, 3, 45, 70, device="cuda", generator=g), torch.rand(2, 3, 45, 70, device="cuda", generator=g) + 0.1

    c, n, x, a = frame(0)
    kw = dict(levels=4, phi_color=0.7, phi_normal=torch.tensor([0.3, 0.2, 0.5, 0.4], device="cuda"), phi_position=0.6)
    g = atrous_graph(c, n, x, albedo=a, return_levels=True, **kw)
    for seed in (0, 1, 2):
        for src, dst in zip(frame(seed), (c, n, x, a)):
            dst.copy_(src)
        out = g()
        assert out.data_ptr() == g.output.data_ptr()
        with pytest.warns(Warning):
            want = atrous(c, n, x, albedo=a, backend="triton", features="raw", return_levels=True, **kw)
        for got, ref in zip(g.levels, want.levels):
            torch.testing.assert_close(got, ref, rtol=0, atol=0)  # the same kernels
        assert int(g.nonfinite) == 1
    kw["phi_normal"].mul_(4.0)  # a tensor φ is read at replay
    with pytest.warns(Warning):
        want = atrous(c, n, x, albedo=a, backend="triton", features="raw", **kw)
        torch.testing.assert_close(g(), want, rtol=0, atol=0)
    # the Module's graph follows its parameters
    m = ATrous(levels=3, per_level=True, features="raw").cuda()
    gm = m.graph(c, n, x)
    with torch.no_grad():
        m.log_phi_color.add_(1.5)
        with pytest.warns(Warning):
            torch.testing.assert_close(gm(), m(c, n, x), rtol=1e-6, atol=1e-6)
    with pytest.raises(ConfigError, match="same device"):
        atrous_graph(c, n, x, phi_color=torch.tensor(0.5))


def test_cuda_graph_errors_on_cpu():
    from torchpt.denoise import ATrous, atrous_graph
    from torchpt.errors import ShapeError

    c = torch.rand(1, 3, 8, 8)
    with pytest.raises(ConfigError, match="atrous_graph needs CUDA tensors"):
        atrous_graph(c, c, c)
    with pytest.raises(ConfigError, match="atrous_graph needs CUDA tensors"):
        ATrous(levels=2, features="raw").graph(c, c, c)
    with pytest.raises(ShapeError, match="normal"):
        atrous_graph(c, c[..., :7], c)
    with pytest.raises(ConfigError, match="phi_color must be a positive"):
        atrous_graph(c, c, c, phi_color=-1.0)


@needs_triton
def test_default_call_compiles_one_kernel_per_distinct_level():
    # Launch specialisations of a default 5-level call, as Triton's launcher keys them for
    # sm_90: the pack kernel, level 0 (mask), the working levels 1-3 (whichever colour set
    # they read: the guide's offset is a runtime argument), and the last level (output
    # store); level, step and n_base are not specialised on. The levels before the last
    # are the same compile with and without albedo.
    pytest.importorskip("triton.backends.nvidia")
    from torchpt.bench.triton_compile import denoise_launches, specialised_source

    keys = {}
    for albedo in (True, False):
        launches = denoise_launches(96, 160, albedo)
        assert [name for name, *_ in launches] == ["pack_kernel"] + ["level_kernel"] * 5
        keys[albedo] = [specialised_source(fn, args, kwargs)[2] for _, fn, args, kwargs in launches]
    with_albedo, without = keys[True], keys[False]
    assert len(set(with_albedo)) == 4 and with_albedo[2] == with_albedo[3] == with_albedo[4]
    assert with_albedo[1:5] == without[1:5]
    assert with_albedo[0] != without[0] and with_albedo[5] != without[5]


@needs_triton
def test_image_sizes_of_one_workspace_pitch_share_every_compile():
    # Heights, widths and the caller's outer strides are runtime values: a new image size
    # (a viewer's window resized, odd crops) compiles nothing new unless its width moves
    # the workspace to another pitch (a multiple of 128 columns, a constexpr of the level
    # kernel's addressing).
    pytest.importorskip("triton.backends.nvidia")
    from torchpt.bench.triton_compile import denoise_launches, specialised_source

    def keys(h, w):
        return [specialised_source(fn, args, kwargs)[2] for _, fn, args, kwargs in denoise_launches(h, w, True)]

    base = keys(96, 160)
    for h, w in ((97, 131), (1080, 256), (1, 129), (45, 255)):
        assert keys(h, w) == base, (h, w)
    assert keys(96, 300)[1:] != base[1:]  # pitch 384: the level kernels compile again


@needs_triton
@pytest.mark.slow
def test_level_kernel_compiles_for_sm90_on_the_cpu():
    # What `torchpt bench triton-compile` times for the denoiser: a working level (the
    # launch levels 1-3 of a default call share, with and without albedo) compiles for sm_90 without a GPU and keeps
    # its sums in registers (no local-memory spills).
    from torchpt.bench.triton_compile import compile_source

    pytest.importorskip("triton.backends.nvidia")
    from torchpt.bench.triton_compile import denoise_variants

    name, src, options, launches, _ = next(v for v in denoise_variants(96, 160) if v[3] == 6)
    try:
        out = compile_source(src, options, arch=90)
    except Exception as e:  # e.g. a Triton without the NVIDIA backend
        pytest.skip(f"no sm_90 compile here: {e}")
    assert name.startswith("level_kernel") and out["seconds"] > 0 and out["ttgir_s"] > 0
    if "registers" in out:
        assert 0 < out["registers"] <= 255 and out["local_bytes"] == 0


@needs_triton
def test_a_default_call_has_four_distinct_compiles_to_make_ahead():
    # What the first CUDA call compiles at once, one thread each: the pack kernel, level 0,
    # the working levels 1-3 (one compile) and the last level; recorded on the CPU
    # (nothing runs), in the call's launch order.
    from torchpt.denoise import triton_atrous as T
    from torchpt.denoise import triton_kernels as K

    img = torch.rand(1, 3, 40, 56)
    coef = T.coefficients(4.0, 0.1, torch.full((5,), 0.1), 2.0, 5, "cpu")
    calls = []

    def call(launch):
        calls.append(1)
        return T.atrous_fused(img, img.clone(), img.clone(), img.clone(), coef, albedo_eps=1e-3, launch=launch)

    launches = T.distinct_launches(call)
    assert len(calls) == 1 and len(launches) == 4
    assert [k for k, *_ in launches] == [K.pack_kernel] + [K.level_kernel] * 3
    masks = [kw.get("HAS_MASK") for *_, kw in launches[1:]]
    finals = [kw.get("FINAL") for *_, kw in launches[1:]]
    assert masks == [True, False, False] and finals == [False, False, True]


def test_a_call_of_a_key_being_compiled_waits_for_it():
    # A warm-up started beside a render holds the key; the real call that comes meanwhile
    # waits for those compiles instead of compiling the same kernels again.
    import threading
    import time

    from torchpt.denoise import triton_atrous as T
    from torchpt.denoise.image import warm_denoiser

    key = ("test-key", time.perf_counter())
    started, finished = threading.Event(), []

    def slow_record(launch):
        started.set()
        time.sleep(0.3)
        finished.append(time.perf_counter())

    def must_not_record(launch):
        raise AssertionError("the second call recorded its launches again")

    first = threading.Thread(target=T.compile_ahead, args=(key, torch.device("cpu"), slow_record))
    first.start()
    assert started.wait(5)
    T.compile_ahead(key, torch.device("cpu"), must_not_record)
    assert finished and time.perf_counter() >= finished[0]
    first.join()
    assert warm_denoiser(64, 48, "cpu") is None  # nothing compiles off CUDA
