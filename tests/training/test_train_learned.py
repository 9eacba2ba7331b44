"""``torchpt train-denoiser`` with ``model: learned``: config checks and a tiny job end to end."""

from __future__ import annotations

import json

import pytest
import torch

from torchpt.errors import ConfigError
from torchpt.training.denoiser import TrainDenoiserConfig, load_train_config, scene_lists, validate_train_config
from torchpt.training.learned import srgb_loss
from torchpt.training.procedural import scene_yaml


def _tiny(tmp_path, **train) -> TrainDenoiserConfig:
    cfg = TrainDenoiserConfig(out=str(tmp_path / "out"), model="learned", network={"width": 4, "downsample": 2},
                              threads=1, denoise={"levels": 2})
    d = cfg.data
    d.scenes, d.validation, d.resolution = [], [], (12, 12)
    d.procedural_train, d.procedural_validation, d.procedural_seed = 1, 1, 700
    d.input_spps, d.inputs_per_scene, d.reference_spp = [1, 2], 1, 4
    cfg.train.steps, cfg.train.lr, cfg.train.loss, cfg.train.crop, cfg.train.batch = 3, 0.01, "srgb", 8, 2
    cfg.train.checkpoint_every, cfg.train.log_every = 2, 1
    for k, v in train.items():
        setattr(cfg.train, k, v)
    return validate_train_config(cfg)


def test_config_checks(tmp_path):
    cfg = load_train_config("configs/train/denoiser-net.yaml")
    assert cfg.model == "learned" and cfg.train.loss == "srgb" and cfg.data.spps == [1, 4, 16]
    bad = {"model": "unet", "network": {"depth": 3}, "threads": 0}
    c = TrainDenoiserConfig()
    c.train.validate_every = 10  # selects the learned model's weights only
    with pytest.raises(ConfigError, match="validate_every"):
        validate_train_config(c)
    for key, value in bad.items():
        c = TrainDenoiserConfig()
        setattr(c, key, value)
        if key == "network":
            c.model = "learned"
        with pytest.raises(ConfigError, match=key):
            validate_train_config(c)
    c = TrainDenoiserConfig()
    c.train.loss = "srgb"  # the sRGB loss trains the network only
    with pytest.raises(ConfigError, match="train.loss"):
        validate_train_config(c)
    c = TrainDenoiserConfig()
    c.data.input_spps = [1, 2048]
    with pytest.raises(ConfigError, match="reference_spp"):
        validate_train_config(c)


def test_procedural_scenes_are_deterministic_and_held_out(tmp_path):
    assert scene_yaml(3) == scene_yaml(3) and scene_yaml(3) != scene_yaml(4)
    cfg = _tiny(tmp_path)
    cfg.data.procedural_train, cfg.data.procedural_validation = 3, 2
    train, val = scene_lists(cfg)
    assert len(train) == 3 and len(val) == 2 and not set(train) & set(val)
    assert val[0].endswith("procedural-1700.yaml")  # validation seeds 1000 + procedural_seed …


def test_srgb_loss_is_the_bench_metric():
    from torchpt.bench.denoise_quality import score_psnr

    g = torch.Generator().manual_seed(0)
    a, b = torch.rand(1, 3, 8, 8, generator=g) * 1.5, torch.rand(1, 3, 8, 8, generator=g)
    mse = float(srgb_loss(a, b))
    psnr = score_psnr(a[0].permute(1, 2, 0).numpy(), b[0].permute(1, 2, 0).numpy())
    assert abs(10 * torch.log10(torch.tensor(1 / mse)).item() - psnr) < 1e-3


@pytest.mark.slow
def test_tiny_job_end_to_end(tmp_path):
    from torchpt.denoise import LearnedATrous
    from torchpt.denoise.safetensors_file import read_safetensors
    from torchpt.training.denoiser import train_denoiser

    cfg = _tiny(tmp_path)
    result = train_denoiser(cfg, log=lambda m: None)
    out = tmp_path / "out"
    assert result.step == 3 and len(result.history) == 3
    assert {p.name for p in out.iterdir() if p.is_file()} >= {"learned_atrous.safetensors", "metrics.json",
                                                              "comparison.png", "checkpoint.pt"}
    assert [p.name for p in out.glob("*.pt")] == ["checkpoint.pt"]  # the weights are not a pickle
    assert read_safetensors(out / "learned_atrous.safetensors").metadata["width"] == "4"
    m = LearnedATrous.load(out / "learned_atrous.safetensors")
    assert m.levels == 2 and m.net.width == 4
    doc = json.loads((out / "metrics.json").read_text())
    roles = {v["role"] for v in doc["scores"].values()}
    assert roles == {"train", "validation"}
    assert result.settings.model == "learned" and result.settings.weights.endswith("learned_atrous.safetensors")
    assert doc["weights_step"] == 3  # no validate_every: the last weights
    # with validate_every the written weights are those of the lowest validation loss
    best_cfg = _tiny(tmp_path / "best", validate_every=1)
    best = train_denoiser(best_cfg, log=lambda m: None)
    vals = json.loads((tmp_path / "best" / "out" / "metrics.json").read_text())
    steps, losses = zip(*vals["validation_history"])
    assert list(steps) == [1, 2, 3] and vals["weights_step"] == steps[losses.index(min(losses))]
    assert best.step == 3
    # an existing checkpoint is not replaced by accident; --resume continues it
    with pytest.raises(ConfigError, match="checkpoint"):
        train_denoiser(_tiny(tmp_path), log=lambda m: None)
    again = train_denoiser(_tiny(tmp_path, steps=4), resume=True, log=lambda m: None)
    assert again.step == 4 and again.history[:3] == result.history
    # a setting that changes what a step computes cannot be resumed under the old steps
    with pytest.raises(ConfigError, match=r"train\.lr: 0\.01 in the checkpoint, 0\.02 now"):
        train_denoiser(_tiny(tmp_path, steps=5, lr=0.02), resume=True, log=lambda m: None)
