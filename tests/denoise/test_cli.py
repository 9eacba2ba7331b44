"""``torchpt denoise`` subcommand, settings dataclass and H×W×C helper."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from torchpt.denoise import DenoiseSettings, denoise_image
from torchpt.denoise.cli import add_parser, main, run
from torchpt.errors import ConfigError, ShapeError, TorchptError
from torchpt.io.images import read_image, write_image


def _gbuf(tmp_path, h=12, w=16, nch=3):
    rng = np.random.default_rng(0)
    c = rng.random((h, w, 3), dtype=np.float32)
    n = np.zeros((h, w, 3), np.float32)
    n[..., 2] = 1
    x = rng.random((h, w, 3), dtype=np.float32)
    paths = {}
    for k, a in (("color", c), ("normal", n), ("position", x), ("albedo", np.full((h, w, 3), 0.5, np.float32))):
        paths[k] = tmp_path / f"{k}.exr"
        write_image(paths[k], a)
    return paths, (c, n, x)


def test_cli_writes_exr_and_png(tmp_path):
    paths, (c, n, x) = _gbuf(tmp_path)
    out = tmp_path / "out.exr"
    rc = main(["denoise", str(paths["color"]), "--normal", str(paths["normal"]), "--position", str(paths["position"]),
               "--albedo", str(paths["albedo"]), "--out", str(out), "--filter-size", "13", "--phi-color", "0.5"])  # fmt: skip
    assert rc == 0
    img = read_image(out)
    assert img.shape == (12, 16, 3) and np.isfinite(img).all()
    assert read_image(tmp_path / "out.png").shape == (12, 16, 3)
    ref = denoise_image(c, n, x, np.full_like(c, 0.5), settings=DenoiseSettings(filter_size=13, phi_color=0.5))
    np.testing.assert_allclose(img, ref, rtol=1e-5, atol=1e-6)



def _header(path):
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    try:
        return {a.name: a.value for a in inp.spec().extra_attribs if a.name.startswith("torchpt:")}
    finally:
        inp.close()


def test_cli_header_records_the_levels_used(tmp_path):
    paths, _ = _gbuf(tmp_path)
    base = ["denoise", str(paths["color"]), "--normal", str(paths["normal"]), "--position", str(paths["position"])]
    assert main([*base, "--out", str(tmp_path / "f.exr"), "--filter-size", "9", "--png", "none"]) == 0
    h = _header(tmp_path / "f.exr")
    assert h["torchpt:denoise:levels"] == 2 and h["torchpt:denoise:filter_size"] == 9
    assert main([*base, "--out", str(tmp_path / "l.exr"), "--levels", "3", "--png", "none"]) == 0
    h = _header(tmp_path / "l.exr")
    assert h["torchpt:denoise:levels"] == 3 and h["torchpt:denoise:filter_size"] == "none"

def test_cli_registers_on_subparsers():
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="cmd")
    add_parser(sub)
    args = parser.parse_args(["denoise", "c.exr", "--normal", "n.exr", "--position", "p.exr", "--out", "o.exr", "--levels", "3"])
    assert args.func is run and args.levels == 3
    with pytest.raises(SystemExit):
        parser.parse_args(["denoise", "c.exr", "--normal", "n", "--position", "p", "--out", "o", "--levels", "3", "--filter-size", "9"])


def test_cli_missing_and_mismatched_inputs(tmp_path):
    paths, _ = _gbuf(tmp_path)
    small = tmp_path / "small.exr"
    write_image(small, np.zeros((5, 5, 3), np.float32))
    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers())
    base = [str(paths["color"]), "--out", str(tmp_path / "o.exr")]
    args = parser.parse_args(["denoise", *base, "--normal", str(tmp_path / "nope.exr"), "--position", str(paths["position"])])
    with pytest.raises(TorchptError, match="nope.exr: image file not found"):
        run(args)
    args = parser.parse_args(["denoise", *base, "--normal", str(small), "--position", str(paths["position"])])
    with pytest.raises(ShapeError, match=r"--normal .*small.exr: expected 12x16 pixels .*got 5x5"):
        run(args)
    assert main(["denoise", *base, "--normal", str(small), "--position", str(paths["position"])]) == 2


def test_settings_validation_and_defaults():
    s = DenoiseSettings(filter_size=40, phi_color=2.0)
    assert s.levels == 4 and s.filter_size == 40 and s.phi("phi_color") == 2.0
    assert DenoiseSettings().levels == 5 and DenoiseSettings().features == "normalized"
    # a φ left unset is the default of the feature form, and the header records the one used
    assert DenoiseSettings(features="raw").phi("phi_position") == 0.1
    assert DenoiseSettings().metadata()["torchpt:denoise:phi_position"] == DenoiseSettings().phi("phi_position")
    a, v = DenoiseSettings(demodulate_albedo=False, use_variance=True).inputs("albedo", "variance")
    assert a is None and v == "variance"
    with pytest.raises(ConfigError, match="denoise.features"):
        DenoiseSettings(features="scaled")
    with pytest.raises(ConfigError, match="denoise.phi_normal"):
        DenoiseSettings(phi_normal=0)
    with pytest.raises(ConfigError, match="denoise.backend"):
        DenoiseSettings(backend="gpu")



@pytest.mark.parametrize("name", ["phi_color", "phi_normal", "phi_position", "color_decay", "sigma_luminance"])
def test_settings_params_finite_and_positive(name):
    for bad in (float("inf"), float("nan"), -1.0, 0, True):
        with pytest.raises(ConfigError, match=rf"denoise\.{name} must be a positive finite number, got {bad!r}"):
            DenoiseSettings(**{name: bad})
    DenoiseSettings(**{name: 1e300})  # finite: accepted (the filter clamps the φ range)


def test_settings_levels_and_filter_size_bounds():
    for bad in (17, 40, -1, 2.5, True):
        with pytest.raises(ConfigError, match=rf"denoise\.levels must be an integer from 0 to 16, got {bad!r}"):
            DenoiseSettings(levels=bad)
    with pytest.raises(ConfigError, match=r"denoise\.filter_size must be an integer from 1 to 262141 .*got 262142"):
        DenoiseSettings(filter_size=262142)
    assert DenoiseSettings(levels=16).levels == 16 and DenoiseSettings(filter_size=262141).levels == 16


def test_settings_record_the_levels_a_filter_size_picks():
    import dataclasses

    s = DenoiseSettings(filter_size=9)
    assert s.levels == 2 and s.to_dict()["levels"] == 2 and s.to_dict()["filter_size"] == 9
    assert DenoiseSettings().levels == 5
    # a consistent pair is fine (replace, or a to_dict() round trip); a contradiction is not
    assert dataclasses.replace(s, phi_color=1.0).levels == 2
    assert DenoiseSettings(**s.to_dict()) == s
    with pytest.raises(ConfigError, match=r"denoise\.levels or denoise\.filter_size, not both .*picks 2 levels"):
        DenoiseSettings(levels=5, filter_size=9)

def test_denoise_image_shapes():
    c = np.random.rand(8, 9, 3).astype(np.float32)
    n = np.zeros_like(c)
    with pytest.raises(ShapeError, match="position: expected H×W×C with H=8, W=9"):
        denoise_image(c, n, np.zeros((8, 8, 3), np.float32))
    out = denoise_image(c, n, n)
    assert isinstance(out, np.ndarray) and out.shape == c.shape


def _cli(capsys, *argv):
    from torchpt.cli import main as torchpt_main

    rc = torchpt_main(["denoise", *map(str, argv)])
    out, err = capsys.readouterr()
    return rc, err


@pytest.mark.parametrize(
    "opt,value,msg",
    [
        ("--color-decay", "inf", "--color-decay must be a positive finite number, got inf"),
        ("--phi-color", "nan", "--phi-color must be a positive finite number, got nan"),
        ("--phi-position", "-1", "--phi-position must be a positive finite number, got -1.0"),
        ("--sigma-luminance", "inf", "--sigma-luminance must be a positive finite number, got inf"),
        ("--levels", "40", "--levels must be an integer from 0 to 16, got 40"),
        ("--filter-size", "300000", "--filter-size must be an integer from 1 to 262141 (the footprint of 16 levels), got 300000"),
    ],
)
def test_cli_bad_numbers_give_one_line_errors(tmp_path, capsys, opt, value, msg):
    paths, _ = _gbuf(tmp_path)
    out = tmp_path / "o.exr"
    rc, err = _cli(capsys, paths["color"], "--normal", paths["normal"], "--position", paths["position"], "--out", out, opt, value)
    assert rc == 2 and err == f"torchpt: error: {msg}\n"
    assert not out.exists()


@pytest.mark.parametrize("opt,value", [("--color-decay", "1e300"), ("--color-decay", "1e-300"), ("--phi-color", "1e-300"), ("--phi-normal", "1e300")])
def test_cli_extreme_finite_numbers_give_finite_images(tmp_path, capsys, opt, value):
    paths, _ = _gbuf(tmp_path)
    out = tmp_path / "o.exr"
    rc, err = _cli(capsys, paths["color"], "--normal", paths["normal"], "--position", paths["position"], "--out", out, opt, value)
    assert rc == 0, err
    assert np.isfinite(read_image(out)).all()


def test_cli_channel_rules(tmp_path, capsys):
    paths, (c, n, x) = _gbuf(tmp_path)
    two, five, four = tmp_path / "two.exr", tmp_path / "five.exr", tmp_path / "four.exr"
    write_image(two, c[:, :, :2])
    write_image(five, np.concatenate([n, n[:, :, :2]], axis=2))
    write_image(four, np.concatenate([c, c[:, :, :1]], axis=2))
    geo = ["--normal", paths["normal"], "--position", paths["position"], "--out", tmp_path / "o.exr"]
    rc, err = _cli(capsys, two, *geo)
    assert rc == 2 and err.startswith(f"torchpt: error: colour image {two}: has 2 channel(s); expected 3 (RGB) or 4 (RGBA")
    rc, err = _cli(capsys, paths["color"], "--normal", five, "--position", paths["position"], "--out", tmp_path / "o.exr")
    assert rc == 2 and err.startswith(f"torchpt: error: --normal {five}: has 5 channel(s); expected 3")
    rc, err = _cli(capsys, paths["color"], *geo, "--albedo", two)
    assert rc == 2 and err.startswith(f"torchpt: error: --albedo {two}: has 2 channel(s); expected 1 (grey")
    rc, err = _cli(capsys, paths["color"], *geo, "--variance", four)
    assert rc == 2 and err.startswith(f"torchpt: error: --variance {four}: has 4 channel(s); expected 1 (luminance variance) or 3")
    assert err.count("\n") == 1 and not (tmp_path / "o.exr").exists()


def test_cli_rgba_colour_keeps_its_alpha(tmp_path, capsys):
    paths, (c, n, x) = _gbuf(tmp_path)
    alpha = np.linspace(0, 1, c.shape[0] * c.shape[1], dtype=np.float32).reshape(c.shape[0], c.shape[1], 1)
    rgba = tmp_path / "rgba.exr"
    write_image(rgba, np.concatenate([c, alpha], axis=2))
    geo = ["--normal", paths["normal"], "--position", paths["position"]]
    assert _cli(capsys, rgba, *geo, "--out", tmp_path / "a.exr")[0] == 0
    assert _cli(capsys, paths["color"], *geo, "--out", tmp_path / "b.exr")[0] == 0
    a, b = read_image(tmp_path / "a.exr"), read_image(tmp_path / "b.exr")
    assert a.shape == (12, 16, 4) and read_image(tmp_path / "a.png").shape == (12, 16, 3)
    np.testing.assert_array_equal(a[:, :, 3:], alpha)
    np.testing.assert_array_equal(a[:, :, :3], b)


def test_cli_grey_albedo_is_used_for_every_channel(tmp_path, capsys):
    paths, (c, n, x) = _gbuf(tmp_path)
    grey = np.random.default_rng(1).random((12, 16, 1), dtype=np.float32) + 0.1
    write_image(tmp_path / "g1.exr", grey)
    write_image(tmp_path / "g3.exr", np.repeat(grey, 3, axis=2))
    geo = ["--normal", paths["normal"], "--position", paths["position"]]
    assert _cli(capsys, paths["color"], *geo, "--albedo", tmp_path / "g1.exr", "--out", tmp_path / "a.exr")[0] == 0
    assert _cli(capsys, paths["color"], *geo, "--albedo", tmp_path / "g3.exr", "--out", tmp_path / "b.exr")[0] == 0
    np.testing.assert_allclose(read_image(tmp_path / "a.exr"), read_image(tmp_path / "b.exr"), rtol=1e-6, atol=1e-7)


def test_cli_integer_colour_is_decoded_from_srgb(tmp_path, capsys):
    from torchpt.tonemap import srgb_to_linear

    paths, (c, n, x) = _gbuf(tmp_path)
    png = tmp_path / "color.png"
    write_image(png, c)
    rc, err = _cli(capsys, png, "--normal", paths["normal"], "--position", paths["position"], "--out", tmp_path / "o.exr")
    assert rc == 0
    assert f"torchpt: note: colour image {png} is an integer-format image; decoded from sRGB to linear" in err
    want = denoise_image(srgb_to_linear(read_image(png)), n, x)
    np.testing.assert_allclose(read_image(tmp_path / "o.exr"), want, rtol=1e-5, atol=1e-6)
    assert _header(tmp_path / "o.exr")["torchpt:denoise:source_encoding"].startswith("srgb")


def test_cli_integer_geometry_is_rejected(tmp_path, capsys):
    paths, (c, n, x) = _gbuf(tmp_path)
    png = tmp_path / "normal.png"
    write_image(png, n * 0.5 + 0.5)  # a preview of the normals, not normals
    rc, err = _cli(capsys, paths["color"], "--normal", png, "--position", paths["position"], "--out", tmp_path / "o.exr")
    assert rc == 2 and err.startswith(f"torchpt: error: --normal {png}: expected a float image (EXR)")
    assert not (tmp_path / "o.exr").exists()


def test_cli_warns_of_negative_and_nonfinite_colour(tmp_path, capsys):
    paths, (c, n, x) = _gbuf(tmp_path)
    c = c.copy()
    c[0, 0, 1] = -0.5
    c[3, 4, 0] = -1.0
    c[5, 5, :] = np.nan
    bad = tmp_path / "bad.exr"
    write_image(bad, c, finite=False)
    rc, err = _cli(capsys, bad, "--normal", paths["normal"], "--position", paths["position"], "--out", tmp_path / "o.exr")
    assert rc == 0
    lines = err.splitlines()
    assert f"torchpt: warning: colour image {bad}: 2 pixel(s) have negative values; they are filtered as they are (the PNG shows them as 0)" in lines
    assert any(ln.startswith(f"torchpt: warning: colour image {bad}: 1 non-finite colour pixel(s) masked") for ln in lines)
    assert len(lines) == 2 and np.isfinite(read_image(tmp_path / "o.exr")).all()


def test_cli_checks_outputs_tonemap_and_device_before_denoising(tmp_path, capsys):
    from torchpt.cli import main as torchpt_main

    paths, _ = _gbuf(tmp_path)
    base = ["denoise", str(paths["color"]), "--normal", str(paths["normal"]), "--position", str(paths["position"])]
    a_file = tmp_path / "file"
    a_file.write_text("x")
    cases = [
        (["--out", str(a_file / "o.exr")], str(a_file)),  # the folder is a file
        (["--out", str(tmp_path)], "expected an .exr"),
        (["--out", str(tmp_path / "d.exr"), "--exposure=nan"], "exposure"),
        (["--out", str(tmp_path / "d.exr"), "--exposure", "1e6"], "exposure"),
        (["--out", str(tmp_path / "d.exr"), "--png", str(a_file / "p.png")], "--png"),
        (["--out", str(tmp_path / "d.exr"), "--device", "tpu"], "--device"),
    ]
    for extra, needle in cases:
        assert torchpt_main([*base, *extra]) == 2, extra
        err = capsys.readouterr().err.strip()
        assert needle in err and "Traceback" not in err and len(err.splitlines()) == 1, (extra, err)
    assert not (tmp_path / "d.exr").exists()  # nothing half-written
    # an exposure problem matters only for the PNG
    assert torchpt_main([*base, "--out", str(tmp_path / "d.exr"), "--exposure", "1e6", "--png", "none"]) == 0


def test_per_level_settings_match_per_level_tensors():
    import torch

    from torchpt.denoise import atrous

    s = DenoiseSettings(levels=3, phi_color=[0.5, 2.0, 8.0], phi_normal=(0.05, 0.1, 0.2))
    assert s.phi_color == (0.5, 2.0, 8.0) and DenoiseSettings(**s.to_dict()) == s
    assert s.to_dict()["phi_color"] == [0.5, 2.0, 8.0]
    assert s.metadata()["torchpt:denoise:phi_color"] == "0.5,2,8"
    g = torch.Generator().manual_seed(0)
    c, n, x = (torch.rand(1, 3, 16, 16, generator=g) for _ in range(3))
    want = atrous(c, n, x, levels=3, phi_color=torch.tensor([0.5, 2.0, 8.0]), phi_normal=torch.tensor([0.05, 0.1, 0.2]))
    torch.testing.assert_close(atrous(c, n, x, settings=s), want, rtol=1e-6, atol=1e-7)
    with pytest.raises(ConfigError, match=r"denoise.phi_color: a list of per-level values must have one per level \(2\), got 3"):
        DenoiseSettings(levels=2, phi_color=[1, 2, 3])
    with pytest.raises(ConfigError, match=r"denoise.phi_normal\[1\] must be a positive finite number, got -2"):
        DenoiseSettings(levels=3, phi_normal=[1, -2, 3])
    with pytest.raises(ConfigError, match="unknown denoise key"):
        DenoiseSettings.from_mapping({"phi_colour": 1.0})


def test_cli_settings_file(tmp_path):
    """--settings reads a denoise: block (as train-denoiser writes it); options override it."""
    paths, (c, n, x) = _gbuf(tmp_path)
    base = ["denoise", str(paths["color"]), "--normal", str(paths["normal"]), "--position", str(paths["position"]),
            "--png", "none"]
    f = tmp_path / "denoise.yaml"
    f.write_text("denoise:\n  levels: 3\n  phi_color: [0.5, 1.0, 2.0]\n  demodulate_albedo: true\n")
    with pytest.raises(ConfigError, match="demodulate_albedo is true.*pass --albedo"):
        run(add_parser(argparse.ArgumentParser().add_subparsers()).parse_args(
            [*base[1:], "--settings", str(f), "--out", str(tmp_path / "x.exr")]))
    a = np.full_like(c, 0.5)
    assert main([*base, "--albedo", str(paths["albedo"]), "--settings", str(f), "--out", str(tmp_path / "s.exr")]) == 0
    want = denoise_image(c, n, x, a, settings=DenoiseSettings(levels=3, phi_color=(0.5, 1.0, 2.0)))
    np.testing.assert_allclose(read_image(tmp_path / "s.exr"), want, rtol=1e-5, atol=1e-6)
    assert _header(tmp_path / "s.exr")["torchpt:denoise:phi_color"] == "0.5,1,2"
    # An option overrides the file's value.
    assert main([*base, "--albedo", str(paths["albedo"]), "--settings", str(f), "--phi-normal", "0.3",
                 "--out", str(tmp_path / "o.exr")]) == 0
    want = denoise_image(c, n, x, a, settings=DenoiseSettings(levels=3, phi_color=(0.5, 1.0, 2.0), phi_normal=0.3))
    np.testing.assert_allclose(read_image(tmp_path / "o.exr"), want, rtol=1e-5, atol=1e-6)
    # --levels replaces the file's levels, so its per-level list no longer fits.
    bad = add_parser(argparse.ArgumentParser().add_subparsers()).parse_args(
        [*base[1:], "--albedo", str(paths["albedo"]), "--settings", str(f), "--levels", "2",
         "--out", str(tmp_path / "b.exr")])
    with pytest.raises(ConfigError, match=rf"--settings {f} with the options: --phi-color: a list .* \(2\), got 3"):
        run(bad)
    f.write_text("denoise:\n  phi_colr: 1\n")
    with pytest.raises(ConfigError, match="unknown denoise key.*phi_colr"):
        run(add_parser(argparse.ArgumentParser().add_subparsers()).parse_args(
            [*base[1:], "--settings", str(f), "--out", str(tmp_path / "u.exr")]))


def test_cli_model_learned(tmp_path):
    paths, (c, n, x) = _gbuf(tmp_path)
    out = tmp_path / "out.exr"
    args = ["denoise", str(paths["color"]), "--normal", str(paths["normal"]), "--position", str(paths["position"]),
            "--albedo", str(paths["albedo"]), "--out", str(out)]
    assert main(args + ["--model", "learned"]) == 0
    ref = denoise_image(c, n, x, np.full_like(c, 0.5), settings=DenoiseSettings(model="learned"))
    np.testing.assert_allclose(read_image(out), ref, rtol=1e-5, atol=1e-6)
    with pytest.raises(ConfigError, match="--weights"):  # weights only with the learned model
        run(add_parser(argparse.ArgumentParser().add_subparsers()).parse_args(args[1:] + ["--weights", "w.safetensors"]))
