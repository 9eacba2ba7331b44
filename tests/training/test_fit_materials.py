"""torchpt fit-materials: gradient descent through the tracer recovers a wall's colour,
the pair loss is unbiased where the one-render loss is not, and bad jobs name the key."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from torchpt.cli import main
from torchpt.errors import ConfigError
from torchpt.io.images import write_image
from torchpt.training.materials import PAIR_LOSSES, render_fit, with_values, fit_materials, load_fit_config

TINY = ["resolution=16x16", "device=cpu", "max_depth=3", "target.spp=256", "fit.spp=4", "fit.steps=40",
        "fit.lr=0.08", "fit.log_every=100", "fit.preview_spp=8"]


def tiny(tmp_path, *extra):
    return load_fit_config(None, TINY + [f"out={tmp_path / 'fit'}", *extra])


def quiet(_text):
    pass


def test_recovers_the_wall_colour(tmp_path):
    res = fit_materials(tiny(tmp_path), log=quiet)
    fitted = np.array(res.fitted[("red", "base_color")])
    truth = np.array(res.truth[("red", "base_color")])
    start = np.array(res.start[("red", "base_color")])
    assert truth.tolist() == [0.25, 0.4, 0.8] and start.tolist() == [0.5, 0.5, 0.5]
    assert np.abs(fitted - truth).max() < 0.06 < 0.3 <= np.abs(start - truth).max()
    doc = json.loads((tmp_path / "fit" / "metrics.json").read_text())
    assert doc["preview_relmse"]["fitted"] < doc["preview_relmse"]["start"]
    assert len(doc["history"]) == 40 and doc["max_abs_error"]["red.base_color"]["fitted"] < 0.06
    assert "materials:\n  red:\n    base_color: [" in (tmp_path / "fit" / "materials.yaml").read_text()


def test_pair_loss_is_unbiased_where_one_render_is_not(tmp_path):
    """At the true value the expected pair loss is 0; one render's squared error is its variance."""
    cfg = tiny(tmp_path)
    from torchpt.bench.error import prepare_scene

    scene = prepare_scene("cornell", (8, 8))
    ids = {"red": scene.materials.names.index("red")}
    truth = {("red", "base_color"): torch.tensor([0.25, 0.4, 0.8])}
    with torch.no_grad():
        t = render_fit(with_values(scene, truth, ids), 4096, 99, cfg, "cpu")
        pairs, singles = [], []
        for k in range(24):
            x1 = render_fit(with_values(scene, truth, ids), 2, 2 * k, cfg, "cpu")
            x2 = render_fit(with_values(scene, truth, ids), 2, 2 * k + 1, cfg, "cpu")
            pairs.append(float(PAIR_LOSSES["relmse"](x1, x2, t)))
            singles.append(float(((x1 - t) ** 2 / (t * t + 1e-2)).mean()))
    pairs, singles = np.array(pairs), np.array(singles)
    # The target's own noise (4096 spp) leaves ~1/1000 of one 2-spp render's error in the pair mean.
    assert abs(pairs.mean()) < 3 * pairs.std(ddof=1) / np.sqrt(len(pairs)) + 2e-3 * singles.mean()
    assert singles.mean() > 10 * abs(pairs.mean()) and singles.min() > 0


def test_a_field_the_material_does_not_use_is_an_error(tmp_path):
    with pytest.raises(ConfigError, match="fit.materials.red.roughness: has no effect on the image"):
        fit_materials(tiny(tmp_path, "fit.materials={red: {base_color: 0.5, roughness: 0.5}}"), log=quiet)


@pytest.mark.parametrize("override, message", [
    (["target.materials={blue: {base_color: 0.5}}", "fit.materials={blue: {base_color: 0.3}}"],
     "target.materials.blue: scene cornell has no material 'blue'; its materials: light, white, red"),
    ("fit.materials={red: {colour: 0.5}}", "fit.materials.red.colour: unknown field"),
    ("fit.materials={red: {base_color: [0.5, 2]}}", r"fit.materials.red.base_color: expected a number or \[r, g, b\] in \[0.0, 1.0\]"),
    ("fit.materials={green: {base_color: 0.5}}", "target.materials.red.base_color: the target changes it but fit.materials does not fit it"),
    ("fit.spp=1", "fit.spp: must be at least 2"),
    ("fit.loss=huber", "fit.loss: expected one of relmse, l2, l1"),
    ("fit.final_lr=0", r"fit.final_lr: must be in \(0, 1\]"),
])
def test_bad_jobs_name_the_key(tmp_path, override, message):
    with pytest.raises(ConfigError, match=message):
        fit_materials(tiny(tmp_path, *([override] if isinstance(override, str) else override)), log=quiet)


def test_fits_an_image_file_and_checks_its_size(tmp_path):
    cfg = tiny(tmp_path)
    from torchpt.bench.error import prepare_scene

    scene = prepare_scene("cornell", (16, 16))
    ids = {"red": scene.materials.names.index("red")}
    with torch.no_grad():
        img = render_fit(with_values(scene, {("red", "base_color"): torch.tensor([0.6, 0.3, 0.2])}, ids), 256, 5, cfg, "cpu")
    write_image(tmp_path / "target.exr", img.numpy())
    res = fit_materials(tiny(tmp_path, f"target.image={tmp_path / 'target.exr'}", "resolution=null"), log=quiet)
    assert res.truth is None
    assert np.abs(np.array(res.fitted[("red", "base_color")]) - [0.6, 0.3, 0.2]).max() < 0.08
    img[3, 4, 1] = float("nan")
    write_image(tmp_path / "nan.exr", img.numpy(), finite=False)
    with pytest.raises(ConfigError, match=r"nan.exr: 1 pixel\(s\) are NaN or infinite"):
        fit_materials(tiny(tmp_path, f"target.image={tmp_path / 'nan.exr'}", "resolution=null"), log=quiet)
    with pytest.raises(ConfigError, match="is 16x16, but resolution is 8x8"):
        fit_materials(tiny(tmp_path, f"target.image={tmp_path / 'target.exr'}", "resolution=8x8"), log=quiet)


def test_interrupt_writes_the_values_reached(tmp_path):
    def stop(step):
        if step == 3:
            raise KeyboardInterrupt

    res = fit_materials(tiny(tmp_path), log=quiet, on_step=stop)
    assert res.interrupted and res.step == 3
    doc = json.loads((tmp_path / "fit" / "metrics.json").read_text())
    assert doc["interrupted"] and doc["fitted"]["red.base_color"] == res.fitted[("red", "base_color")]


def test_cli(tmp_path, capsys):
    args = ["fit-materials", "--out", str(tmp_path / "cli")]
    for s in TINY + ["fit.steps=2"]:
        args += ["--set", s]
    assert main(args + ["--set", "fit.log_every=1"]) == 0
    out = capsys.readouterr().out
    assert "red.base_color" in out
    # The pair loss is printed under its own name, beside a figure that is never negative.
    steps = [line for line in out.splitlines() if line.startswith("step ")]
    assert len(steps) == 2 and all("pair-relmse" in line and "max |value - true|" in line for line in steps)
    assert all(float(line.split("max |value - true|")[1].split()[0]) >= 0 for line in steps)
    assert " relmse " not in out and "pair-relmse: the loss, a two-render estimate" in out
    assert main(["fit-materials", "--set", "fit.materials={red: {shine: 1}}"]) == 2
    assert "fit.materials.red.shine: unknown field" in capsys.readouterr().err


def test_shipped_config_is_the_defaults():
    import dataclasses

    from torchpt.training.materials import FitMaterialsConfig

    assert load_fit_config("configs/train/materials.yaml") == FitMaterialsConfig()
    gpu = load_fit_config("configs/train/materials-gpu.yaml")  # the same job at the full size
    assert gpu == dataclasses.replace(FitMaterialsConfig(), out="out/fit-materials-gpu", resolution=(128, 128),
                                      target=dataclasses.replace(FitMaterialsConfig().target, spp=1024))


def test_a_fit_that_fails_leaves_no_output_folder(tmp_path, capsys):
    out = tmp_path / "new" / "fit"
    assert main(["fit-materials", "--out", str(out), "--set", "scene=no-such-scene", "--set", "device=cpu"]) == 2
    assert "no-such-scene" in capsys.readouterr().err and not (tmp_path / "new").exists()


def _board(tmp_path):
    """A 4x4 two-colour checker (base colour texture 0) on a board seen from above."""
    yy, xx = np.meshgrid(np.arange(4), np.arange(4), indexing="ij")
    checker = np.where(((yy + xx) % 2 == 0)[..., None], [0.9, 0.2, 0.1], [0.1, 0.3, 0.8]).astype(np.float32)
    write_image(tmp_path / "checker.exr", checker)
    (tmp_path / "board.yaml").write_text(
        "name: board\ncamera: {eye: [0, 6, 0.01], lookat: [0, 0, 0], up: [0, 0, -1], fov_y: 50, resolution: [16, 16]}\n"
        "render: {spp: 16, depth: 3}\nmaterials:\n  light: {type: emitter, emission: [6, 6, 6]}\n"
        "  board: {type: diffuse, color: 1, textures: {base_color: checker.exr}}\n"
        "objects:\n  - {type: cube, material: board, scale: [4, 0.1, 4]}\n"
        "  - {type: sphere, material: light, translate: [0, 4, 2], scale: 1}\n")
    return tmp_path / "board.yaml"


def test_recovers_a_texture(tmp_path):
    board = _board(tmp_path)
    res = fit_materials(tiny(tmp_path, f"scene={board}", "resolution=null", "target.materials=null",
                             "fit.materials=null", "fit.textures={0: 0.5}", "fit.lr=0.05"), log=quiet)
    truth, start, fitted = res.texture_truth[0], res.texture_start[0], res.textures[0]
    assert fitted.shape == (4, 4, 3) and float(start.std()) == 0.0
    err0, err = float((start - truth).abs().mean()), float((fitted - truth).abs().mean())
    assert err < 0.15 * err0, (err0, err)
    assert (tmp_path / "fit" / "texture_0.exr").is_file()
    with pytest.raises(ConfigError, match="fit.textures.3: scene board has 1 texture"):
        fit_materials(tiny(tmp_path, f"scene={board}", "resolution=null", "target.materials=null",
                           "fit.materials=null", "fit.textures={3: 0.5}"), log=quiet)
    with pytest.raises(ConfigError, match="nothing to fit"):
        fit_materials(tiny(tmp_path, "fit.materials=null"), log=quiet)
