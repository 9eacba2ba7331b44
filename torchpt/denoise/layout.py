"""Image layout changes between the tracer's H×W×C images and the filter's B×C×H×W
batches (a leaf module: the trainer, the benchmark and the CLI share it)."""

from __future__ import annotations

import torch

__all__ = ["hwc_to_bchw", "bchw_to_hwc"]


def hwc_to_bchw(image: torch.Tensor) -> torch.Tensor:
    """H×W×C → 1×C×H×W (contiguous)."""
    return image.permute(2, 0, 1)[None].contiguous()


def bchw_to_hwc(batch: torch.Tensor) -> torch.Tensor:
    """1×C×H×W → H×W×C (a view)."""
    return batch[0].permute(1, 2, 0)
