"""The viewer's state logic without a browser: accumulation, resets, edits and the
frames drawn from the current samples."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

import torchpt
from torchpt.api import denoise_inputs
from torchpt.camera import camera_constants
from torchpt.config import RenderSettings
from torchpt.denoise import DenoiseSettings, denoise_image
from torchpt.errors import ConfigError, SceneError
from torchpt.tonemap import tonemap
from torchpt.view import VIEWS, Accumulator, CameraPose, Compositor, DisplaySettings

W, H = 24, 16


def scene(width=W, height=H, **camera):
    s = torchpt.load_scene("cornell")
    s.camera = dataclasses.replace(s.camera, width=width, height=height, **camera)
    return s


def accumulate(acc: Accumulator, spp: int) -> None:
    while acc.spp < spp:
        acc.step(max_spp=spp - acc.spp)
    assert acc.spp == spp


def test_accumulation_is_torchpt_render():
    """After N samples the viewer holds exactly what torchpt.render gives for N spp."""
    acc = Accumulator(scene(), device="cpu")
    acc.batch_spp = 2
    accumulate(acc, 3)
    got = acc.snapshot()
    ref = torchpt.render(scene(), spp=3, device="cpu")
    assert got.spp == 3
    torch.testing.assert_close(got.color, ref.color, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(got.variance, ref.variance, rtol=1e-4, atol=1e-7)
    for name in ("albedo", "normal", "position", "depth", "material"):
        torch.testing.assert_close(got.aovs[name], ref.aovs[name], rtol=1e-5, atol=1e-6)


@pytest.mark.slow  # 16k-pixel batches: seconds on a CPU
def test_tiled_pass_when_one_sample_is_over_the_budget():
    settings = RenderSettings(memory_budget_mb=1)  # 1024 paths: tiles of tracer.min_tile_pixels
    acc = Accumulator(scene(130, 128), settings, device="cpu")
    acc.step()
    assert acc.spp == 0  # one tile done, not the whole pass
    acc.step()
    assert acc.spp == 1
    ref = torchpt.render(scene(130, 128), spp=1, device="cpu")
    torch.testing.assert_close(acc.snapshot().color, ref.color, rtol=1e-5, atol=1e-6)


def test_camera_change_resets_and_follows_the_pose():
    acc = Accumulator(scene(), device="cpu")
    accumulate(acc, 2)
    gen = acc.generation
    same = CameraPose(*[tuple(v) for v in (acc.pose.eye, acc.pose.lookat, acc.pose.up)], acc.pose.fov_y)
    assert not acc.set_camera(same) and acc.spp == 2  # a browser's echo of the pose changes nothing
    moved = CameraPose((2.0, 6.0, 9.0), (0.0, 4.0, 0.0), (0.0, 1.0, 0.0), 60.0)
    assert acc.set_camera(moved)
    assert acc.spp == 0 and acc.generation == gen + 1
    accumulate(acc, 2)
    # The pose maps one to one onto the scene camera: the same image as a render from there.
    ref = torchpt.render(scene(eye=moved.eye, lookat=moved.lookat, fov_y=60.0), spp=2, device="cpu")
    torch.testing.assert_close(acc.snapshot().color, ref.color, rtol=1e-5, atol=1e-6)


def test_resolution_change_resets():
    acc = Accumulator(scene(), device="cpu")
    accumulate(acc, 1)
    assert acc.set_resolution(30, 10)
    assert (acc.width, acc.height, acc.spp) == (30, 10, 0)
    acc.step()
    assert acc.snapshot().color.shape == (10, 30, 3)
    with pytest.raises(ConfigError, match="view resolution"):
        acc.set_resolution(0, 10)


def test_light_emission_edit_resets_and_scales_the_image():
    """All light comes from the one emitter: twice its emission is twice the image."""
    acc = Accumulator(scene(), device="cpu")
    accumulate(acc, 2)
    before = acc.snapshot().color
    light = acc.materials.names.index("light")
    acc.set_material(light, emission=tuple(2 * float(v) for v in acc.materials.emission[light]))
    assert acc.spp == 0
    accumulate(acc, 2)
    torch.testing.assert_close(acc.snapshot().color, 2 * before, rtol=1e-5, atol=1e-6)


def test_material_colour_edit_changes_only_through_that_material():
    acc = Accumulator(scene(), device="cpu")
    accumulate(acc, 1)
    before = acc.snapshot()
    red = acc.materials.names.index("red")
    acc.set_material(red, base_color=(0.0, 0.0, 1.0))
    accumulate(acc, 1)
    after = acc.snapshot()
    on_red = before.aovs["material"][..., 0] == red
    assert on_red.any()
    # Seen directly, the red wall turned blue; the albedo AOV follows the edit.
    assert (after.aovs["albedo"][on_red][:, 2] > 0.9).all() and (after.aovs["albedo"][on_red][:, 0] == 0).all()
    assert after.color[on_red][:, 0].max() < before.color[on_red][:, 0].mean()


def test_integrator_switch_resets():
    acc = Accumulator(scene(), device="cpu")
    accumulate(acc, 1)
    acc.set_integrator("naive")
    assert acc.spp == 0 and acc.settings.integrator == "naive"
    accumulate(acc, 1)
    ref = torchpt.render(scene(), spp=1, device="cpu", settings=RenderSettings(integrator="naive"))
    torch.testing.assert_close(acc.snapshot().color, ref.color, rtol=1e-5, atol=1e-6)
    with pytest.raises(ConfigError, match="integrator"):
        acc.set_integrator("bogus")


def test_bad_edits_are_errors_that_name_the_value():
    acc = Accumulator(scene(), device="cpu")
    with pytest.raises(ConfigError, match="eye"):
        acc.set_camera(CameraPose((float("nan"), 0, 0), (0, 0, 0), (0, 1, 0), 60.0))
    with pytest.raises(ConfigError, match="fov_y"):
        acc.set_camera(CameraPose((0, 0, 5), (0, 0, 0), (0, 1, 0), 0.0))
    with pytest.raises(ConfigError, match="coincide"):
        acc.set_camera(CameraPose((1, 2, 3), (1, 2, 3), (0, 1, 0), 60.0))
    with pytest.raises(ConfigError, match="out of range"):
        acc.set_material(99, base_color=(1, 1, 1))
    with pytest.raises(SceneError):
        acc.set_material(0, emission=(-1.0, 0.0, 0.0))
    assert acc.materials.emission.min() >= 0  # a refused edit leaves the scene as it was


# ---- frames ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def rendered():
    acc = Accumulator(scene(), device="cpu")
    accumulate(acc, 4)
    return acc.snapshot(), acc.generation


def test_denoised_view_filters_the_current_accumulation(rendered):
    result, gen = rendered
    ds = DenoiseSettings(levels=3, phi_color=2.0)
    frame = Compositor().draw(result, gen, DisplaySettings(view="denoised"), ds)
    # What `torchpt render --denoise` would write from the same samples.
    expect = tonemap(denoise_image(**denoise_inputs(result), settings=ds), "clamp", 0.0)
    np.testing.assert_array_equal(frame.image, (expect.clamp(0, 1) * 255 + 0.5).to(torch.uint8).numpy())
    assert frame.nonfinite == 0 and frame.spp == 4


def test_new_denoiser_settings_change_the_frame_at_once(rendered):
    result, gen = rendered
    comp = Compositor()
    a = comp.draw(result, gen, DisplaySettings(view="denoised"), DenoiseSettings(phi_color=0.01))
    b = comp.draw(result, gen, DisplaySettings(view="denoised"), DenoiseSettings(phi_color=100.0))
    assert a.mean != b.mean and (a.image != b.image).any()
    off = comp.draw(result, gen, DisplaySettings(view="denoised", denoise=False), DenoiseSettings())
    noisy = comp.draw(result, gen, DisplaySettings(view="beauty"), DenoiseSettings())
    np.testing.assert_array_equal(off.image, noisy.image)


def test_split_view_is_noisy_left_denoised_right(rendered):
    result, gen = rendered
    comp, ds = Compositor(), DenoiseSettings()
    split = comp.draw(result, gen, DisplaySettings(view="split"), ds).image
    noisy = comp.draw(result, gen, DisplaySettings(view="beauty"), ds).image
    den = comp.draw(result, gen, DisplaySettings(view="denoised"), ds).image
    half = W // 2
    np.testing.assert_array_equal(split[:, :half], noisy[:, :half])
    np.testing.assert_array_equal(split[:, half + 1:], den[:, half + 1:])
    assert (split[:, half] == 255).all()


@pytest.mark.parametrize("view", VIEWS)
def test_every_view_draws_a_finite_frame(rendered, view):
    result, gen = rendered
    frame = Compositor().draw(result, gen, DisplaySettings(view=view, exposure=1.0, tonemap="aces"),
                              DenoiseSettings())
    assert frame.image.shape == (H, W, 3) and frame.image.dtype == np.uint8
    assert frame.nonfinite == 0 and np.isfinite(frame.mean) and frame.image.max() > 0


def test_exposure_doubles_the_linear_image(rendered):
    result, gen = rendered
    a = Compositor().draw(result, gen, DisplaySettings(exposure=0.0), DenoiseSettings())
    b = Compositor().draw(result, gen, DisplaySettings(exposure=1.0), DenoiseSettings())
    assert b.mean == pytest.approx(2 * a.mean, rel=1e-6)


def test_display_settings_check_their_values():
    with pytest.raises(ConfigError, match="view"):
        DisplaySettings(view="nope")
    with pytest.raises(ConfigError, match="tonemap"):
        DisplaySettings(tonemap="filmic")
    with pytest.raises(ConfigError, match="exposure"):
        DisplaySettings(exposure=float("nan"))


@pytest.mark.cuda
def test_accumulation_on_cuda_is_torchpt_render_and_frames_are_finite():
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    acc = Accumulator(scene(64, 48), device="cuda")
    acc.batch_spp = 3
    accumulate(acc, 5)
    got = acc.snapshot()
    ref = torchpt.render(scene(64, 48), spp=5, device="cuda")
    torch.testing.assert_close(got.color, ref.color, rtol=1e-4, atol=1e-5)
    for view in VIEWS:
        frame = Compositor().draw(got, acc.generation, DisplaySettings(view=view), DenoiseSettings())
        assert frame.image.shape == (48, 64, 3) and frame.nonfinite == 0
    light = acc.materials.names.index("light")
    acc.set_material(light, emission=tuple(2 * float(v) for v in acc.materials.emission[light]))
    accumulate(acc, 5)
    torch.testing.assert_close(acc.snapshot().color, 2 * got.color, rtol=1e-4, atol=1e-5)
    assert acc.set_camera(CameraPose((2.0, 6.0, 9.0), (0.0, 4.0, 0.0), (0.0, 1.0, 0.0), 60.0)) and acc.spp == 0
    accumulate(acc, 1)
    assert torch.isfinite(acc.snapshot().color).all()


@pytest.mark.cuda
def test_graphed_batches_on_cuda_accumulate_what_torchpt_render_gives():
    """Batches of one size replay as CUDA graphs, and the film is still the render's."""
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    acc = Accumulator(scene(64, 48), device="cuda")
    acc.batch_spp = 1
    accumulate(acc, 6)  # six batches of one size: a warm-up, a capture, replays
    assert acc.graph_counts["captures"] == 1 and acc.graph_counts["replays"] >= 4
    ref = torchpt.render(scene(64, 48), spp=6, device="cuda")
    torch.testing.assert_close(acc.snapshot().color, ref.color, rtol=1e-4, atol=1e-5)
    # A moved camera keeps the graphs: its placement is written into the tracer's camera
    # constants, and the image is the render from there. A film's first batch (it holds
    # sample 0, which adds the material AOV) is a size of its own: seen once before, it is
    # captured after the first move and replayed after the next.
    moved = CameraPose((2.0, 6.0, 9.0), (0.0, 4.0, 0.0), (0.0, 1.0, 0.0), acc.pose.fov_y)
    replays = acc.graph_counts["replays"]
    assert acc.set_camera(moved)
    accumulate(acc, 3)
    assert acc.graph_counts == {"captures": 2, "replays": replays + 3}
    ref = torchpt.render(scene(64, 48, eye=moved.eye, lookat=moved.lookat), spp=3, device="cuda")
    torch.testing.assert_close(acc.snapshot().color, ref.color, rtol=1e-4, atol=1e-5)
    again = CameraPose((-3.0, 5.0, 9.0), (0.0, 4.0, 0.0), (0.0, 1.0, 0.0), acc.pose.fov_y)
    assert acc.set_camera(again)
    accumulate(acc, 3)
    assert acc.graph_counts == {"captures": 2, "replays": replays + 6}
    ref = torchpt.render(scene(64, 48, eye=again.eye, lookat=again.lookat), spp=3, device="cuda")
    torch.testing.assert_close(acc.snapshot().color, ref.color, rtol=1e-4, atol=1e-5)


def test_a_moved_camera_keeps_the_tracer_and_writes_its_constants_in_place():
    """What lets a camera being dragged replay captured batches (CUDA graphs read the
    constants in place); a new field of view makes new constants, and with them new graphs."""
    acc = Accumulator(scene(), device="cpu")
    accumulate(acc, 1)
    tracer = acc.tracer
    before = [t.clone() for t in tracer.camera_constants(torch.device("cpu"), acc.dtype)]
    ptrs = [t.data_ptr() for t in tracer.camera_constants(torch.device("cpu"), acc.dtype)]
    key = tracer.graph_key()
    assert acc.set_camera(CameraPose((2.0, 6.0, 9.0), (0.0, 4.0, 0.0), (0.0, 1.0, 0.0), acc.pose.fov_y))
    assert acc.tracer is tracer
    now = tracer.camera_constants(torch.device("cpu"), acc.dtype)
    assert [t.data_ptr() for t in now] == ptrs and not torch.equal(now[3], before[3])
    fresh = camera_constants(tracer.scene.camera, "cpu", acc.dtype)
    for a, b in zip(now, fresh):
        torch.testing.assert_close(a, b)
    assert tracer.graph_key() == key  # the graphs stay
    assert acc.set_camera(CameraPose((2.0, 6.0, 9.0), (0.0, 4.0, 0.0), (0.0, 1.0, 0.0), 50.0))
    tracer.camera_constants(torch.device("cpu"), acc.dtype)
    assert tracer.graph_key() != key  # another field of view: generate_rays bakes it in
    with pytest.raises(ConfigError, match="set_camera"):
        tracer.set_camera(dataclasses.replace(tracer.scene.camera, width=W + 1))


def test_a_moved_camera_drops_graphs_where_first_hits_are_cached():
    """Without anti-aliasing the first hits are cached per camera placement, and a graph
    gathers from them: there the placement is part of the graph's key."""
    acc = Accumulator(scene(), RenderSettings(antialias=False), device="cpu")
    accumulate(acc, 1)
    key = acc.tracer.graph_key()
    assert acc.set_camera(CameraPose((2.0, 6.0, 9.0), (0.0, 4.0, 0.0), (0.0, 1.0, 0.0), acc.pose.fov_y))
    assert acc.tracer.graph_key() != key
    accumulate(acc, 1)
    ref = torchpt.render(scene(eye=(2.0, 6.0, 9.0), lookat=(0.0, 4.0, 0.0)), spp=1, device="cpu",
                         settings=RenderSettings(antialias=False))
    torch.testing.assert_close(acc.snapshot().color, ref.color, rtol=1e-5, atol=1e-6)
