"""The BSDF contract (after Mitsuba 3): ``sample``, ``eval``, ``pdf``, in the local frame.

The local frame has the outward shading normal as +z. ``wi`` points away from the
surface towards where the ray came from; ``wo`` is the scattered direction. Both
are unit vectors (N, 3). Parameters are gathered from the material table by the
material id of each ray, out of place, so gradients reach the table.

``eval`` returns f(wi, wo) * |cos(wo)| (N, 3); ``pdf`` the solid-angle density of
``sample`` (N,), 0 for delta lobes; ``sample`` returns a :class:`BSDFSample` whose
``weight`` is f * |cos| / pdf (or the lobe weight for a delta lobe).
"""

from __future__ import annotations

from dataclasses import dataclass

from typing import TYPE_CHECKING

import torch

from torchpt.rays import rows

if TYPE_CHECKING:
    from torchpt.materials.table import MaterialTable


@dataclass(frozen=True)
class BSDFSample:
    """wo (N, 3) local direction; weight (N, 3); pdf (N,) (inf-free, 0 marks delta);
    delta (N,) bool: sampled from a Dirac lobe (no light sampling / MIS)."""

    wo: torch.Tensor
    weight: torch.Tensor
    pdf: torch.Tensor
    delta: torch.Tensor


class BSDF:
    """Base class: one subclass per material type, registered by ``kind``."""

    name: str = ""
    kind: int = -1
    has_delta: bool = False  # some lobe is a Dirac delta
    has_smooth: bool = True  # some lobe has a density (light sampling is useful)

    def sample(self, mat: MaterialTable, mid: torch.Tensor, wi: torch.Tensor, u: torch.Tensor) -> BSDFSample:
        """Sample wo for (N,) material ids ``mid``, incoming ``wi`` (N, 3), randoms ``u`` (N, 3)."""
        raise NotImplementedError

    def eval(self, mat: MaterialTable, mid: torch.Tensor, wi: torch.Tensor, wo: torch.Tensor) -> torch.Tensor:
        return torch.zeros_like(wi)

    def pdf(self, mat: MaterialTable, mid: torch.Tensor, wi: torch.Tensor, wo: torch.Tensor) -> torch.Tensor:
        return torch.zeros_like(wi[:, 0])

    def albedo(self, mat: MaterialTable, mid: torch.Tensor) -> torch.Tensor:
        """The colour a G-buffer shows for this material (N, 3)."""
        return rows(mat.base_color, mid)


def reflect_local(wi: torch.Tensor) -> torch.Tensor:
    """Mirror direction about +z in the local frame."""
    return torch.stack([-wi[:, 0], -wi[:, 1], wi[:, 2]], dim=-1)


def same_hemisphere(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return a[:, 2] * b[:, 2] > 0
