"""What the tracer decides once per scene and keeps across batches: the scene plan
(which features exist, so that absent ones launch nothing), the per-stage timer, and the
small helpers :class:`~torchpt.integrator.PathTracer` builds on.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, field

import torch
from torch.profiler import record_function

from torchpt import sampling_cpu, sampling_cuda
from torchpt.config import RenderSettings
from torchpt.fused.diffuse_nee import DiffuseNEE
from torchpt.gradients import differentiable_tensors
from torchpt.materials import BSDFS, EMITTER_KIND, KIND_NAMES
from torchpt.materials.registry import COLUMNS, DIFFUSE
from torchpt.sampling import EAGER, SampleFunctions
from torchpt.rays import rows
from torchpt.scene import Scene
from torchpt.textures import apply_normal_map

class StageTimer:
    """Wall time per stage; synchronises the device around each stage only when enabled."""

    def __init__(self, enabled: bool, device: torch.device) -> None:
        self.enabled = enabled
        self.device = device
        self.seconds: dict[str, float] = {}

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    @contextmanager
    def __call__(self, name: str):
        with record_function(name):
            if not self.enabled:
                yield
                return
            self._sync()
            t0 = time.perf_counter()
            yield
            self._sync()
            key = name.split(":")[0]
            self.seconds[key] = self.seconds.get(key, 0.0) + time.perf_counter() - t0


@dataclass
class ScenePlan:
    """What the scene needs, decided once before any batch."""

    bsdf_kinds: list[int]      # scattering material kinds present, ascending
    has_emitters: bool
    has_background: bool
    route_terminate: int       # route code of paths that end (after every kind)
    use_sort: bool
    kind_of: torch.Tensor      # (M,) material id -> route code (emitters -> terminate)
    albedo: torch.Tensor       # (M, 3) G-buffer albedo per material
    has_emission: bool = False  # emitters, emissive pbr materials or emission textures
    has_textures: bool = False
    has_normal_maps: bool = False
    has_emission_textures: bool = False
    has_color_textures: bool = False       # some material has a base-colour texture
    has_rm_textures: bool = False          # some material has a roughness/metallic texture
    emissive: torch.Tensor | None = None   # (M,) bool: hits on this material can gather emission
    example: dict[int, int] = field(default_factory=dict)  # kind -> a material id of that kind
    info: dict = field(default_factory=dict)


def plan_scene(scene: Scene, settings: RenderSettings) -> ScenePlan:
    mat = scene.materials
    kinds = mat.kinds_present()
    bsdf_kinds = [k for k in kinds if k != EMITTER_KIND]
    terminate = max(KIND_NAMES) + 1
    assert terminate < 255, "route codes and the end of their runs are one byte (PathTracer._shade_and_compact)"
    kind_of = torch.where(mat.kind == EMITTER_KIND, torch.full_like(mat.kind, terminate), mat.kind)
    with torch.no_grad():
        mid = torch.arange(len(mat), device=mat.kind.device)
        albedo = torch.zeros(len(mat), 3, device=mat.kind.device, dtype=mat.base_color.dtype)
        for k in kinds:
            sel = mat.kind == k
            a = mat.emission.clamp(0, 1) if k == EMITTER_KIND else BSDFS[k].albedo(mat, mid)
            albedo = torch.where(sel[:, None], a, albedo)
    feats = scene.features()
    has_tex = feats["textures"] and scene.textures is not None
    em_tex = has_tex and bool((mat.tex_emission >= 0).any())
    has_emission = (EMITTER_KIND in kinds) or bool((mat.emission.detach() > 0).any()) or em_tex
    # A differentiable emission keeps every material's rows, so zero emission still gets a gradient.
    emissive = ((mat.kind == EMITTER_KIND) | (mat.emission.detach() > 0).any(-1)
                | torch.full_like(mat.kind, bool(mat.emission.requires_grad), dtype=torch.bool))
    if mat.tex_emission is not None:
        emissive = emissive | (mat.tex_emission >= 0)
    return ScenePlan(bsdf_kinds=bsdf_kinds, has_emitters=EMITTER_KIND in kinds,
                     has_background=scene.background is not None, route_terminate=terminate,
                     use_sort=settings.sort_materials and len(bsdf_kinds) > 1, kind_of=kind_of,
                     albedo=albedo, has_emission=has_emission, has_textures=has_tex,
                     has_normal_maps=has_tex and feats["normal_maps"], has_emission_textures=em_tex,
                     has_color_textures=has_tex and bool((mat.tex_base_color >= 0).any()),
                     has_rm_textures=has_tex and bool((mat.tex_roughness_metallic >= 0).any()),
                     emissive=emissive,
                     example={k: int((mat.kind == k).nonzero()[0, 0]) for k in bsdf_kinds})


def eager_below_two_rows(compiled, eager, rows: int):
    """``compiled``, but ``eager`` for calls whose positional argument ``rows`` (a tensor)
    has fewer than 2 rows. Dynamic shapes assume a length of at least 2, so one row (the
    last emitter hit of a batch, the one ray of a material type at a deep bounce) would
    compile the function again, seconds in the middle of a render."""

    def call(*args):
        return (eager if args[rows].shape[0] < 2 else compiled)(*args)

    return call


def geometry_requires_grad(scene: Scene) -> bool:
    """Whether a tensor the first hits depend on (corners, normals, uvs, sphere and
    instance transforms) wants a gradient."""
    if not torch.is_grad_enabled():
        return False
    parts = (scene.triangles, scene.spheres, scene.instances)
    pose = scene.camera.pose  # moves the primary rays, whose hits the cache holds
    return (pose is not None and pose.requires_grad) or any(
        isinstance(v, torch.Tensor) and v.requires_grad
        for part in parts if part is not None for v in vars(part).values())


@dataclass
class ShadingView:
    """Per-ray material parameters (n, ...) with textures applied; index it with arange(n).

    Has the columns of :class:`~torchpt.materials.table.MaterialTable` that BSDFs read.
    """

    kind: torch.Tensor
    base_color: torch.Tensor
    specular_color: torch.Tensor
    emission: torch.Tensor
    ior: torch.Tensor
    p_reflect: torch.Tensor
    p_refract: torch.Tensor
    schlick: torch.Tensor
    roughness: torch.Tensor
    metallic: torch.Tensor


def textured_rows(scene: Scene, plan: ScenePlan, mid: torch.Tensor, surf, masked: bool,
                  flat_texel: torch.Tensor | None) -> tuple[ShadingView, torch.Tensor]:
    """The material rows ``mid`` (n,) with the textures at ``surf.uv`` applied, as a
    :class:`ShadingView` (index it with ``arange(n)``), and the shading normal (n, 3)
    with the normal map applied. ``masked`` looks every row up (the fixed-shape loop);
    ``flat_texel`` (3,) is the normal map's neutral texel, needed with normal maps."""
    mat, tex, uv = scene.materials, scene.textures, surf.uv
    # Which texture kinds exist is decided once per scene (the plan); rows without a
    # texture get the lookup's neutral default, so no per-batch presence check (a host
    # sync) is needed here.
    cols = {k: rows(getattr(mat, k), mid) for k in COLUMNS}
    if plan.has_color_textures:
        cols["base_color"] = cols["base_color"] * tex.lookup(rows(mat.tex_base_color, mid), uv, masked=masked)
    if plan.has_rm_textures:
        rm = tex.lookup(rows(mat.tex_roughness_metallic, mid), uv, masked=masked)  # glTF: G roughness, B metallic
        cols["roughness"] = cols["roughness"] * rm[:, 1]
        cols["metallic"] = cols["metallic"] * rm[:, 2]
    n = surf.shading_normal
    if plan.has_normal_maps and surf.tangent is not None:
        tn = rows(mat.tex_normal, mid)
        texel = tex.lookup(tn, uv, default=flat_texel, masked=masked)
        n = torch.where((tn >= 0)[:, None], apply_normal_map(n, surf.geo_normal, surf.tangent, texel), n)
    return ShadingView(kind=rows(mat.kind, mid), **cols), n


def first_hit_aovs(rays, hit, surf, albedo, mid, is_hit, view, p0: int, p1: int, holds_sample0: bool, live=None):
    """Sums over samples of first-hit position, normal, ``albedo`` (n, 3) and z-depth along
    ``view`` (3,), by pixel of the range p0 … p1 - 1 (rows: pixel - p0), of the ``live``
    rows (None: all); and, where the batch holds sample 0, each pixel's material id there
    (None otherwise)."""
    with torch.no_grad():
        n_pix, local = p1 - p0, (rays.pixel - p0 if p0 else rays.pixel)
        if live is not None:
            is_hit = is_hit & live
        w = is_hit[:, None].to(surf.position.dtype)
        depth = hit.t.nan_to_num(posinf=0.0)[:, None] * (rays.direction @ view)[:, None]
        vals = {"position": surf.position * w, "normal": surf.shading_normal * w, "albedo": albedo * w,
                "depth": depth * w}
        sums = {k: torch.zeros(n_pix, v.shape[1], device=v.device, dtype=v.dtype).index_add_(0, local, v)
                for k, v in vals.items()}
        material = None
        if holds_sample0:
            # Sample 0 is one row per pixel; ids are >= 0, so the largest is that row's
            # id, or -1 (a miss, a padding row, or no sample-0 row): no host sync.
            ids = torch.where((rays.sample == 0) & is_hit, mid, -1)
            material = torch.full((n_pix,), -1, device=mid.device, dtype=torch.int64).scatter_reduce(
                0, local, ids, "amax")
        return sums, material


DIFFUSE_KIND = DIFFUSE.kind


def sample_functions(device: torch.device) -> SampleFunctions:
    """The sampler's integer work for a tracer on ``device``: in C on a CPU, in Triton on
    CUDA (compiled or not; the same numbers as the torch reference, which serves
    everywhere else)."""
    if device.type == "cpu" and sampling_cpu.available():
        return sampling_cpu.FUNCTIONS
    if device.type == "cuda" and sampling_cuda.available():
        return sampling_cuda.FUNCTIONS
    return EAGER


def fused_diffuse(scene: Scene, plan: ScenePlan, lights, masked_shadows: bool, fixed_shapes: bool, extent: float,
                  option: bool | None) -> DiffuseNEE | None:
    """The diffuse bounce with light sampling as one kernel (Triton on CUDA, C on the
    CPU), where one takes the scene (``option``: ``TracerOptions.fused``); never where a
    scene tensor is differentiated, as the kernels have no backward."""
    if option is False or DIFFUSE_KIND not in plan.bsdf_kinds or differentiable_tensors(scene):
        return None
    backend = DiffuseNEE.takes(lights, plan, scene.device, scene.materials.base_color.dtype, masked_shadows,
                               interpreter_ok=option is True)
    if backend is None:
        return None
    # The loops that call it with a mask of valid rows: the fixed-shape one, and the
    # compacting one when a single scattering kind shades every row unsorted.
    masked = fixed_shapes or (not plan.use_sort and len(plan.bsdf_kinds) == 1)
    return DiffuseNEE(lights, extent, masked_rows=masked, backend=backend)
