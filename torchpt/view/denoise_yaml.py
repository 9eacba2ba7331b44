"""The viewer's two uses of a ``denoise.yaml``: load the learned φ's that
``torchpt train-denoiser`` wrote, and save the current settings as a file that
``torchpt render --config`` accepts. Both go through the render config's own reader
and :class:`~torchpt.denoise.DenoiseSettings`, so a file saved here is exactly one the
renderer reads."""

from __future__ import annotations

from pathlib import Path

import yaml

from torchpt.config import load_render_config
from torchpt.denoise import DenoiseSettings
from torchpt.errors import ConfigError
from torchpt.io.atomic import write_text_atomic
from torchpt.io.images import prepare_output_folder

__all__ = ["load_denoise_yaml", "save_denoise_yaml"]

HEADER = ("# Denoiser settings saved by `torchpt view`. `torchpt render --config THIS_FILE --denoise`\n"
          "# renders with them; the denoise: block pastes into any render config.\n")


def load_denoise_yaml(path: str | Path) -> DenoiseSettings:
    """The ``denoise:`` block of a render config (a ``denoise.yaml`` of ``train-denoiser``).

    Raises:
        ConfigError: naming the file for a missing file, bad YAML, an unknown key or a
            bad value, or a file without a ``denoise:`` block.
    """
    if not str(path).strip():
        raise ConfigError("learned φ's: give the path of a denoise.yaml (torchpt train-denoiser writes one)")
    cfg = load_render_config(path)
    if cfg.denoise is None:
        raise ConfigError(f"{path}: has no denoise: block of denoiser settings")
    try:
        return DenoiseSettings.from_mapping(cfg.denoise, "denoise")
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


def save_denoise_yaml(path: str | Path, settings: DenoiseSettings) -> Path:
    """Write ``settings`` as a render config holding only its ``denoise:`` block, atomically."""
    p = Path(str(path).strip())
    if not str(path).strip() or p.suffix.lower() not in (".yaml", ".yml"):
        raise ConfigError(f"save settings to {str(path)!r}: give a .yaml file name")
    prepare_output_folder(p.parent if str(p.parent) else ".", "save settings to: folder")
    values = {k: v for k, v in settings.to_dict().items() if v is not None}
    return write_text_atomic(p, HEADER + yaml.safe_dump({"denoise": values}, sort_keys=False,
                                                        default_flow_style=None))
