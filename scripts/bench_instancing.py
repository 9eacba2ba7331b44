#!/usr/bin/env python
"""Instanced vs flattened: memory (triangles stored) and ray throughput of one mesh placed K times.

Builds the same scene twice — K copies of a mesh (default 8 x dragon_202k) on a grid,
each rotated and scaled differently — once with instancing (the mesh stored once, one
bottom-level accelerator) and once flattened (``SceneBuilder(instancing=False)``: K
world-space copies in one accelerator), and times closest-hit queries of the same rays
in both: primary rays of a camera framing the grid, and incoherent rays (origins in the
grid's box, uniform directions).

    python scripts/bench_instancing.py --device cpu --threads 1 --backends embree,torch
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from scripts.bench_accel import ASSETS, MESHES, sync, timed  # noqa: E402
from torchpt.geometry.accel_testing import camera_rays, random_rays  # noqa: E402
from torchpt.geometry.intersect import make_intersector  # noqa: E402
from torchpt.geometry.transforms import trs  # noqa: E402
from torchpt.io.atomic import write_text_atomic  # noqa: E402
from torchpt.scene_builder import SceneBuilder  # noqa: E402


def grid_scene(vertices, faces, copies: int, instancing: bool, device, dtype=torch.float32):
    b = SceneBuilder("grid", instancing=instancing)
    mat = b.add_material("diffuse", color=0.5)
    size = float((vertices.amax(0) - vertices.amin(0)).max())
    cols = math.ceil(math.sqrt(copies))
    for k in range(copies):
        m = trs((1.1 * size * (k % cols), 0, 1.1 * size * (k // cols)), (0, 37 * k, 0), (1, 1 + 0.05 * k, 1))
        b.add_mesh(vertices, faces, m, mat, name=f"copy{k}", instance_key="mesh")
    return b.build().to(device, dtype)


def geometry_bytes(scene) -> int:
    """Bytes of the scene's triangle tensors (world triangles and instanced meshes)."""
    total = 0
    for part in (scene.triangles, scene.instances):
        if part is not None:
            total += sum(t.numel() * t.element_size() for t in (part.vertices, part.normals, part.uvs, part.tangents)
                         if t is not None)
    return total


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mesh", default="dragon_202k", choices=sorted(MESHES))
    ap.add_argument("--copies", type=int, default=8)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--backends", default="embree,torch")
    ap.add_argument("--res", type=int, default=128, help="primary rays: RES x RES; as many incoherent")
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (CPU)")
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    a = ap.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    import trimesh
    path = ASSETS / MESHES[a.mesh]
    m = trimesh.load(str(path), force="mesh", process=False)
    v = torch.as_tensor(m.vertices, dtype=torch.float64)
    f = torch.as_tensor(m.faces, dtype=torch.int64)
    dev = torch.device(a.device)
    rows = []
    scenes = {mode: grid_scene(v, f, a.copies, mode == "instanced", dev) for mode in ("instanced", "flattened")}
    lo, hi = (x.float().to(dev) for x in scenes["flattened"].bounds())
    ray_sets = {"primary": camera_rays(lo, hi, a.res, view=(0.3, 0.8, 1.0)),
                "incoherent": random_rays(lo, hi, a.res * a.res, seed=0)}
    for backend in a.backends.split(","):
        for mode, scene in scenes.items():
            t0 = time.perf_counter()
            accel = make_intersector(scene, backend)
            accel.closest_hit(*ray_sets["primary"])  # Embree commits lazily: the first query builds
            sync(dev)
            build = time.perf_counter() - t0
            stored = (0 if scene.triangles is None else len(scene.triangles)) + \
                (0 if scene.instances is None else len(scene.instances.face_material))
            for name, (o, d) in ray_sets.items():
                s = timed(lambda: accel.closest_hit(o, d), dev, a.reps)
                hits = int((accel.closest_hit(o, d).prim >= 0).sum())
                row = {"backend": backend, "mode": mode, "rays": name, "n_rays": o.shape[0], "hits": hits,
                       "triangles_placed": a.copies * len(f), "triangles_stored": stored,
                       "geometry_MB": geometry_bytes(scene) / 2**20, "build_s": build, "Mrays_s": o.shape[0] / s / 1e6}
                rows.append(row)
                print(f"| {a.mesh} x{a.copies} | {backend} | {mode} | {name} | {o.shape[0]} | {stored} | "
                      f"{row['geometry_MB']:.1f} | {build:.2f} | {row['Mrays_s']:.3f} | {hits} |", flush=True)
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(a.out, json.dumps({"device": a.device, "threads": torch.get_num_threads(), "rows": rows},
                                            indent=1))


if __name__ == "__main__":
    main()
