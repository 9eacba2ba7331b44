"""The viewer's denoise.yaml: saved settings are a render config the renderer reads,
learned ones load, bad files name themselves."""

from __future__ import annotations

import pytest
import yaml

from torchpt.api import denoise_settings
from torchpt.config import load_render_config
from torchpt.denoise import DenoiseSettings
from torchpt.errors import ConfigError
from torchpt.view import load_denoise_yaml, save_denoise_yaml


@pytest.mark.parametrize("settings", [
    DenoiseSettings(levels=3, phi_color=2.5, phi_normal=0.02, phi_position=0.5, color_decay=0.7,
                    demodulate_albedo=False, use_variance=True, sigma_luminance=3.0),
    DenoiseSettings(levels=2, phi_color=(1.0, 2.0), phi_normal=(0.1, 0.2), phi_position=0.3),
    DenoiseSettings(filter_size=30),
])
def test_saved_settings_are_a_render_config(tmp_path, settings):
    path = save_denoise_yaml(tmp_path / "sub" / "denoise.yaml", settings)
    # What `torchpt render --config FILE` does with it:
    cfg = load_render_config(path)
    assert denoise_settings(cfg.denoise) == settings
    assert load_denoise_yaml(path) == settings


def test_loads_a_train_denoiser_file(tmp_path):
    # The layout `torchpt train-denoiser` writes: comment lines, then one denoise: block.
    path = tmp_path / "denoise.yaml"
    path.write_text("# Learned by `torchpt train-denoiser`\n" + yaml.safe_dump(
        {"denoise": {"levels": 2, "phi_color": [3.1, 1.2], "phi_normal": [0.05, 0.04], "phi_position": 0.2,
                     "color_decay": 0.5, "demodulate_albedo": True, "use_variance": False,
                     "sigma_luminance": 4.0, "backend": "auto"}}, default_flow_style=None))
    s = load_denoise_yaml(path)
    assert s.levels == 2 and s.phi_color == (3.1, 1.2) and s.phi_position == 0.2


@pytest.mark.parametrize("text, match", [
    ("render: {spp: 4}\n", "no denoise: block"),
    ("denoise: {phi_colour: 1}\n", "phi_colour"),
    ("denoise: {phi_color: -1}\n", "phi_color"),
    ("denoise: [1, 2\n", "invalid YAML"),
])
def test_bad_files_name_the_file_and_key(tmp_path, text, match):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=match) as info:
        load_denoise_yaml(path)
    assert str(path) in str(info.value)


def test_missing_and_empty_paths(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_denoise_yaml(tmp_path / "none.yaml")
    with pytest.raises(ConfigError, match="path"):
        load_denoise_yaml("  ")
    with pytest.raises(ConfigError, match=".yaml"):
        save_denoise_yaml(tmp_path / "settings.txt", DenoiseSettings())
