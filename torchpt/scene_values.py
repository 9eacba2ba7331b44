"""The render-time check of a scene's numbers (material table, textures, background).

The builders and loaders check what they are given, but the material table, the
textures and the background image are differentiable leaves (:meth:`Scene.parameters`)
that an optimiser may step to NaN or out of range after the scene was built. A NaN
roughness would crash the BSDF's table lookup deep in the bounce loop, and a NaN or
negative emission gives a silently black or negative image, so :func:`check_scene_values`
runs once per render, before any ray: one reduction per tensor and one host sync.
"""

from __future__ import annotations

import torch

from torchpt.errors import SceneError
from torchpt.materials.registry import KIND_NAMES, MATERIAL_TYPES, MAX_RADIANCE, too_bright

__all__ = ["check_scene_extent", "check_scene_values", "MAX_FLOAT32_EXTENT"]

# column -> (lowest, highest) allowed value; every value must also be finite.
_COLUMN_RANGES = {
    "base_color": (0.0, None), "specular_color": (0.0, None), "emission": (0.0, MAX_RADIANCE),
    "roughness": (0.0, 1.0), "metallic": (0.0, 1.0), "p_reflect": (0.0, 1.0), "p_refract": (0.0, 1.0),
    "ior": (None, None),
}
# The kinds whose BSDF divides by the index of refraction.
_IOR_KINDS = [MATERIAL_TYPES[n].kind for n in ("dielectric", "mixture", "rough_dielectric")]


def _bad(t: torch.Tensor, lo: float | None, hi: float | None, strict_lo: bool = False) -> torch.Tensor:
    """Elementwise: not finite, or outside [lo, hi] (lo excluded with ``strict_lo``)."""
    t = t.detach()
    bad = ~torch.isfinite(t)
    if lo is not None:
        bad = bad | ((t <= lo) if strict_lo else (t < lo))
    if hi is not None:
        bad = bad | (t > hi)
    return bad


def _rules(scene) -> list[tuple[str, torch.Tensor, torch.Tensor]]:
    """(name, values, elementwise badness) for every checked tensor of ``scene``."""
    m = scene.materials
    rules = [(f"materials.{col}", getattr(m, col), _bad(getattr(m, col), lo, hi))
             for col, (lo, hi) in _COLUMN_RANGES.items()]
    uses_ior = torch.isin(m.kind, torch.tensor(_IOR_KINDS, device=m.kind.device))
    rules.append(("materials.ior", m.ior, _bad(m.ior, 0.0, None, strict_lo=True) & uses_ior))
    if scene.textures is not None:
        images = scene.textures.images
        rules += [(f"textures.{i}", im, _bad(im, None, None)) for i, im in enumerate(images)]
        if m.tex_emission is not None and images:
            # The emitted radiance is emission x texel: the brightest texel bounds it.
            peak = torch.stack([im.detach().amax() for im in images]).to(m.emission.dtype)
            uses = m.tex_emission >= 0
            emitted = m.emission.detach().amax(-1) * peak[m.tex_emission.clamp_min(0)]
            rules.append(("emission x emissive texture", emitted, _bad(emitted, None, MAX_RADIANCE) & uses))
    bg = scene.background
    if bg is not None:
        if getattr(bg, "image", None) is not None:
            rules.append(("background.image", bg.image, _bad(bg.image, 0.0, None)))
            emitted = bg.image.detach().amax((0, 1)) * bg.color.detach()
            rules.append(("background.image x scale", emitted, _bad(emitted, None, MAX_RADIANCE)))
        rules.append(("background.color", bg.color, _bad(bg.color, 0.0, MAX_RADIANCE)))
    return rules


def _describe(name: str, values: torch.Tensor, bad: torch.Tensor, scene) -> str:
    where = bad.nonzero()[0].tolist()
    value = float(values.detach()[tuple(where)])
    if name.startswith("materials."):
        mid = where[0]
        mat_names = getattr(scene.materials, "names", None) or []
        label = f" ({mat_names[mid]!r})" if mid < len(mat_names) and mat_names[mid] else ""
        kind = KIND_NAMES.get(int(scene.materials.kind[mid]), "?")
        col = name.split(".", 1)[1]
        lo, hi = _COLUMN_RANGES[col]
        if col == "ior":
            need = "finite and > 0"
        else:
            need = "finite" + (f" and >= {lo:g}" if lo is not None else "") + (f" and <= {hi:g}" if hi is not None else "")
        index = "".join(f"[{i}]" for i in where)
        return (f"{name}{index} = {value!r} (material {mid}{label}, a {kind}): a material's {col} must be "
                f"{need}; was it stepped out of range after the scene was built?")
    if " x " in name:
        if name.startswith("emission"):
            tid = int(scene.materials.tex_emission[where[0]])
            at = f"material {where[0]}, texture {tid}: {scene.textures.paths[tid]}"
        else:
            at = f"channel {'RGB'[where[0]]}" + (f", {scene.background.source}" if scene.background.source else "")
        return too_bright(f"{name} reaches {value:g} ({at})")
    count = int(bad.sum())
    need = "finite" + (" and >= 0" if name.startswith("background") else "")
    need += f" and <= {MAX_RADIANCE:g}" if name == "background.color" else ""
    return (f"{name} has {count} value(s) that are not {need} (the first, at {tuple(where)}, is {value!r}); "
            "was it stepped out of range after the scene was built?")


def check_scene_values(scene) -> None:
    """Raise :class:`SceneError` naming the first material parameter, texture or background
    value that is NaN, infinite or out of its range (see :data:`_COLUMN_RANGES`)."""
    rules = _rules(scene)
    if not rules:
        return
    flags = torch.stack([bad.any() for _, _, bad in rules]).tolist()  # the one host sync
    for (name, values, bad), flagged in zip(rules, flags):
        if flagged:
            raise SceneError(_describe(name, values, bad, scene))


#: The widest scene (largest side of its bounding box) traced in float32. The ray-triangle
#: test multiplies three lengths (t = e2 . (s x e1) / det), which overflows float32 past
#: about 7e12: the geometry would vanish from the image without an error.
MAX_FLOAT32_EXTENT = 1e12


def _widest_objects(scene) -> str:
    """`` (from 'floor' to 'far cube' along x)``: the objects at the two ends of the scene's
    widest axis, so that a refusal of its extent names what to fix."""
    boxes: list[tuple[str, torch.Tensor, torch.Tensor]] = []
    objs = scene.objects
    if objs is not None and len(objs):
        lo, hi = objs.bbox_min.double().cpu(), objs.bbox_max.double().cpu()
        boxes += [(_name(objs, i, "object"), lo[i], hi[i]) for i in range(lo.shape[0])]
    sph = scene.spheres
    if sph is not None and len(sph):
        A, c = sph.to_world[:, :, :3].double().cpu(), sph.to_world[:, :, 3].double().cpu()
        half = 0.5 * A.norm(dim=2)
        boxes += [(_name(sph, i, "sphere"), c[i] - half[i], c[i] + half[i]) for i in range(c.shape[0])]
    inst = scene.instances
    if inst is not None and len(inst):
        lo, hi = inst.bbox_min.double().cpu(), inst.bbox_max.double().cpu()
        boxes += [(_name(inst, i, "instance"), lo[i], hi[i]) for i in range(lo.shape[0])]
    if not boxes:
        return ""
    lo = torch.stack([b[1] for b in boxes])
    hi = torch.stack([b[2] for b in boxes])
    axis = int((hi.amax(0) - lo.amin(0)).nan_to_num(float("inf")).argmax())
    first, last = boxes[int(lo[:, axis].nan_to_num(-float("inf")).argmin())][0], \
        boxes[int(hi[:, axis].nan_to_num(float("inf")).argmax())][0]
    span = f"{first!r}" if first == last else f"from {first!r} to {last!r}"
    return f" ({span} along {'xyz'[axis]})"


def _name(group, i: int, kind: str) -> str:
    names = getattr(group, "names", None) or []
    return names[i] if i < len(names) and names[i] else f"{kind} {i}"


def check_scene_extent(scene, dtype: torch.dtype) -> None:
    """Raise :class:`SceneError` (naming the scene's file) if ``scene`` is too wide to be
    traced in ``dtype`` (see :data:`MAX_FLOAT32_EXTENT`; float64 has no such limit here)."""
    if dtype != torch.float32:
        return
    extent, what = scene.extent(), "the scene"
    inst = scene.instances
    if inst is not None and len(inst):  # instanced meshes are tested in their object space
        v = inst.vertices.detach()  # reduced in its dtype; only the (3,) extremes go to float64
        inner = float((v.amax(dim=(0, 1)).double() - v.amin(dim=(0, 1)).double()).max())
        if inner > extent:
            extent, what = inner, "an instanced mesh, in its object space,"
    if not extent <= MAX_FLOAT32_EXTENT:
        if what == "the scene":
            what = f"the scene{_widest_objects(scene)}"
        raise SceneError(f"{what} is {extent:g} wide (its bounding box's largest side), more than the "
                         f"{MAX_FLOAT32_EXTENT:g} that float32 tracing handles (the ray-triangle test would "
                         "overflow and geometry vanish): scale it down, or render with dtype float64",
                         scene.source)
