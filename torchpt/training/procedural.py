"""Random scenes for training the learned denoiser: rooms and boxes with spheres, cubes
and meshes under random lights, written as YAML scene files and loaded by the ordinary
loader (so they are scenes like any other, cached and rendered the same way).

A scene is a function of its seed alone (:func:`scene_yaml`), so a training set is a
list of seeds: the validation seeds are drawn from another range than the training seeds
and are never trained on.

Each scene picks, from the seed:

* a room (a box of random size, sometimes missing its ceiling or back wall so that a
  constant-colour environment lights it through the gap) at a random overall scale
  (0.05 … 20 units: the denoiser must not care);
* 1–3 lights: emitter boxes or spheres on the ceiling or floating, of random size,
  colour and power;
* 2–5 objects: cubes (rotated), spheres or meshes (a torus of random radii, written as
  OBJ next to the scene), with materials drawn from diffuse, mirror, glass, rough glass,
  and ``pbr`` (random metallic and roughness);
* a camera inside the room looking at a random point, with a random field of view.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import yaml

__all__ = ["scene_yaml", "write_scene", "scene_files", "torus_obj"]


def torus_obj(major: float, minor: float, n: int = 24, m: int = 12) -> str:
    """A torus of radii ``major`` > ``minor`` around the y axis as OBJ text (n × m quads
    as triangles, with vertex normals)."""
    verts, norms, faces = [], [], []
    for i in range(n):
        u = 2 * math.pi * i / n
        for j in range(m):
            v = 2 * math.pi * j / m
            nx, ny, nz = math.cos(v) * math.cos(u), math.sin(v), math.cos(v) * math.sin(u)
            verts.append((major * math.cos(u) + minor * nx, minor * ny, major * math.sin(u) + minor * nz))
            norms.append((nx, ny, nz))
    for i in range(n):
        for j in range(m):
            a, b = i * m + j + 1, ((i + 1) % n) * m + j + 1
            c, d = ((i + 1) % n) * m + (j + 1) % m + 1, i * m + (j + 1) % m + 1
            faces += [(a, d, c), (a, c, b)]
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in verts]
    lines += [f"vn {x:.6f} {y:.6f} {z:.6f}" for x, y, z in norms]
    lines += [f"f {a}//{a} {b}//{b} {c}//{c}" for a, b, c in faces]
    return "\n".join(lines) + "\n"


def _colour(rng: np.random.Generator, lo: float = 0.05, hi: float = 0.95) -> list[float]:
    base = rng.uniform(lo, hi)
    tint = rng.uniform(-0.35, 0.35, 3) * rng.uniform(0, 1)
    return [round(float(np.clip(base + t, 0.02, 0.98)), 4) for t in tint]


def _between(rng: np.random.Generator, a: float, b: float) -> float:
    """Uniform in [a, b] or [b, a] (a large object in a small room is centred less freely)."""
    return float(rng.uniform(min(a, b), max(a, b)))


def _material(rng: np.random.Generator) -> dict[str, Any]:
    kind = rng.choice(["diffuse", "diffuse", "diffuse", "pbr", "pbr", "mirror", "dielectric", "rough_dielectric"])
    if kind == "diffuse":
        return {"type": "diffuse", "color": _colour(rng)}
    if kind == "pbr":
        return {"type": "pbr", "color": _colour(rng), "metallic": round(float(rng.choice([0.0, 0.0, 1.0, rng.uniform()])), 3),
                "roughness": round(float(rng.uniform(0.05, 0.9)), 3)}
    if kind == "mirror":
        return {"type": "mirror", "color": _colour(rng, 0.7, 0.98)}
    if kind == "dielectric":
        return {"type": "dielectric", "ior": round(float(rng.uniform(1.3, 1.7)), 3)}
    return {"type": "rough_dielectric", "ior": 1.5, "roughness": round(float(rng.uniform(0.1, 0.5)), 3)}


def scene_yaml(seed: int, resolution: tuple[int, int] = (96, 96), mesh_file: str = "torus.obj") -> dict[str, Any]:
    """The YAML mapping of procedural scene ``seed`` (see the module doc); its meshes are
    read from ``mesh_file`` (a torus, :func:`torus_obj`), relative to the scene file."""
    rng = np.random.default_rng([seed, 38])
    s = float(rng.choice([0.05, 1.0, 1.0, 20.0]))  # overall scale
    w, h, d = (float(rng.uniform(6, 14)) for _ in range(3))

    def v(*xs: float) -> list[float]:
        return [round(x * s, 5) for x in xs]

    mats: dict[str, Any] = {}
    objs: list[dict[str, Any]] = []
    open_ceiling, open_back = rng.uniform() < 0.25, rng.uniform() < 0.2
    walls = [("floor", (0, 0, 0), (w, 0.02, d)), ("left", (-w / 2, h / 2, 0), (0.02, h, d)),
             ("right", (w / 2, h / 2, 0), (0.02, h, d))]
    if not open_ceiling:
        walls.append(("ceiling", (0, h, 0), (w, 0.02, d)))
    if not open_back:
        walls.append(("back", (0, h / 2, -d / 2), (w, h, 0.02)))
    for name, t, sc in walls:
        mats[name] = {"type": "diffuse", "color": _colour(rng, 0.2, 0.95)} if rng.uniform() < 0.85 else _material(rng)
        objs.append({"name": name, "type": "cube", "material": name, "translate": v(*t), "scale": v(*sc)})

    for k in range(int(rng.integers(1, 4))):
        e = float(rng.uniform(3, 30)) * (1.0 if k == 0 else 0.5)
        tint = np.clip(1 + rng.uniform(-0.3, 0.3, 3), 0.4, 1.3)
        mats[f"light{k}"] = {"type": "emitter", "emission": [round(float(e * c), 4) for c in tint]}
        size = float(rng.uniform(0.5, 3.5))
        if rng.uniform() < 0.6 and not open_ceiling:
            t = (rng.uniform(-w / 3, w / 3), h - 0.1, rng.uniform(-d / 3, d / 3))
            objs.append({"name": f"light{k}", "type": "cube", "material": f"light{k}", "translate": v(*t),
                         "scale": v(size, 0.1, size)})
        else:
            t = (rng.uniform(-w / 3, w / 3), rng.uniform(0.5, 0.9) * h, rng.uniform(-d / 3, d / 3))
            objs.append({"name": f"light{k}", "type": "sphere", "material": f"light{k}", "translate": v(*t),
                         "scale": round(size * 0.5 * s, 5)})

    for k in range(int(rng.integers(2, 6))):
        mats[f"m{k}"] = _material(rng)
        size = float(rng.uniform(0.8, 3.5))
        x, z = _between(rng, -w / 2 + size, w / 2 - size), _between(rng, -d / 2 + size, d / 2 - size / 2)
        kind = rng.choice(["cube", "sphere", "sphere", "mesh"])
        o: dict[str, Any] = {"name": f"object{k}", "type": str(kind), "material": f"m{k}"}
        if kind == "cube":
            sc = [size * float(rng.uniform(0.5, 1.5)) for _ in range(3)]
            o.update(translate=v(x, sc[1] / 2, z), rotate=[0, round(float(rng.uniform(0, 90)), 2), 0], scale=v(*sc))
        elif kind == "sphere":
            o.update(translate=v(x, size / 2 + float(rng.uniform(0, 0.3)) * h, z), scale=round(size * s, 5))
        else:
            o.update(file=mesh_file, translate=v(x, size * 0.3, z),
                     rotate=[round(float(rng.uniform(0, 360)), 2) for _ in range(3)], scale=round(size * 0.5 * s, 5))
        objs.append(o)

    if open_ceiling or open_back or rng.uniform() < 0.3:
        bg = {"color": [round(float(c), 4) for c in np.clip(rng.uniform(0.1, 1.2) * (1 + rng.uniform(-0.2, 0.2, 3)), 0, 2)]}
    else:
        bg = None
    eye = (rng.uniform(-w / 4, w / 4), rng.uniform(0.2, 0.8) * h, d / 2 - 0.3)
    look = (rng.uniform(-w / 4, w / 4), rng.uniform(0.1, 0.6) * h, rng.uniform(-d / 2, 0))
    doc: dict[str, Any] = {
        "name": f"procedural-{seed}",
        "camera": {"eye": v(*eye), "lookat": v(*look), "up": [0, 1, 0], "fov_y": round(float(rng.uniform(50, 95)), 2),
                   "resolution": [int(resolution[0]), int(resolution[1])]},
        "render": {"spp": 16, "depth": int(rng.integers(3, 7))},
        "materials": mats,
        "objects": objs,
    }
    if bg is not None:
        doc["background"] = bg
    return doc


def write_scene(seed: int, folder: str | Path, resolution: tuple[int, int] = (96, 96)) -> Path:
    """Write procedural scene ``seed`` (and its mesh) to ``folder``; returns the YAML path.
    Rewriting the same seed gives the same bytes, so render caches keyed by content hit."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng([seed, 39])
    mesh = f"torus-{seed}.obj"
    (folder / mesh).write_text(torus_obj(1.0, float(rng.uniform(0.2, 0.6)), 16, 8))
    path = folder / f"procedural-{seed}.yaml"
    path.write_text(yaml.safe_dump(scene_yaml(seed, resolution, mesh), sort_keys=False))
    return path


def scene_files(seeds: list[int], folder: str | Path, resolution: tuple[int, int] = (96, 96)) -> list[str]:
    """:func:`write_scene` for every seed; the paths as strings, ready for ``data.scenes``."""
    return [str(write_scene(s, folder, resolution)) for s in seeds]
