"""The torchpt command and the render/save API: outputs, errors, interruption."""

import subprocess
import sys

import numpy as np
import pytest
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

    from torchpt.cli import add_render_parser, build_config

    parser = argparse.ArgumentParser()
    add_render_parser(parser.add_subparsers())
    args = parser.parse_args(["render", "--integrator", "naive", "--sampler", "independent", "--accel", "brute"])
    r = build_config(args).render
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


def _one_line_error(capsys, *needles):
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert "rendering" not in captured.out  # refused before the render started
    for needle in needles:
        assert needle in err, (needle, err)
    return err


def test_bad_output_options_fail_before_the_render(tmp_path, capsys):
    small = ["render", "cornell", "--spp", "1", "--resolution", "8x8", "--no-progress"]
    a_file = tmp_path / "cornell.exr"
    a_file.write_text("not a folder")
    assert main(small + ["--out", str(a_file)]) == 2
    _one_line_error(capsys, str(a_file), "not a folder")
    assert main(small + ["--out", str(a_file / "sub")]) == 2
    _one_line_error(capsys, str(a_file / "sub"), "cannot create the output folder")
    assert main(small + ["--out", str(tmp_path), "--name", "a/b"]) == 2
    _one_line_error(capsys, "'a/b'", "base name")
    for value in ("nan", "1e6", "-inf"):
        assert main(small + ["--out", str(tmp_path), f"--exposure={value}"]) == 2
        _one_line_error(capsys, "exposure", repr(float(value)))
    assert main(small + ["--out", str(tmp_path), "--set", "output.tonemap=filmic"]) == 2
    _one_line_error(capsys, "output.tonemap", "'filmic'")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cornell.exr"]  # nothing written



def test_a_failed_render_leaves_no_output_folder(tmp_path, capsys):
    """The folder is checked before the render and made with the first file: a run that
    writes nothing leaves no folder behind, and a good run makes the whole path."""
    out = tmp_path / "new" / "deeper"
    assert main(["render", str(tmp_path / "missing.yaml"), "--out", str(out), "--no-progress"]) == 2
    assert "missing.yaml" in capsys.readouterr().err and not (tmp_path / "new").exists()
    assert main(["render", "cornell", "--spp", "1", "--resolution", "4x4", "--no-aovs", "--no-progress",
                 "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["cornell.exr", "cornell.png"]


def test_a_long_render_is_announced_and_the_hint_gives_its_cost(tmp_path, capsys):
    from torchpt import cli

    line = cli.long_render_line(1200.0, 5000, 800, 800, "cpu", ["render", "s.txt"])
    assert line.startswith("torchpt: this render will take about 20 min (5000 spp at 800x800 on cpu)")
    assert "`torchpt render s.txt --spp 250` (about 60 s)" in line
    assert cli.long_render_line(599.0, 5000, 800, 800, "cpu", ["render"]) is None
    assert main(["render", "cornell", "--spp", "4", "--resolution", "8x8", "--set", "render.batch_spp=1",
                 "--no-aovs", "--out", str(tmp_path)]) == 0
    captured = capsys.readouterr()
    assert "this render will take about" not in captured.err  # a short render is not announced
    hint = [x for x in captured.out.splitlines() if "for a cleaner image" in x]
    assert len(hint) == 1 and "32x the samples: about" in hint[0]


def test_the_python_api_picks_the_device_as_auto_does():
    from torchpt.api import resolve_device

    scene = torchpt.load_scene("cornell")
    scene.camera.width = scene.camera.height = 4
    assert torchpt.render(scene, spp=1).color.device == resolve_device("auto")


def test_a_nul_in_the_output_folder_is_a_torchpt_error(tmp_path):
    from torchpt.errors import TorchptError
    from torchpt.io.images import prepare_output_folder

    with pytest.raises(TorchptError, match=r"--out '.*a\\x00b': a folder name cannot contain a NUL"):
        prepare_output_folder(tmp_path / "a\0b")

def test_bad_device_and_accelerator_fail_before_the_render(tmp_path, capsys):
    small = ["render", "cornell", "--spp", "1", "--resolution", "8x8", "--no-progress", "--out", str(tmp_path)]
    assert main(small + ["--device", "tpu"]) == 2
    _one_line_error(capsys, "'tpu'")
    assert main(small + ["--set", "device=gpu"]) == 2
    _one_line_error(capsys, "'gpu'")
    if not torch.cuda.is_available():
        assert main(small + ["--device", "cuda:1"]) == 2
        _one_line_error(capsys, "'cuda:1'", "CUDA is not available")
    assert main(small + ["--dist-timeout=-1"]) == 2
    _one_line_error(capsys, "--dist-timeout")


def test_triton_accelerator_on_the_cpu_is_a_clear_error(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("TRITON_INTERPRET", raising=False)
    assert main(["render", "cornell", "--spp", "1", "--resolution", "8x8", "--no-progress", "--device", "cpu",
                 "--accel", "triton", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "accel 'triton'" in err and "CUDA" in err and "Traceback" not in err


def test_a_resolution_too_large_for_memory_is_a_one_line_error(tmp_path, capsys):
    assert main(["render", "cornell", "--resolution", "100000x100000", "--no-progress", "--device", "cpu",
                 "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "100000x100000" in err and "GiB" in err and len(err.strip().splitlines()) == 1


def test_outputs_get_the_mode_of_an_ordinary_write(tmp_path):
    import os
    import stat

    from torchpt.io.images import write_image

    old = os.umask(0o022)
    try:
        p = write_image(tmp_path / "a.exr", np.zeros((2, 2, 3), np.float32))
        assert stat.S_IMODE(p.stat().st_mode) == 0o644
        os.chmod(p, 0o600)  # a file that exists keeps its mode
        write_image(p, np.ones((2, 2, 3), np.float32))
        assert stat.S_IMODE(p.stat().st_mode) == 0o600
    finally:
        os.umask(old)


def test_torchpt_warnings_print_as_one_line():
    from pathlib import Path

    from torchpt import cli

    ours = str(Path(torchpt.__file__).parent / "io" / "txt_scene.py")
    assert cli.format_warning(UserWarning("s.txt:3: OBJECT 0: dropped 1 triangle"), UserWarning, ours, 410,
                               "cache[key] = load_mesh(path)") == "torchpt: warning: s.txt:3: OBJECT 0: dropped 1 triangle\n"
    theirs = cli.format_warning(UserWarning("x"), UserWarning, "/usr/lib/python3/site-packages/foo.py", 7, "")
    assert "foo.py:7" in theirs and "UserWarning" in theirs


def test_a_txt_file_name_with_a_folder_part_names_the_files_by_its_last_part(tmp_path, capsys):
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "data" / "tiny.txt").read_text()
    scene = tmp_path / "s.txt"
    scene.write_text(text.replace("FILE tiny", "FILE renders/tiny"))
    out = tmp_path / "out"
    assert main(["render", str(scene), "--spp", "1", "--resolution", "8x6", "--out", str(out), "--no-progress"]) == 0
    assert (out / "tiny.exr").is_file() and (out / "tiny.png").is_file()
    assert not (out / "renders").exists()
    assert "error" not in capsys.readouterr().err


def test_render_options_or_a_scene_without_the_command_render(tmp_path, capsys):
    """`torchpt --spp 1 ...` and `torchpt cornell ...` mean `torchpt render ...`; a word
    that is neither a command nor a scene stays an "invalid choice" naming the commands."""
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["--spp", "1", "--resolution", "4x4", "--out", str(a), "--no-progress"]) == 0
    assert main(["cornell", "--spp", "1", "--resolution", "4x4", "--out", str(b), "--no-progress"]) == 0
    assert (a / "cornell.exr").is_file() and (b / "cornell.exr").is_file()
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(["rendr"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "invalid choice: 'rendr'" in err and "render" in err


@pytest.mark.parametrize("flag,value,message", [
    ("--spp", "0", "argument --spp: must be >= 1, got 0"),
    ("--depth", "0", "argument --depth: must be >= 1, got 0"),
    ("--depth", "two", "argument --depth: expected a whole number, got 'two'"),
])
def test_a_count_below_one_on_the_command_line_names_the_option(tmp_path, capsys, flag, value, message):
    with pytest.raises(SystemExit) as e:
        main(["render", flag, value, "--out", str(tmp_path), "--no-progress"])
    assert e.value.code == 2
    assert message in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_the_cleaner_image_hint_keeps_the_users_config_and_overrides(tmp_path, capsys):
    """The suggested command renders the same scene with the same settings: only the
    samples and the resolution change."""
    cfg = tmp_path / "my config.yaml"
    cfg.write_text("render:\n  max_depth: 3\n")
    out = tmp_path / "o"
    assert main(["cornell", "--config", str(cfg), "--set", "render.seed=7", "--set=render.spp=2", "--resolution",
                 "4x4", "--out", str(out), "--no-progress", "--device", "cpu"]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if "cleaner image" in x)
    hint = line.split("`")[1]
    import shlex

    words = shlex.split(hint)
    assert words[:3] == ["torchpt", "render", "cornell"]
    assert words[words.index("--config") + 1] == str(cfg)
    assert words[words.index("--set") + 1] == "render.seed=7"
    assert words[words.index("--spp") + 1] == "16" and words[words.index("--resolution") + 1] == "8x8"
    # the user's spp came from a --set, which would be applied after the hint's --spp
    assert "--set=render.spp=2" not in words and "4x4" not in words
