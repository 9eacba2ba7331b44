"""What the training jobs share: loading a job config, the losses, checkpoints, strip images."""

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


#: The checkpoint layout both training jobs write; a file of another version is refused.
CHECKPOINT_VERSION = 1

# Settings a resumed job may change: they do not alter what a step computes.
RESUMABLE = frozenset({("train", "steps"), ("train", "checkpoint_every"), ("train", "log_every"),
                       ("train", "validate_every"), ("device",), ("out",), ("threads",), ("data", "cache")})


def config_differences(a: dict[str, Any], b: dict[str, Any], prefix: tuple[str, ...] = ()) -> list[str]:
    """``key: old in the checkpoint, new now`` for each setting outside RESUMABLE that
    differs between the job configs ``a`` (checkpoint) and ``b`` (now); ``denoise`` is
    compared whole."""
    out = []
    for key in sorted(set(a) | set(b)):
        path = prefix + (key,)
        va, vb = a.get(key), b.get(key)
        if isinstance(va, dict) and isinstance(vb, dict) and path != ("denoise",):
            out += config_differences(va, vb, path)
        elif va != vb and path not in RESUMABLE:
            out.append(f"{'.'.join(path)}: {va!r} in the checkpoint, {vb!r} now")
    return out


def checkpoint_to_resume(path: Path, resume: bool, fresh: bool) -> bool:
    """Whether the job continues the checkpoint at ``path``: a ConfigError when one is
    there and neither ``resume`` nor ``fresh`` says what to do with it, so that a
    finished job is not overwritten by accident."""
    if path.exists() and not (resume or fresh):
        raise ConfigError(f"{path}: a training checkpoint is already there; pass --resume to continue it "
                          "or --fresh to start over (it is replaced at the first checkpoint)")
    return resume and path.exists()


def save_checkpoint(path: Path, out: str | Path, fmt: str, config: dict[str, Any], state: dict[str, Any]) -> Path:
    """Write ``state`` (tensors, numbers, lists) with the format tag, the version and the
    job's ``config`` to ``path`` atomically, making ``out`` if needed."""
    from torchpt.io.atomic import atomic_path
    from torchpt.io.images import prepare_output_folder

    prepare_output_folder(out, "out")
    with atomic_path(path) as tmp:
        torch.save({"format": fmt, "version": CHECKPOINT_VERSION, "config": config, **state}, tmp)
    return path


def load_checkpoint(path: Path, fmt: str, config: dict[str, Any]) -> dict[str, Any]:
    """The checkpoint at ``path`` as :func:`save_checkpoint` wrote it; a ConfigError
    naming the file when it is unreadable, of another job or version, or made with
    settings (``config``) that would make resuming it a different job."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unreadable file gets the same clear message
        raise ConfigError(f"{path}: not a readable torchpt training checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(state, dict) or state.get("format") != fmt:
        raise ConfigError(f"{path}: not a {fmt} checkpoint")
    if state.get("version") != CHECKPOINT_VERSION:
        raise ConfigError(f"{path}: checkpoint version {state.get('version')!r}; this torchpt reads "
                          f"version {CHECKPOINT_VERSION} (start over with --fresh)")
    diffs = config_differences(state.get("config") or {}, config)
    if diffs:
        raise ConfigError(f"{path}: was made with other settings, so resuming would not continue it: "
                          + "; ".join(diffs) + " (start over with --fresh, or use another out folder)")
    return state


def strip_png(path: Path, images: list[torch.Tensor], tonemap_mode: str = "clamp") -> Path:
    """Write (H, W, 3) linear images side by side, 2-pixel white gaps, tone-mapped."""
    from torchpt.io.images import write_image
    from torchpt.tonemap import tonemap

    imgs = [tonemap(img.detach().float().cpu(), mode=tonemap_mode) for img in images]
    gap = torch.ones(imgs[0].shape[0], 2, 3)
    write_image(path, torch.cat([x for img in imgs for x in (img, gap)][:-1], dim=1).numpy())
    return path
