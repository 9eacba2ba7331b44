"""The film: per-pixel accumulation of path radiance and first-hit AOVs.

Sums are updated out of place (``index_add``, not ``index_add_``), so the image
stays a differentiable function of the material table.
"""

from __future__ import annotations

import torch

from torchpt.integrator import AOV_CHANNELS, BatchResult


class Film:
    """Accumulates batches into an H x W image. Buffers are (H*W, C)."""

    def __init__(self, width: int, height: int, device: torch.device, dtype: torch.dtype = torch.float32) -> None:
        self.width, self.height = width, height
        n = width * height
        self.sum = torch.zeros(n, 3, device=device, dtype=dtype)
        self.sum_sq = torch.zeros(n, 3, device=device, dtype=dtype)
        self.aov_sums = {k: torch.zeros(n, c, device=device, dtype=dtype) for k, c in AOV_CHANNELS.items()}
        self.material = torch.full((n,), -1, device=device, dtype=torch.int64)
        self.samples = 0
        self.nonfinite = torch.zeros((), device=device, dtype=torch.int64)

    def add(self, batch: BatchResult, samples: int) -> None:
        """Add a batch holding ``samples`` samples of every pixel."""
        L = batch.radiance
        bad = ~torch.isfinite(L).all(dim=-1)
        # A non-finite path would poison its pixel forever: count it and drop it.
        self.nonfinite = self.nonfinite + bad.sum()
        L = torch.where(bad[:, None], 0.0, L)
        self.sum = self.sum.index_add(0, batch.pixel, L)
        self.sum_sq = self.sum_sq.index_add(0, batch.pixel, (L * L).detach())
        for k, v in batch.aov_sums.items():
            self.aov_sums[k] = self.aov_sums[k] + v
        if batch.material is not None:
            self.material = batch.material
        self.samples += samples

    def color(self) -> torch.Tensor:
        """Mean radiance (H, W, 3)."""
        return (self.sum / max(self.samples, 1)).reshape(self.height, self.width, 3)

    def variance(self) -> torch.Tensor:
        """Per-pixel variance of the mean estimate (H, W, 3): sample variance / spp."""
        n = max(self.samples, 1)
        mean = self.sum.detach() / n
        var = (self.sum_sq / n - mean * mean).clamp_min(0.0) * (n / max(n - 1, 1))
        return (var / n).reshape(self.height, self.width, 3)

    def aovs(self) -> dict[str, torch.Tensor]:
        """First-hit AOVs averaged over samples (H, W, C); ``material`` from sample 0."""
        n = max(self.samples, 1)
        out = {k: (v / n).reshape(self.height, self.width, -1) for k, v in self.aov_sums.items()}
        normal = out["normal"]
        out["normal"] = normal / normal.norm(dim=-1, keepdim=True).clamp_min(1e-12) * (normal.norm(dim=-1, keepdim=True) > 1e-6)
        out["material"] = self.material.reshape(self.height, self.width, 1).to(self.sum.dtype)
        return out

    def reduce_across_ranks(self) -> None:
        """Sum every rank's partial film (torch.distributed must be initialised)."""
        from torchpt.distributed import all_reduce_max, all_reduce_sum

        names = list(self.aov_sums)
        count = torch.tensor([float(self.samples)], device=self.sum.device)
        reduced = all_reduce_sum([self.sum, self.sum_sq, self.nonfinite.to(self.sum.dtype), count,
                                  *(self.aov_sums[k] for k in names)])
        self.sum, self.sum_sq = reduced[0], reduced[1]
        self.nonfinite = reduced[2].round().to(torch.int64)
        self.samples = int(round(float(reduced[3])))
        self.aov_sums = dict(zip(names, reduced[4:]))
        self.material = all_reduce_max(self.material)  # only the rank holding sample 0 has ids >= 0
