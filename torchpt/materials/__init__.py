"""Materials: the BSDF contract, one file per BSDF, a registry by type name.

``BSDFS[kind]`` is the BSDF object for a material-table ``kind``; emitters have no
BSDF (paths end on them).
"""

from torchpt.materials.base import BSDF, BSDFSample
from torchpt.materials.dielectric import Dielectric
from torchpt.materials.diffuse import Diffuse
from torchpt.materials.mirror import Mirror
from torchpt.materials.mixture import Mixture
from torchpt.materials.pbr import PBR
from torchpt.materials.rough_dielectric import RoughDielectric
from torchpt.materials.registry import EMITTER, KIND_NAMES, MATERIAL_TYPES

BSDFS: dict[int, BSDF] = {b.kind: b for b in (Diffuse(), Mirror(), Dielectric(), Mixture(), PBR(), RoughDielectric())}
EMITTER_KIND = EMITTER.kind

__all__ = ["BSDF", "BSDFSample", "BSDFS", "EMITTER_KIND", "KIND_NAMES", "MATERIAL_TYPES"]
