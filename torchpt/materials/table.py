"""The material table: one row per material id, the columns every BSDF reads."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch


@dataclass
class MaterialTable:
    """One row per material id. Shapes: (M,) or (M, 3).

    ``kind`` selects the BSDF (see ``torchpt.materials.registry``). The colour and
    emission columns are the differentiable leaves reachable via ``Scene.parameters()``.
    """

    kind: torch.Tensor            # (M,) int64
    base_color: torch.Tensor      # (M, 3)
    specular_color: torch.Tensor  # (M, 3)
    emission: torch.Tensor        # (M, 3)
    ior: torch.Tensor             # (M,)
    p_reflect: torch.Tensor       # (M,)
    p_refract: torch.Tensor       # (M,)
    schlick: torch.Tensor         # (M,) 1.0 = Schlick Fresnel
    roughness: torch.Tensor       # (M,)
    metallic: torch.Tensor        # (M,)
    # Texture ids (M,) int64 into Scene.textures, -1 = none (see torchpt.textures).
    tex_base_color: torch.Tensor | None = None
    tex_normal: torch.Tensor | None = None
    tex_roughness_metallic: torch.Tensor | None = None
    tex_emission: torch.Tensor | None = None
    names: list[str] = field(default_factory=list)

    def has_textures(self) -> bool:
        return any(t is not None and bool((t >= 0).any()) for t in
                   (self.tex_base_color, self.tex_normal, self.tex_roughness_metallic, self.tex_emission))

    def __len__(self) -> int:
        return int(self.kind.shape[0])

    def kinds_present(self) -> list[int]:
        return sorted(set(self.kind.tolist()))

