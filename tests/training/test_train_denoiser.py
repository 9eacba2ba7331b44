"""torchpt train-denoiser: the fit lowers the loss, the outputs feed the renderer, an
interrupted job resumes to the same φ's, and bad configs name the key."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from torchpt.api import denoise_settings
from torchpt.cli import main
from torchpt.config import load_render_config
from torchpt.denoise import ATrous, DenoiseSettings, denoise_image
from torchpt.errors import ConfigError, TorchptError
from torchpt.training.denoiser import (
    TrainDenoiserConfig,
    build_examples,
    load_train_config,
    train_denoiser,
)

TINY = ["data.resolution=24x24", "data.reference_spp=48", "data.input_spp=2", "data.inputs_per_scene=2",
        "data.scenes=[cornell]", "data.validation=[cornell-spheres]", "device=cpu", "train.crop=16",
        "train.batch=3", "train.lr=0.1", "train.log_every=100", "train.checkpoint_every=4"]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("reference_cache")


def tiny(tmp_path, cache, *extra: str) -> TrainDenoiserConfig:
    return load_train_config(None, TINY + [f"out={tmp_path / 'job'}", f"data.cache={cache}", *extra])


def quiet(_text: str) -> None:
    pass


def test_fit_lowers_the_loss_and_feeds_the_renderer(tmp_path, cache):
    cfg = tiny(tmp_path, cache, "train.steps=30", "train.crop=null")
    res = train_denoiser(cfg, log=quiet)
    assert res.step == 30 and len(res.history) == 30 and not res.interrupted
    # Whole images every step: the loss is that of a fixed objective, so Adam must lower it.
    assert res.history[-1] < 0.9 * res.history[0]
    s = res.scores["cornell"]
    assert s["role"] == "train" and s["learned"]["relmse"] < s["start"]["relmse"] < s["noisy"]["relmse"]
    assert res.scores["cornell-spheres"]["role"] == "validation"
    assert all(isinstance(v, tuple) and len(v) == 5 for v in
               (res.settings.phi_color, res.settings.phi_normal, res.settings.phi_position))
    assert res.settings.phi_color != res.start.phi_color

    out = tmp_path / "job"
    assert {p.name for p in res.files} == {"checkpoint.pt", "denoise.yaml", "metrics.json", "comparison.png"}
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["step"] == 30 and metrics["learned"]["phi_color"] == list(res.settings.phi_color)
    # denoise.yaml is a render config whose denoise: block is the learned settings.
    rc = load_render_config(out / "denoise.yaml")
    assert denoise_settings(rc.denoise) == res.settings

    # Filtering through the settings (the render --denoise path) equals the trained Module.
    ex = build_examples(cfg, ["cornell"], torch.device("cpu"), quiet)[0]
    model = ATrous.from_settings(res.settings, per_level=True)
    with torch.no_grad():
        by_module = model(ex.color, ex.normal, ex.position, albedo=ex.albedo)[0].permute(1, 2, 0)
    hwc = {k: getattr(ex, k)[0].permute(1, 2, 0) for k in ("color", "normal", "position", "albedo", "variance")}
    by_settings = denoise_image(**hwc, settings=res.settings)
    torch.testing.assert_close(by_settings, by_module, rtol=1e-5, atol=1e-6)


def test_interrupted_job_resumes_to_the_same_phis(tmp_path, cache):
    straight = train_denoiser(tiny(tmp_path / "a", cache, "train.steps=10"), log=quiet)

    def stop_at_6(step: int) -> None:
        if step == 6:
            raise KeyboardInterrupt

    cfg = tiny(tmp_path / "b", cache, "train.steps=10")
    cut = train_denoiser(cfg, on_step=stop_at_6, log=quiet)
    assert cut.interrupted and cut.step == 6
    assert json.loads((tmp_path / "b" / "job" / "metrics.json").read_text())["interrupted"] is True
    with pytest.raises(ConfigError, match="--resume"):
        train_denoiser(cfg, log=quiet)  # an existing checkpoint is not overwritten by accident
    resumed = train_denoiser(cfg, resume=True, log=quiet)
    assert resumed.step == 10 and not resumed.interrupted
    assert resumed.history == straight.history
    assert resumed.settings == straight.settings


def test_resume_refuses_other_settings(tmp_path, cache):
    train_denoiser(tiny(tmp_path, cache, "train.steps=2"), log=quiet)
    with pytest.raises(ConfigError, match=r"data.input_spp: 2 in the checkpoint, 3 now"):
        train_denoiser(tiny(tmp_path, cache, "train.steps=4", "data.input_spp=3"), resume=True, log=quiet)
    # More steps is what resuming is for; --fresh starts over.
    assert train_denoiser(tiny(tmp_path, cache, "train.steps=4"), resume=True, log=quiet).step == 4
    assert len(train_denoiser(tiny(tmp_path, cache, "train.steps=3"), fresh=True, log=quiet).history) == 3


@pytest.mark.parametrize("override, message", [
    ("train.loss=mse", "train.loss: expected one of relmse, smape, l1, got 'mse'"),
    ("data.reference_spp=2", "data.reference_spp (2) must exceed data.input_spp (2)"),
    ("data.scenes=[]", "data.scenes: needs at least one scene"),
    ("data.scenes=cornell", "data.scenes: invalid value 'cornell' (expected a list)"),
    ("train.lr=0", "train.lr: must be a positive"),
    ("train.steps=-1", "train.steps: must be 0 or more"),
    ("denoise.phi_colour=2", "unknown denoise key(s) phi_colour"),
    ("denoise.phi_color=[1, 2]", "one per level (5), got 2"),
    ("train.bach=3", "unknown key 'train.bach'"),
    ("denoise.phi_color=[1, 2, 3, 4, 5]", "set train.per_level: true"),
])
def test_bad_values_name_the_key(tmp_path, cache, override, message):
    if "per_level" in message:
        override = [override, "train.per_level=false"]
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)").replace("[", r"\[")):
        tiny(tmp_path, cache, *([override] if isinstance(override, str) else override))


def test_bad_config_file_names_the_file(tmp_path):
    bad = tmp_path / "job.yaml"
    bad.write_text("train:\n  loss: huber\n")
    with pytest.raises(ConfigError, match=f"{bad}: train.loss"):
        load_train_config(bad)


def test_crop_larger_than_the_image(tmp_path, cache):
    with pytest.raises(ConfigError, match=r"train.crop: 32 pixels is larger than scene cornell \(24x24\)"):
        train_denoiser(tiny(tmp_path, cache, "train.crop=32"), log=quiet)


def test_shipped_config_is_the_defaults():
    shipped = dataclasses.replace(TrainDenoiserConfig(), denoise={"levels": 5, "demodulate_albedo": True,
                                                                  "use_variance": False})
    assert load_train_config("configs/train/denoiser.yaml") == shipped
    gpu = load_train_config("configs/train/denoiser-gpu.yaml")  # the same job at the full size
    assert gpu == dataclasses.replace(shipped, out="out/train-denoiser-gpu",
                                      data=dataclasses.replace(shipped.data, resolution=(128, 128)),
                                      train=dataclasses.replace(shipped.train, crop=64, batch=4))


def test_an_interrupt_says_what_finished(tmp_path, cache, capsys, monkeypatch):
    import torchpt.training.denoiser as D

    out = tmp_path / "job"
    args = ["train-denoiser", "--out", str(out), "--set", f"data.cache={out / 'cache'}"]
    for s in TINY:
        args += ["--set", s]

    def interrupted(cfg, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(D, "train_denoiser", interrupted)
    assert main(args) == 130
    assert "nothing was written" in capsys.readouterr().err and not out.exists()

    def one_reference_done(cfg, **kwargs):
        cfg.cache_dir.mkdir(parents=True)
        (cfg.cache_dir / "cornell-0123.npz").write_bytes(b"")
        raise KeyboardInterrupt

    monkeypatch.setattr(D, "train_denoiser", one_reference_done)
    assert main(args) == 130
    err = capsys.readouterr().err
    assert f"finished and kept: {out / 'cache' / 'cornell-0123.npz'}" in err and "checkpoint.pt" not in err


def test_cli_runs_and_reports(tmp_path, cache, capsys):
    args = ["train-denoiser", "--out", str(tmp_path / "cli")]
    for s in TINY + [f"data.cache={cache}", "train.steps=3"]:
        args += ["--set", s]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "cornell-spheres          validation" in out and "denoise.yaml" in out
    assert main(args) == 2  # the checkpoint is there now
    assert "--resume" in capsys.readouterr().err
    assert main(["train-denoiser", "--set", "train.loss=huber"]) == 2
    assert "train.loss" in capsys.readouterr().err


def test_module_from_and_to_settings():
    s = DenoiseSettings(levels=3, phi_color=(1.0, 2.0, 3.0), phi_normal=0.2)
    m = ATrous.from_settings(s, per_level=True)
    assert m.log_phi_normal.shape == (3,)
    back = m.to_settings(s)
    assert back.phi_normal == pytest.approx((0.2,) * 3) and back.phi_color == pytest.approx((1.0, 2.0, 3.0))
    assert ATrous.from_settings(DenoiseSettings(phi_color=3.0)).to_settings().phi_color == pytest.approx(3.0)
    assert ATrous.from_settings(s).per_level  # per-level values make a per-level Module
    with pytest.raises(ConfigError, match="per_level=True"):
        ATrous.from_settings(s, per_level=False)


def test_a_bad_scene_fails_before_any_render(tmp_path, cache, monkeypatch):
    import torchpt.api as api

    def no_render(*a, **k):
        raise AssertionError("rendered before the scenes were checked")

    monkeypatch.setattr(api, "render", no_render)
    with pytest.raises(TorchptError, match="data.validation: unknown builtin scene 'no-such-scene'"):
        train_denoiser(tiny(tmp_path, cache, "data.validation=[no-such-scene]"), log=quiet)


def test_a_non_finite_gradient_stops_the_fit(tmp_path, cache, monkeypatch):
    import torchpt.training.denoiser as D

    monkeypatch.setitem(D.LOSSES, "relmse", lambda x, ref: (x - ref).mean() * float("nan"))
    with pytest.raises(TorchptError, match="step 1: the relmse loss is nan"):
        train_denoiser(tiny(tmp_path, cache, "train.steps=3"), log=quiet)


def test_a_scene_is_trained_on_or_held_out_not_both(tmp_path, cache):
    with pytest.raises(ConfigError, match="'cornell' and 'cornell' are both the scene 'cornell'"):
        train_denoiser(tiny(tmp_path, cache, "data.validation=[cornell]"), log=quiet)
