"""The ray-query contract every intersector keeps, and shadow rays through it.

:class:`Intersector` is the contract: ``closest_hit(origin, direction)`` and
``any_hit(origin, direction, t_max)``. An intersector whose queries never wait on the device
and copy nothing from the host (fixed launch grids, no data-dependent sizes) says so
with ``capturable = True``, which lets a CUDA graph hold them (:mod:`torchpt.graphs`);
one without the attribute is taken not to. A leaf module: the intersectors
(:mod:`~torchpt.geometry.brute`, :mod:`~torchpt.geometry.bvh`, ...) and the tracer import it.
"""

from __future__ import annotations

from typing import Protocol

import torch

from torchpt.rays import HitBatch


class Intersector(Protocol):
    num_triangles: int

    def closest_hit(self, origin: torch.Tensor, direction: torch.Tensor) -> HitBatch: ...

    def any_hit(self, origin: torch.Tensor, direction: torch.Tensor, t_max: torch.Tensor) -> torch.Tensor: ...


def add_unoccluded(accel, origin: torch.Tensor, direction: torch.Tensor, t_max: torch.Tensor, path: torch.Tensor,
                   contrib: torch.Tensor, radiance: torch.Tensor) -> torch.Tensor:
    """Shadow rays' light: ``radiance`` (P, 3) plus ``contrib`` (N, 3) at rows ``path``
    (N,) for the rays (origin, direction (N, 3), t_max (N,)) that nothing blocks before
    t_max. Through the accelerator's fused kernel where it has one (which may add in
    place, without gradients); else an any-hit query and an out-of-place ``index_add``."""
    fused = getattr(accel, "add_unoccluded", None)
    if fused is not None:
        return fused(origin, direction, t_max, path, contrib, radiance)
    return add_unoccluded_by_mask(accel, origin, direction, t_max, path, contrib, radiance)


def add_unoccluded_by_mask(accel, origin, direction, t_max, path, contrib, radiance) -> torch.Tensor:
    """:func:`add_unoccluded` through ``accel.any_hit``: the reference, differentiable."""
    blocked = accel.any_hit(origin, direction, t_max)
    return radiance.index_add(0, path, torch.where(blocked[:, None], 0.0, contrib))
