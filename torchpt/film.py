"""The film: per-pixel accumulation of path radiance and first-hit AOVs.

Sums are updated out of place (``index_add``, not ``index_add_``), so the image
stays a differentiable function of the material table.
"""

from __future__ import annotations

import torch

from torchpt.integrator import AOV_CHANNELS, BatchResult


class Film:
    """Accumulates batches into an H x W image. Buffers are (H*W, C).

    Each pixel keeps its own sample count, as a tiled render (an image too large for one
    batch of all its pixels) that is interrupted part-way through a pass has taken one
    more sample in some pixels than in others; every pixel's mean stays unbiased.
    """

    def __init__(self, width: int, height: int, device: torch.device, dtype: torch.dtype = torch.float32) -> None:
        self.width, self.height = width, height
        n = width * height
        self.sum = torch.zeros(n, 3, device=device, dtype=dtype)
        self.sum_sq = torch.zeros(n, 3, device=device, dtype=dtype)
        self.aov_sums = {k: torch.zeros(n, c, device=device, dtype=dtype) for k, c in AOV_CHANNELS.items()}
        self.material = torch.full((n,), -1, device=device, dtype=torch.int64)
        self.counts = torch.zeros(n, device=device, dtype=dtype)
        self.nonfinite = torch.zeros((), device=device, dtype=torch.int64)

    @staticmethod
    def bytes_per_pixel(dtype: torch.dtype = torch.float32) -> int:
        """Device memory the film holds per pixel (sums, AOV sums, count, material id)."""
        floats = 3 + 3 + sum(AOV_CHANNELS.values()) + 1
        return floats * torch.empty((), dtype=dtype).element_size() + 8

    def add(self, batch: BatchResult, samples: int) -> None:
        """Add a batch holding ``samples`` samples of every pixel it covers (its
        ``pixel_start`` and ``pixel_count``)."""
        L = batch.radiance
        bad = ~torch.isfinite(L).all(dim=-1)
        # A non-finite path would poison its pixel forever: count it and drop it.
        self.nonfinite = self.nonfinite + bad.sum()
        L = torch.where(bad[:, None], 0.0, L)
        if L.requires_grad or self.sum.requires_grad:  # out of place: the image stays differentiable
            self.sum = self.sum.index_add(0, batch.pixel, L)
        else:  # in place: a tile of a large image must not copy the whole film
            self.sum.index_add_(0, batch.pixel, L)
        self.sum_sq.index_add_(0, batch.pixel, (L * L).detach())
        p0 = batch.pixel_start
        p1 = self.counts.shape[0] if batch.pixel_count is None else p0 + batch.pixel_count
        for k, v in batch.aov_sums.items():
            self.aov_sums[k][p0:p1] += v
        if batch.material is not None:
            self.material[p0:p1] = batch.material
        self.counts[p0:p1] += samples

    @property
    def samples(self) -> int:
        """Samples every pixel has (the fewest any pixel has; a host sync)."""
        return int(self.counts.min()) if self.counts.numel() else 0

    def _n(self) -> torch.Tensor:
        return self.counts.clamp_min(1)[:, None]

    def color(self) -> torch.Tensor:
        """Mean radiance (H, W, 3)."""
        return (self.sum / self._n()).reshape(self.height, self.width, 3)

    def variance(self) -> torch.Tensor:
        """Per-pixel variance of the mean estimate (H, W, 3): sample variance / spp."""
        n = self._n()
        mean = self.sum.detach() / n
        var = (self.sum_sq / n - mean * mean).clamp_min(0.0) * (n / (n - 1).clamp_min(1))
        return (var / n).reshape(self.height, self.width, 3)

    def aovs(self) -> dict[str, torch.Tensor]:
        """First-hit AOVs averaged over samples (H, W, C); ``material`` from sample 0."""
        n = self._n()
        out = {k: (v / n).reshape(self.height, self.width, -1) for k, v in self.aov_sums.items()}
        normal = out["normal"]
        out["normal"] = normal / normal.norm(dim=-1, keepdim=True).clamp_min(1e-12) * (normal.norm(dim=-1, keepdim=True) > 1e-6)
        out["material"] = self.material.reshape(self.height, self.width, 1).to(self.sum.dtype)
        return out

    def reduce_across_ranks(self) -> None:
        """Sum every rank's partial film (torch.distributed must be initialised)."""
        from torchpt.distributed import all_reduce_max, all_reduce_sum

        names = list(self.aov_sums)
        reduced = all_reduce_sum([self.sum, self.sum_sq, self.nonfinite.to(self.sum.dtype), self.counts,
                                  *(self.aov_sums[k] for k in names)])
        self.sum, self.sum_sq = reduced[0], reduced[1]
        self.nonfinite = reduced[2].round().to(torch.int64)
        self.counts = reduced[3].round()
        self.aov_sums = dict(zip(names, reduced[4:]))
        self.material = all_reduce_max(self.material)  # only the rank holding sample 0 has ids >= 0
