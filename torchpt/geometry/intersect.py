"""Which intersector a render gets: :func:`make_intersector` picks and builds one.

Backends (docs/accel.md): :class:`~torchpt.geometry.brute.BruteForce` (the reference),
:class:`~torchpt.geometry.bvh.BVHIntersector` (the torch BVH, any device),
:class:`~torchpt.geometry.bvh_triton.TritonBVHIntersector` (CUDA) and
:class:`~torchpt.geometry.embree.EmbreeIntersector` (CPU); a scene with instances gets
an :class:`~torchpt.geometry.instancing.InstancedIntersector` over them. All keep the
:class:`~torchpt.geometry.queries.Intersector` contract. This module is the top of
the geometry package: it imports the backends, none of them imports it.
"""

from __future__ import annotations

import torch

from torchpt.compiling import compiles_ray_query
from torchpt.errors import ConfigError
from torchpt import triton_warmup
from torchpt.geometry import bvh_triton, embree
from torchpt.geometry.brute import BruteForce
from torchpt.geometry.bvh import BVHIntersector
from torchpt.geometry.bvh_triton import TritonBVHIntersector
from torchpt.geometry.embree import EmbreeIntersector
from torchpt.geometry.instancing import InstancedIntersector, bottom_level_scene
from torchpt.geometry.queries import Intersector
from torchpt.options import ACCELERATORS, TracerOptions
from torchpt.scene import Scene

# Below this many triangles a BVH buys nothing over testing everything.
BRUTE_FORCE_BELOW = 64


def resolve_accel(accel: str, num_triangles: int, device: torch.device | str,
                  dtype: torch.dtype = torch.float32) -> str:
    """The concrete backend ``accel`` means for a scene of ``num_triangles`` on ``device``.

    ``auto``: brute force under :data:`BRUTE_FORCE_BELOW` triangles; else Triton on CUDA
    when ``triton`` imports; else Embree on CPU where it runs (:func:`embree.available`);
    else the torch BVH.
    Embree and the Triton kernel trace in float32, so float64 scenes use the torch BVH
    (their float32 hits would undo float64's tiny spawn offsets: self-intersections).
    ``triton`` elsewhere than on CUDA runs only in Triton's interpreter (how the tests
    check the kernels on a CPU).
    """
    if accel == "bruteforce":
        accel = "brute"
    if accel not in ACCELERATORS:
        raise ConfigError(f"unknown accelerator {accel!r}; known: {', '.join(ACCELERATORS)}")
    if accel in ("embree", "triton") and dtype != torch.float32:
        raise ConfigError(f"accel {accel!r} traces in float32; use accel 'torch' or 'brute' for {dtype}")
    dev = torch.device(device)
    if accel == "triton":
        if dev.type != "cuda" and not triton_warmup.interpreted():
            raise ConfigError(f"accel 'triton' runs on CUDA only, and this render is on {dev.type}; "
                              "use accel 'auto', 'torch' or 'embree' there")
        if not bvh_triton.available():
            raise ConfigError("accel 'triton' needs the triton package, which does not import here")
    if accel == "embree" and not embree.available():
        raise ConfigError(f"accel 'embree' does not run here: {embree.unavailable_reason()}; "
                          "use accel 'auto' or 'torch'")
    if accel != "auto":
        return accel
    if num_triangles < BRUTE_FORCE_BELOW:
        return "brute"
    if dtype != torch.float32:
        return "torch"
    if dev.type == "cuda":
        return "triton" if bvh_triton.available() else "torch"
    if dev.type == "cpu" and embree.available():
        return "embree"
    return "torch"


def make_intersector(scene: Scene, accel: str = "auto", watertight: bool = False, compiled: bool = False,
                     options: TracerOptions = TracerOptions()) -> Intersector:
    """The accelerator named by ``accel``: ``auto`` | ``brute`` | ``torch`` | ``embree`` | ``triton``.

    See :func:`resolve_accel` for what ``auto`` picks. ``watertight`` selects the
    Woop–Benthin–Wald triangle test (brute, torch and triton; Embree keeps its own test).
    ``compiled`` compiles each ray query where that pays (:func:`compiles_ray_query`);
    ``options`` tunes the traversals. A scene with instances gets an
    :class:`~torchpt.geometry.instancing.InstancedIntersector`: this choice for its
    world-space part and for each of its bottom-level meshes.
    """
    flat = flat_intersector(scene, accel, watertight, compiled, options)
    inst = scene.instances
    if inst is None or len(inst) == 0:
        return flat
    meshes = [flat_intersector(bottom_level_scene(scene, inst.vertices[s:s + c]), accel, watertight,
                               options=options)
              for s, c in zip(inst.start.tolist(), inst.count.tolist())]
    return InstancedIntersector(flat, meshes, inst, scene.num_flat_prims)


def flat_intersector(scene: Scene, accel: str = "auto", watertight: bool = False, compiled: bool = False,
                     options: TracerOptions = TracerOptions()) -> Intersector:
    """:func:`make_intersector` for the world-space triangles and spheres of ``scene`` alone."""
    n_tri = 0 if scene.triangles is None else len(scene.triangles)
    kind = resolve_accel(accel, n_tri, scene.device, scene.materials.base_color.dtype)
    dev, dynamic = scene.device, options.compile_dynamic
    if kind == "brute" or n_tri == 0:
        acc = BruteForce.from_scene(scene, watertight=watertight, compiled=compiled and compiles_ray_query("dense", dev),
                         dynamic=dynamic)
    elif kind == "torch":
        acc = BVHIntersector.from_scene(scene, watertight, options, compiled and compiles_ray_query("slab", dev))
    elif kind == "embree":
        acc = EmbreeIntersector.from_scene(scene)
    else:
        acc = TritonBVHIntersector.from_scene(scene, watertight, options)
    if compiled and acc.spheres is not None and compiles_ray_query("spheres", dev):
        acc.spheres.compile(dynamic)
    return acc
