"""The torchpt command and the render/save API: outputs, errors, interruption."""

import subprocess
import sys

import numpy as np
import torch

import torchpt
from torchpt.cli import main
from torchpt.config import RenderSettings, load_render_config
from torchpt.io.images import read_image
from scenes_for_tests import cornell


def test_render_command_writes_images_and_gbuffer(tmp_path, capsys):
    rc = main(["render", "cornell", "--spp", "2", "--resolution", "24x16", "--out", str(tmp_path), "--no-progress"])
    assert rc == 0
    out = capsys.readouterr().out
    for name in ["cornell.exr", "cornell.png"] + [f"cornell.{a}.{e}" for a in torchpt.api.AOV_NAMES for e in ("exr", "png")]:
        assert (tmp_path / name).is_file(), name
        assert name in out
    img = read_image(tmp_path / "cornell.exr")
    assert img.shape == (16, 24, 3) and np.isfinite(img).all()
    assert "Msamples/s" in out and "--spp" in out  # rate, and how to ask for more


def test_exr_metadata_records_spp_seed_scene(tmp_path):
    import OpenImageIO as oiio

    main(["render", "cornell", "--spp", "3", "--seed", "5", "--resolution", "8x8", "--out", str(tmp_path),
          "--no-progress", "--no-aovs"])
    spec = oiio.ImageInput.open(str(tmp_path / "cornell.exr")).spec()
    assert spec.getattribute("torchpt:spp") == 3 and spec.getattribute("torchpt:seed") == 5
    assert spec.getattribute("torchpt:scene") == "cornell"


def test_bad_scene_is_one_line_error(tmp_path, capsys):
    bad = tmp_path / "bad.txt"
    bad.write_text("MATERIAL 0\nRGB 1 1\nSPECEX 0\nSPECRGB 0 0 0\nREFL 0\nREFR 0\nREFRIOR 0\nEMITTANCE 0\n")
    assert main(["render", str(bad), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "bad.txt:2" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_bad_config_key_is_an_error(tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("render:\n  sppp: 3\n")
    assert main(["render", "--config", str(cfg), "--no-progress"]) == 2
    assert "sppp" in capsys.readouterr().err


def test_config_and_overrides(tmp_path):
    cfg = load_render_config("configs/render/default.yaml")
    assert cfg.render.integrator == "nee" and cfg.output.tonemap == "clamp"
    from torchpt.config import apply_override

    apply_override(cfg, "render.compact=false")
    assert cfg.render.compact is False


def test_interrupt_keeps_finished_samples():
    scene = cornell(8, 8)
    calls = []

    def progress(done, total):
        calls.append(done)
        if len(calls) == 2:
            raise KeyboardInterrupt

    r = torchpt.render(scene, spp=10, settings=RenderSettings(batch_spp=2), progress=progress)
    assert r.interrupted and r.spp == 4
    full = torchpt.render(scene, spp=4, settings=RenderSettings(batch_spp=2))
    assert torch.allclose(r.color, full.color)  # exactly the samples that finished


def test_help_lists_every_option():
    text = subprocess.run([sys.executable, "-m", "torchpt", "render", "--help"], capture_output=True, text=True).stdout
    for flag in ("--spp", "--out", "--device", "--seed", "--resolution", "--depth", "--config", "--denoise",
                 "--integrator", "--sampler", "--accel"):
        assert flag in text


def test_integrator_sampler_and_accel_flags_reach_the_render(tmp_path, capsys):
    import argparse

    from torchpt.cli import _add_render_parser, _build_config

    parser = argparse.ArgumentParser()
    _add_render_parser(parser.add_subparsers())
    args = parser.parse_args(["render", "--integrator", "naive", "--sampler", "independent", "--accel", "brute"])
    r = _build_config(args).render
    assert (r.integrator, r.sampler, r.accel) == ("naive", "independent", "brute")
    # The naive image differs from the default (nee) one at the same seed.
    common = ["render", "cornell", "--spp", "2", "--resolution", "8x8", "--no-progress", "--no-aovs"]
    assert main(common + ["--out", str(tmp_path / "a"), "--integrator", "naive"]) == 0
    assert main(common + ["--out", str(tmp_path / "b")]) == 0
    a, b = read_image(tmp_path / "a" / "cornell.exr"), read_image(tmp_path / "b" / "cornell.exr")
    assert not np.allclose(a, b)


def test_render_denoise_writes_denoised_images(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("denoise:\n  levels: 3\n  phi_color: 2.0\n")
    rc = main(["render", "cornell", "--spp", "2", "--resolution", "16x16", "--out", str(tmp_path), "--no-progress",
               "--no-aovs", "--config", str(cfg)])
    assert rc == 0
    noisy = read_image(tmp_path / "cornell.exr")
    den = read_image(tmp_path / "cornell.denoised.exr")
    assert den.shape == noisy.shape and np.isfinite(den).all()
    # A smoothing filter: the denoised image varies less from pixel to pixel.
    assert np.abs(np.diff(den, axis=1)).mean() < np.abs(np.diff(noisy, axis=1)).mean()
    assert (tmp_path / "cornell.denoised.png").is_file()


def test_bad_denoise_key_is_an_error(tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("denoise:\n  levls: 3\n")
    assert main(["render", "cornell", "--spp", "1", "--resolution", "8x8", "--out", str(tmp_path), "--no-progress",
                 "--config", str(cfg)]) == 2
    assert "levls" in capsys.readouterr().err
