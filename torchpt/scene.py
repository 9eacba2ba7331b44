"""The scene: packed structure-of-arrays tensors, built once and moved to a device.

Loaders (``torchpt.io``) fill a :class:`~torchpt.scene_builder.SceneBuilder`, whose
``build`` packs everything into a :class:`Scene`: the camera, the material table
(``torchpt.materials.table``) and the primitives (``torchpt.geometry.primitives``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import torch

from torchpt.camera import Camera
from torchpt.geometry.primitives import Instances, Spheres, TriangleObjects, Triangles, corner_normals
from torchpt.geometry.transforms import affine_inverse
from torchpt.materials.registry import KIND_NAMES
from torchpt.materials.table import MaterialTable


@dataclass
class Scene:
    """Everything the integrator needs, as tensors on one device.

    Global primitive ids: ``triangles`` first, then ``spheres``, then the triangles of
    ``instances`` (see :class:`Instances`).
    """

    name: str
    camera: Camera
    materials: MaterialTable
    triangles: Triangles | None
    objects: TriangleObjects | None
    spheres: Spheres | None
    spp: int = 16
    max_depth: int = 8
    source: str | None = None
    background: Any = None  # a torchpt.environment.Environment, or None = black
    info: dict[str, Any] = field(default_factory=dict)
    textures: Any = None    # a torchpt.textures.TextureSet, or None without textures
    instances: Instances | None = None  # meshes a scene uses several times, stored once

    @property
    def num_flat_prims(self) -> int:
        """World-space triangles plus spheres: where the instances' primitive ids start."""
        return (0 if self.triangles is None else len(self.triangles)) + (0 if self.spheres is None else len(self.spheres))

    @property
    def device(self) -> torch.device:
        return self.materials.kind.device

    def to(self, device: str | torch.device, dtype: torch.dtype | None = None) -> "Scene":
        """A copy of the scene with every tensor on ``device``, floats as ``dtype``
        (None: each keeps its own, so ``scene.to("cuda")`` does not demote a float64 scene)."""

        def move(obj: Any) -> Any:
            if isinstance(obj, list):
                return [move(x) for x in obj]
            if isinstance(obj, torch.Tensor):
                if obj.is_floating_point():
                    return obj.to(device=device, dtype=dtype or obj.dtype)
                return obj.to(device=device)
            if dataclasses.is_dataclass(obj) and not isinstance(obj, type) and not isinstance(obj, Camera):
                return dataclasses.replace(obj, **{f.name: move(getattr(obj, f.name))
                                                   for f in dataclasses.fields(obj)})
            return obj

        out = move(self)
        dtype = out.materials.base_color.dtype
        if out.spheres is not None and dtype != torch.float32:
            # The stored inverse was rounded to float32; rounding errors of 1e-7 between
            # to_world and to_object would dwarf a float64 spawn offset (self-hits).
            out.spheres = dataclasses.replace(out.spheres, to_object=affine_inverse(out.spheres.to_world))
        if out.instances is not None and dtype != torch.float32:
            out.instances = out.instances.moved(self.instances.to_world.to(device))  # the same, for instances
        return out

    def bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """World AABB (min (3,), max (3,)) of all geometry, float64 on the CPU."""
        lo, hi = [], []
        if self.objects is not None and len(self.objects):
            lo.append(self.objects.bbox_min.double().amin(0).cpu())
            hi.append(self.objects.bbox_max.double().amax(0).cpu())
        if self.spheres is not None and len(self.spheres):
            # |A x| <= 0.5 * row norms of A for |x| <= 0.5: the ellipsoid's exact AABB.
            A = self.spheres.to_world[:, :, :3].double().cpu()
            c = self.spheres.to_world[:, :, 3].double().cpu()
            half = 0.5 * A.norm(dim=2)
            lo.append((c - half).amin(0))
            hi.append((c + half).amax(0))
        if self.instances is not None and len(self.instances):
            lo.append(self.instances.bbox_min.double().amin(0).cpu())
            hi.append(self.instances.bbox_max.double().amax(0).cpu())
        return torch.stack(lo).amin(0), torch.stack(hi).amax(0)

    def extent(self) -> float:
        """Largest side of the scene's bounding box (a length scale for epsilons)."""
        lo, hi = self.bounds()
        return max(float((hi - lo).max()), 1e-30)

    def recentered(self) -> tuple["Scene", torch.Tensor]:
        """A copy moved so its bounding box is centred on the origin, and the shift (3,).

        float32 ulps grow with distance from the origin; tracing a scene that lies far
        away (say at 1e4) in recentred coordinates keeps thin walls many ulps thick.
        """
        lo, hi = self.bounds()
        shift = (0.5 * (lo + hi)).to(torch.float32).double()  # representable: exact to subtract
        if float(shift.abs().max()) <= 4 * self.extent():
            return self, torch.zeros(3, dtype=torch.float64)
        dev, dt = self.materials.base_color.device, self.materials.base_color.dtype
        sh = shift.to(device=dev, dtype=dt)
        tri = obj = sph = inst = None
        if self.instances is not None:
            tw = self.instances.to_world.double().clone()
            tw[:, :, 3] = tw[:, :, 3] - shift.to(dev)
            inst = self.instances.moved(tw)
        if self.triangles is not None:
            tri = dataclasses.replace(self.triangles, vertices=self.triangles.vertices - sh)
            obj = dataclasses.replace(self.objects, bbox_min=self.objects.bbox_min - sh,
                                      bbox_max=self.objects.bbox_max - sh)
        if self.spheres is not None:
            tw = self.spheres.to_world.double().clone()
            tw[:, :, 3] = tw[:, :, 3] - shift.to(dev)
            # Invert the moved map afresh in float64: the stored inverse's translation was
            # rounded at the old, large magnitude, which would put the surface the
            # intersector sees and the one the hit point is projected onto ulps apart.
            sph = dataclasses.replace(self.spheres, to_world=tw.to(dt), to_object=affine_inverse(tw).to(dt))
        s = shift.tolist()
        cam = dataclasses.replace(self.camera, eye=tuple(e - o for e, o in zip(self.camera.eye, s)),
                                  lookat=tuple(e - o for e, o in zip(self.camera.lookat, s)))
        return dataclasses.replace(self, triangles=tri, objects=obj, spheres=sph, camera=cam, instances=inst), shift

    def flattened(self) -> "Scene":
        """This scene with its instances expanded into world-space triangles, after the scene's
        own (one object per instance), for code that reads ``triangles`` only (exporters,
        transforms); the scene itself when it has none. Renders the same."""
        inst = self.instances
        if inst is None or len(inst) == 0:
            return self
        dev = inst.vertices.device
        counts = inst.count[inst.mesh]
        k = torch.repeat_interleave(torch.arange(len(inst), device=dev), counts)
        tri = inst.start[inst.mesh][k] + torch.arange(int(counts.sum()), device=dev) - inst.offset[k]
        W, A = inst.to_world[k], inst.to_object[k][:, :, :3]
        lin = W[:, :, :3]
        unit = lambda x: x / x.norm(dim=-1, keepdim=True).clamp_min(1e-30)  # noqa: E731
        v = torch.einsum("pij,pcj->pci", lin, inst.vertices[tri]) + W[:, None, :, 3]
        override = inst.material[k]
        parts = {"vertices": v, "material": torch.where(override >= 0, override, inst.face_material[tri]),
                 "normals": None if inst.normals is None else unit(torch.einsum("pji,pcj->pci", A, inst.normals[tri])),
                 "uvs": None if inst.uvs is None else inst.uvs[tri], "tangents": None}
        if inst.tangents is not None:
            t = inst.tangents[tri]
            sign = torch.where(torch.linalg.det(lin) < 0, -1.0, 1.0).to(t.dtype)[:, None, None]
            parts["tangents"] = torch.cat([unit(torch.einsum("pij,pcj->pci", lin, t[..., :3])), t[..., 3:] * sign], -1)
        old = self.triangles
        n_old = 0 if old is None else len(old)
        if old is not None:
            for key in ("normals", "uvs", "tangents"):  # a table either side lacks: as SceneBuilder fills it
                a, b = getattr(old, key), parts[key]
                if (a is None) != (b is None):
                    fill = lambda x, like: (corner_normals(x) if key == "normals"  # noqa: E731
                                            else torch.zeros(x.shape[:2] + like.shape[2:], dtype=x.dtype, device=dev))
                    a = fill(old.vertices, b) if a is None else a
                    parts[key] = fill(v, a) if b is None else b
                parts[key] = None if parts[key] is None else torch.cat([a, parts[key]])
            parts["vertices"] = torch.cat([old.vertices, v])
            parts["material"] = torch.cat([old.material, parts["material"]])
        n_obj = 0 if self.objects is None else len(self.objects)
        obj = torch.cat([torch.zeros(0, dtype=torch.int64, device=dev) if old is None else old.object, k + n_obj])
        start = inst.offset + n_old
        prev = self.objects
        cat = lambda a, b: b if prev is None else torch.cat([a, b])  # noqa: E731
        objects = TriangleObjects(start=cat(getattr(prev, "start", None), start),
                                  count=cat(getattr(prev, "count", None), counts),
                                  bbox_min=cat(getattr(prev, "bbox_min", None), inst.bbox_min),
                                  bbox_max=cat(getattr(prev, "bbox_max", None), inst.bbox_max),
                                  names=([] if prev is None else list(prev.names)) + list(inst.names))
        triangles = Triangles(vertices=parts["vertices"], normals=parts["normals"], uvs=parts["uvs"],
                              material=parts["material"], object=obj, tangents=parts["tangents"])
        return dataclasses.replace(self, triangles=triangles, objects=objects, instances=None)

    def parameters(self) -> dict[str, torch.Tensor]:
        """Differentiable leaves by name: ``materials.base_color`` etc. (Mitsuba's ``traverse``),
        ``textures.<id>``, ``background.image``, ``triangles.vertices`` (T, 3, 3) and
        ``camera.pose`` (3, 4) ``[R | t]``, the identity until changed (made here when
        the camera has none)."""
        m = self.materials
        out = {"materials.base_color": m.base_color, "materials.specular_color": m.specular_color,
               "materials.emission": m.emission, "materials.roughness": m.roughness,
               "materials.metallic": m.metallic}
        if self.textures is not None:
            out.update({f"textures.{i}": im for i, im in enumerate(self.textures.images)})
        if self.background is not None and getattr(self.background, "image", None) is not None:
            out["background.image"] = self.background.image
        if self.triangles is not None and len(self.triangles):
            out["triangles.vertices"] = self.triangles.vertices  # interior terms only: docs/inverse_rendering.md
        if self.camera.pose is None:  # the identity, made a tensor here so that it can be fitted
            self.camera.pose = torch.eye(3, 4, dtype=self.materials.base_color.dtype, device=self.device)
        out["camera.pose"] = self.camera.pose
        return out

    def features(self) -> dict[str, bool]:
        """What the scene contains; the integrator skips everything that is False."""
        kinds = set(self.materials.kind.tolist())
        inst = self.instances is not None and len(self.instances) > 0
        return {
            "triangles": (self.triangles is not None and len(self.triangles) > 0) or inst,
            "spheres": self.spheres is not None and len(self.spheres) > 0,
            "instances": inst,
            "vertex_normals": ((self.triangles is not None and self.triangles.normals is not None)
                               or (inst and self.instances.normals is not None)),
            **{f"material:{KIND_NAMES[k]}": True for k in kinds},
            "depth_of_field": self.camera.aperture > 0,
            "background": self.background is not None,
            "textures": self.materials.has_textures(),
            "normal_maps": self.materials.tex_normal is not None and bool((self.materials.tex_normal >= 0).any()),
        }

