"""Convert a torchpt :class:`~torchpt.scene.Scene` into a Mitsuba 3 scene dict.

The conversion has two steps so that most of it can be tested without Mitsuba:

* :func:`describe` turns the scene into plain Python / numpy (camera, one mesh per
  (object, material) pair, analytic spheres or tessellated ellipsoids, and one BSDF
  description per material). It never imports Mitsuba.
* :func:`to_mitsuba_dict` turns that description into a dict for ``mi.load_dict``
  (``mitsuba`` is the optional extra ``torchpt[compare]``).

Mapping, checked against Mitsuba 3.9 (``scalar_rgb``):

===============  ==================================================================
torchpt          Mitsuba
===============  ==================================================================
DEPTH            ``path.max_depth`` -- the same count: 1 shows only directly visible
                 emitters, 2 adds single-bounce direct lighting (Mitsuba docs of
                 ``path``; checked by ``tests/bench/test_mitsuba_export.py``).
no roulette      ``rr_depth = max_depth + 1`` (Mitsuba's default 5 would add
                 unbiased but extra noise).
camera           ``perspective``, ``fov_axis='y'``, ``fov = fov_y`` and
                 ``to_world = look_at(eye, lookat, up)``. Mitsuba's camera +x is
                 ``cross(up, view)`` and maps to image column 0, i.e. the left as
                 seen from the camera -- torchpt's column 0 sees ``-right =
                 cross(up, view)`` too, so no flip is needed. Thin lens ->
                 ``thinlens`` (aperture radius, focus distance along the view).
pixel filter     ``hdrfilm`` with ``rfilter: box`` (radius 0.5 = the pixel), as
                 torchpt's uniform jitter.
diffuse          ``twosided(diffuse)`` -- torchpt's Lambertian is two-sided.
mirror           ``twosided(conductor, material='none', specular_reflectance=tint)``.
dielectric       ``dielectric`` with ``int_ior=ior``, ``ext_ior=1`` (Mitsuba's default
                 ext_ior is air, 1.000277), both tints = colour. Both scale refracted
                 radiance by 1/eta^2. torchpt's optional Schlick Fresnel has no
                 Mitsuba equivalent (exact Fresnel is used; reported in ``notes``).
mixture (.txt)   nested ``blendbsdf``: diffuse vs (mirror vs dielectric) with
                 weights p_reflect + p_refract and p_refract / (p_reflect + p_refract).
emitter          black BSDF + ``area`` emitter. Mitsuba area lights emit only on the
                 side of the face normal; torchpt emitters emit on both sides. For
                 closed emitters (the Cornell cube light, whose faces wind outwards)
                 only the outside is ever seen, so the images agree; open emitters
                 would differ (reported in ``notes``).
sphere           Mitsuba's ``sphere`` only accepts similarity transforms (no
                 non-uniform scale or shear), so uniform ones become ``sphere``
                 (center, radius) and the rest are tessellated into a mesh with exact
                 ellipsoid vertex normals.
triangles        one ``mi.Mesh`` per (object, material), built from the packed
                 world-space corners (and per-corner normals when the scene has them).
background       not converted (black); reported in ``notes``.
===============  ==================================================================
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from torchpt.materials.registry import DIELECTRIC, DIFFUSE, EMITTER, MIRROR, MIXTURE
from torchpt.scene import Scene

__all__ = ["describe", "to_mitsuba_dict", "load_mitsuba_scene", "render_mitsuba", "tessellate_ellipsoid",
           "similarity_scale"]


def similarity_scale(a: np.ndarray, rtol: float = 1e-5) -> float | None:
    """The scale ``s`` if the 3x3 ``a`` is s times a rotation/reflection, else None."""
    ata = a.T @ a
    s2 = float(np.trace(ata)) / 3.0
    if s2 <= 0 or not np.allclose(ata, s2 * np.eye(3), rtol=0, atol=rtol * s2):
        return None
    return math.sqrt(s2)


def tessellate_ellipsoid(to_world: np.ndarray, n_theta: int = 64, n_phi: int = 128) -> dict[str, np.ndarray]:
    """A UV sphere of radius 0.5 mapped by the (3, 4) affine ``to_world``.

    Returns ``vertices`` (V, 3), ``faces`` (F, 3) uint32 and exact ellipsoid
    ``normals`` (V, 3) (inverse-transpose of the linear part).
    """
    a, b = to_world[:, :3], to_world[:, 3]
    theta = np.linspace(0.0, math.pi, n_theta + 1)
    phi = np.linspace(0.0, 2.0 * math.pi, n_phi, endpoint=False)
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    unit = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3)
    verts = (0.5 * unit) @ a.T + b
    normals = unit @ np.linalg.inv(a)  # (A^-T n)^T = n^T A^-1
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    faces = []
    for i in range(n_theta):
        for j in range(n_phi):
            v00, v01 = i * n_phi + j, i * n_phi + (j + 1) % n_phi
            v10, v11 = v00 + n_phi, v01 + n_phi
            if i > 0:
                faces.append((v00, v10, v01))
            if i < n_theta - 1:
                faces.append((v01, v10, v11))
    faces = np.asarray(faces, dtype=np.uint32)
    if np.linalg.det(a) < 0:
        faces = faces[:, ::-1].copy()
    # Orient outwards: the (pre-map) winding above is inward-facing for theta from +z.
    tri = verts[faces]
    gn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    if float(np.sum(gn * (tri.mean(1) - b))) < 0:
        faces = faces[:, ::-1].copy()
    return {"vertices": verts, "faces": faces, "normals": normals}


def _material(mt: Any, i: int) -> dict[str, Any]:
    kind = int(mt.kind[i])
    col = lambda name: [float(x) for x in getattr(mt, name)[i].tolist()]  # noqa: E731
    name = mt.names[i] if i < len(mt.names) else f"material{i}"
    d: dict[str, Any] = {"name": name, "kind": kind, "notes": []}
    if kind == EMITTER.kind:
        d.update(type="emitter", emission=col("emission"))
        d["notes"].append("Mitsuba area emitters are one-sided (face-normal side); torchpt's emit on both sides")
    elif kind == DIFFUSE.kind:
        d.update(type="diffuse", color=col("base_color"))
    elif kind == MIRROR.kind:
        d.update(type="mirror", color=col("specular_color"))
    elif kind in (DIELECTRIC.kind, MIXTURE.kind):
        d.update(type="dielectric" if kind == DIELECTRIC.kind else "mixture", ior=float(mt.ior[i]),
                 specular_color=col("specular_color"))
        if float(mt.schlick[i]) > 0:
            d["notes"].append("Schlick Fresnel has no Mitsuba equivalent: exact Fresnel used")
        if kind == MIXTURE.kind:
            d.update(color=col("base_color"), p_reflect=float(mt.p_reflect[i]), p_refract=float(mt.p_refract[i]))
    else:
        d.update(type="unsupported")
        d["notes"].append(f"material kind {kind} has no Mitsuba mapping: rendered black")
    if kind != EMITTER.kind and float(mt.emission[i].abs().sum()) > 0:
        d["notes"].append("emission on a non-emitter material is ignored")
    return d


def describe(scene: Scene, max_depth: int | None = None) -> dict[str, Any]:
    """A plain (numpy) description of ``scene`` for Mitsuba; no Mitsuba import."""
    scene = scene.flattened()  # instances as world triangles
    cam = scene.camera
    materials = [_material(scene.materials, i) for i in range(len(scene.materials))]
    shapes: list[dict[str, Any]] = []
    notes: list[str] = []
    tris, objs = scene.triangles, scene.objects
    if tris is not None and len(tris):
        verts = tris.vertices.detach().double().cpu().numpy()
        normals = None if tris.normals is None else tris.normals.detach().double().cpu().numpy()
        mats = tris.material.cpu().numpy()
        obj = tris.object.cpu().numpy()
        names = objs.names if objs is not None else []
        for k in np.unique(obj):
            for m in np.unique(mats[obj == k]):
                sel = np.nonzero((obj == k) & (mats == m))[0]
                v = verts[sel].reshape(-1, 3)
                shapes.append({"kind": "mesh", "name": f"{names[k] if k < len(names) else f'object{k}'}:{m}",
                               "vertices": v, "faces": np.arange(v.shape[0], dtype=np.uint32).reshape(-1, 3),
                               "normals": None if normals is None else normals[sel].reshape(-1, 3),
                               "material": int(m)})
    if scene.spheres is not None:
        tw = scene.spheres.to_world.detach().double().cpu().numpy()
        for j, m in enumerate(scene.spheres.material.tolist()):
            s = similarity_scale(tw[j, :, :3])
            if s is not None:
                shapes.append({"kind": "sphere", "name": f"sphere{j}", "center": tw[j, :, 3].tolist(),
                               "radius": 0.5 * s, "material": int(m)})
            else:
                t = tessellate_ellipsoid(tw[j])
                shapes.append({"kind": "mesh", "name": f"ellipsoid{j}", **t, "material": int(m)})
                notes.append(f"sphere {j} has a non-uniform scale: tessellated ({len(t['faces'])} triangles)")
    if scene.background is not None:
        notes.append("the scene background is not converted (Mitsuba renders black)")
    used = {s["material"] for s in shapes}
    for i in sorted(used):
        for n in materials[i]["notes"]:
            notes.append(f"{materials[i]['name']}: {n}")
    depth = int(max_depth if max_depth is not None else scene.max_depth)
    return {"camera": {"eye": list(cam.eye), "lookat": list(cam.lookat), "up": list(cam.up),
                       "fov_y": float(cam.fov_y), "width": cam.width, "height": cam.height,
                       "aperture": float(cam.aperture), "focus": float(cam.focus)},
            "max_depth": depth, "materials": materials, "shapes": shapes, "notes": notes}


def _rgb(v: list[float]) -> dict[str, Any]:
    return {"type": "rgb", "value": [float(x) for x in v]}


def bsdf_dict(m: dict[str, Any]) -> dict[str, Any]:
    t = m["type"]
    if t == "diffuse":
        return {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": _rgb(m["color"])}}
    if t == "mirror":
        return {"type": "twosided", "bsdf": {"type": "conductor", "material": "none",
                                             "specular_reflectance": _rgb(m["color"])}}
    if t in ("dielectric", "mixture"):
        glass = {"type": "dielectric", "int_ior": float(m["ior"]), "ext_ior": 1.0,
                 "specular_reflectance": _rgb(m["specular_color"]),
                 "specular_transmittance": _rgb(m["specular_color"])}
        if t == "dielectric":
            return glass
        mirror = {"type": "conductor", "material": "none", "specular_reflectance": _rgb(m["specular_color"])}
        diffuse = {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": _rgb(m["color"])}}
        p_m, p_g = m["p_reflect"], m["p_refract"]
        p_s = p_m + p_g
        if p_s <= 0:
            return diffuse
        spec = glass if p_m <= 0 else mirror if p_g <= 0 else {
            "type": "blendbsdf", "weight": p_g / p_s, "bsdf_0": mirror, "bsdf_1": glass}
        if p_s >= 1:
            return spec
        return {"type": "blendbsdf", "weight": p_s, "bsdf_0": diffuse, "bsdf_1": spec}
    return {"type": "diffuse", "reflectance": _rgb([0.0, 0.0, 0.0])}  # emitter / unsupported: black


def to_mitsuba_dict(scene: Scene | dict[str, Any], spp: int = 64, max_depth: int | None = None,
                    seed: int = 0) -> dict[str, Any]:
    """A dict for ``mi.load_dict``; ``scene`` is a Scene or a :func:`describe` result.

    Needs ``mitsuba`` with a variant set (``mi.set_variant('scalar_rgb')``); meshes
    are instantiated ``mi.Mesh`` objects.
    """
    import mitsuba as mi

    desc = scene if isinstance(scene, dict) else describe(scene, max_depth)
    cam = desc["camera"]
    sensor: dict[str, Any] = {
        "type": "perspective", "fov_axis": "y", "fov": cam["fov_y"],
        "to_world": mi.ScalarTransform4f().look_at(origin=cam["eye"], target=cam["lookat"], up=cam["up"]),
        "film": {"type": "hdrfilm", "width": cam["width"], "height": cam["height"], "rfilter": {"type": "box"},
                 "pixel_format": "rgb", "component_format": "float32"},
        "sampler": {"type": "independent", "sample_count": int(spp), "seed": int(seed)},
    }
    if cam["aperture"] > 0:
        sensor.update(type="thinlens", aperture_radius=cam["aperture"], focus_distance=cam["focus"])
    depth = int(desc["max_depth"])
    out: dict[str, Any] = {"type": "scene",
                           "integrator": {"type": "path", "max_depth": depth, "rr_depth": depth + 1,
                                          "hide_emitters": False},
                           "sensor": sensor}
    for i, sh in enumerate(desc["shapes"]):
        m = desc["materials"][sh["material"]]
        bsdf = bsdf_dict(m)
        emitter = ({"type": "area", "radiance": _rgb(m["emission"])} if m["type"] == "emitter" else None)
        key = f"shape{i:04d}"
        if sh["kind"] == "sphere":
            d = {"type": "sphere", "center": sh["center"], "radius": sh["radius"], "bsdf": bsdf}
            if emitter:
                d["emitter"] = emitter
            out[key] = d
            continue
        props = mi.Properties()
        props["bsdf"] = mi.load_dict(bsdf)
        if emitter:
            props["emitter"] = mi.load_dict(emitter)
        v = np.ascontiguousarray(sh["vertices"], dtype=np.float32)
        f = np.ascontiguousarray(sh["faces"], dtype=np.uint32)
        has_n = sh.get("normals") is not None
        mesh = mi.Mesh(sh["name"], v.shape[0], f.shape[0], props=props, has_vertex_normals=has_n)
        params = mi.traverse(mesh)
        params["vertex_positions"] = v.ravel()
        params["faces"] = f.ravel()
        if has_n:
            params["vertex_normals"] = np.ascontiguousarray(sh["normals"], dtype=np.float32).ravel()
        params.update()
        out[key] = mesh
    return out


def load_mitsuba_scene(scene: Scene, spp: int = 64, max_depth: int | None = None, variant: str = "scalar_rgb"):
    """``mi.load_dict(to_mitsuba_dict(...))`` after selecting ``variant``."""
    import mitsuba as mi

    if mi.variant() != variant:
        mi.set_variant(variant)
    return mi.load_dict(to_mitsuba_dict(scene, spp=spp, max_depth=max_depth))


def render_mitsuba(mi_scene, spp: int, seed: int = 0) -> np.ndarray:
    """Render and return the linear RGB image (H, W, 3) as float64 numpy."""
    import mitsuba as mi

    img = mi.render(mi_scene, spp=int(spp), seed=int(seed))
    return np.array(img, dtype=np.float64)[..., :3]
