"""What the training jobs share: loading a job config, the losses, strip images."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, TypeVar

import torch

from torchpt.config import apply_mapping, apply_override, read_yaml_file
from torchpt.errors import ConfigError

RELMSE_EPS = 1e-2  # as the benchmark's relMSE: mean((x - ref)^2 / (ref^2 + eps))


def _loss_relmse(x: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    return ((x - ref) ** 2 / (ref.detach() ** 2 + RELMSE_EPS)).mean()


def _loss_smape(x: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    return ((x - ref).abs() / (x.abs() + ref.abs() + RELMSE_EPS)).mean()


def _loss_l1(x: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    return (x - ref).abs().mean()


def _loss_l2(x: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    return ((x - ref) ** 2).mean()


# Image losses on linear HDR, (N, C, H, W) or (H, W, C) against a reference of the same shape.
LOSSES: dict[str, Callable[[torch.Tensor, torch.Tensor], torch.Tensor]] = {
    "relmse": _loss_relmse, "smape": _loss_smape, "l1": _loss_l1, "l2": _loss_l2}

Job = TypeVar("Job")


def load_job(job: Job, path: str | Path | None, overrides: list[str], validate: Callable[[Job], Any]) -> Job:
    """``job`` (a config dataclass) filled from the YAML file ``path`` (None: defaults),
    then the ``key=value`` overrides, then checked by ``validate``; every ConfigError
    names the file and the key."""
    if path is not None:
        try:
            apply_mapping(job, read_yaml_file(path))
        except ConfigError as e:
            msg = str(e)
            raise ConfigError(msg if msg.startswith(str(path)) else f"{path}: {msg}") from None
    for assignment in overrides:
        apply_override(job, assignment)
    try:
        validate(job)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}" if path is not None else str(e)) from None
    return job


def check_loss(name: Any, key: str, allowed: tuple[str, ...] | None = None) -> None:
    allowed = allowed or tuple(LOSSES)
    if name not in allowed:
        raise ConfigError(f"{key}: expected one of {', '.join(allowed)}, got {name!r}")


def strip_png(path: Path, images: list[torch.Tensor], tonemap_mode: str = "clamp") -> Path:
    """Write (H, W, 3) linear images side by side, 2-pixel white gaps, tone-mapped."""
    from torchpt.io.images import write_image
    from torchpt.tonemap import tonemap

    imgs = [tonemap(img.detach().float().cpu(), mode=tonemap_mode) for img in images]
    gap = torch.ones(imgs[0].shape[0], 2, 3)
    write_image(path, torch.cat([x for img in imgs for x in (img, gap)][:-1], dim=1).numpy())
    return path
