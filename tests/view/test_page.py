"""The page's controls without a browser: a viser server on a free port, the controls
set from Python as the browser would set them."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import yaml

from torchpt.config import load_render_config
from torchpt.io.images import read_image

pytest.importorskip("viser")

from torchpt.view.cli import start_server, stop_server  # noqa: E402
from torchpt.view.ui import ViewerPage  # noqa: E402


@pytest.fixture
def page(tmp_path):
    server = start_server("127.0.0.1", 0)
    page = ViewerPage(server, device="cpu", height=8, out_dir=str(tmp_path / "out"))
    yield page
    page.close()
    stop_server(server)


def test_scene_error_shows_on_the_page(page):
    assert not page.load_scene("no-such-scene")
    assert "unknown builtin scene 'no-such-scene'" in page.message.content
    assert page.loop is None
    assert page.load_scene("cornell") and page.message.content == ""


def test_save_writes_what_render_writes(page, tmp_path):
    assert page.load_scene("cornell")
    assert page.loop.wait_for(lambda s: s["spp"] >= 2, 60)
    page.loop.set_paused(True)
    # a batch already running when the pause came still finishes and replaces the
    # snapshot: save once the snapshot has stopped changing, so both reads see one
    for _ in range(100):
        generation = page.loop.latest[1]
        time.sleep(0.2)
        if page.loop.latest[1] == generation:
            break
    written = page.save_image_files()
    names = {p.name for p in written}
    assert {"cornell.exr", "cornell.png", "cornell.normal.exr", "cornell.variance.exr", "cornell.denoised.exr",
            "cornell.denoised.png"} <= names
    result = page.loop.latest[0]
    img = read_image(tmp_path / "out" / "cornell.exr")
    np.testing.assert_allclose(img, result.color.numpy(), rtol=1e-6)
    assert not list((tmp_path / "out").glob(".*"))  # no temporary left behind


def test_sliders_change_the_settings_and_save_writes_them(page, tmp_path):
    assert page.load_scene("cornell")
    page.phi_sliders["phi_color"].value = 1.0   # log10: φ_c = 10
    page.levels.value = 3
    page.variance.value = True
    assert page.ds.phi_color == pytest.approx(10.0) and page.ds.levels == 3 and page.ds.use_variance
    assert page.loop.denoise == page.ds  # the loop filters with them from the next frame
    page.save_path.value = str(tmp_path / "mine.yaml")
    page.save_settings_file()
    cfg = load_render_config(tmp_path / "mine.yaml")
    assert cfg.denoise["phi_color"] == pytest.approx(10.0) and cfg.denoise["levels"] == 3


def test_learned_per_level_phis_load_into_the_controls(page, tmp_path):
    assert page.load_scene("cornell")
    path = tmp_path / "denoise.yaml"
    path.write_text(yaml.safe_dump({"denoise": {"levels": 2, "phi_color": [1.0, 100.0], "phi_normal": 0.5}}))
    page.learned_path.value = str(path)
    page.load_learned_settings()
    assert page.ds.phi_color == (1.0, 100.0) and page.loop.denoise == page.ds
    assert page.levels.value == 2
    assert page.phi_sliders["phi_color"].value == pytest.approx(1.0)  # log10 of the geometric mean, 10
    assert page.phi_sliders["phi_normal"].value == pytest.approx(round(math.log10(0.5), 2))
    page.levels.value = 4  # a per-level list cannot follow: it becomes its mean
    assert page.ds.levels == 4 and page.ds.phi_color == pytest.approx(10.0)


def test_a_bad_learned_file_is_shown(page, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("denoise: {phi_color: [1, 2]}\n")  # two values for 5 levels
    page.learned_path.value = str(bad)
    page.load_learned_settings()
    assert str(bad) in page.message.content and "per-level" in page.message.content


def test_material_pickers_edit_the_scene_and_restart(page):
    assert page.load_scene("cornell")
    loop = page.loop
    assert loop.wait_for(lambda s: s["spp"] >= 1, 60)
    gen = loop.acc.generation
    page.material.value = "0: light"
    assert page.emission_strength.value == 5.0 and page.emission_color.value == (255, 255, 255)
    page.emission_strength.value = 10.0
    assert loop.wait_for(lambda s: loop.acc.generation > gen, 60)
    assert loop.acc.materials.emission[0].tolist() == [10.0, 10.0, 10.0]
    page.material.value = "2: red"
    page.base_color.value = (0, 0, 255)
    assert loop.wait_for(lambda s: loop.acc.materials.base_color[2].tolist() == [0.0, 0.0, 1.0], 60)
