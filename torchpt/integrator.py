"""The wavefront path integrator.

One batch of paths goes through named stages until every path is dead or DEPTH
segments have been traced:

    generate -> [intersect -> route -> shade:<type> -> compact] x DEPTH -> accumulate

The integrator inspects the scene once (:class:`ScenePlan`) and afterwards launches
nothing for absent features: no sphere or triangle test without such primitives,
no sort with one material type, no lens sampling for a pinhole camera.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, field

import torch
from torch.profiler import record_function

from torchpt.camera import camera_frame, generate_rays
from torchpt.config import RenderSettings
from torchpt.geometry.intersect import Intersector, make_intersector
from torchpt.geometry.surface import SurfaceEvaluator
from torchpt.materials import BSDFS, EMITTER_KIND, KIND_NAMES
from torchpt.rays import RayBatch, offset_origin
from torchpt.sampling import SampleStream, orthonormal_basis
from torchpt.scene import Scene

STAGES = ("generate", "intersect", "route", "shade", "compact", "accumulate")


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
    view: torch.Tensor         # (3,) camera view direction, for z-depth
    info: dict = field(default_factory=dict)


def plan_scene(scene: Scene, settings: RenderSettings) -> ScenePlan:
    mat = scene.materials
    kinds = mat.kinds_present()
    bsdf_kinds = [k for k in kinds if k != EMITTER_KIND]
    terminate = max(KIND_NAMES) + 1
    kind_of = torch.where(mat.kind == EMITTER_KIND, torch.full_like(mat.kind, terminate), mat.kind)
    with torch.no_grad():
        mid = torch.arange(len(mat), device=mat.kind.device)
        albedo = torch.zeros(len(mat), 3, device=mat.kind.device, dtype=mat.base_color.dtype)
        for k in kinds:
            sel = mat.kind == k
            a = mat.emission.clamp(0, 1) if k == EMITTER_KIND else BSDFS[k].albedo(mat, mid)
            albedo = torch.where(sel[:, None], a, albedo)
    view, _, _ = camera_frame(scene.camera, mat.kind.device, mat.base_color.dtype)
    return ScenePlan(bsdf_kinds=bsdf_kinds, has_emitters=EMITTER_KIND in kinds,
                     has_background=scene.background is not None, route_terminate=terminate,
                     use_sort=settings.sort_materials and len(bsdf_kinds) > 1, kind_of=kind_of,
                     albedo=albedo, view=view)


AOV_CHANNELS = {"position": 3, "normal": 3, "albedo": 3, "depth": 1}


@dataclass
class BatchResult:
    """Per-path radiance and per-pixel first-hit sums for one batch.

    radiance (P, 3) per path; pixel (P,) its pixel; aov_sums[name] (H*W, C) summed
    over the batch's samples; material (H*W,) material id of sample 0's first hit
    (-1 on a miss), present only if the batch holds sample 0.
    """

    radiance: torch.Tensor
    pixel: torch.Tensor
    aov_sums: dict[str, torch.Tensor]
    material: torch.Tensor | None


class PathTracer:
    """Traces batches of paths through a scene. Build once per scene and settings."""

    def __init__(self, scene: Scene, settings: RenderSettings, intersector: Intersector | None = None,
                 profile_stages: bool = False) -> None:
        self.scene = scene
        self.settings = settings.validate()
        self.max_depth = int(settings.max_depth or scene.max_depth)
        self.accel = intersector or make_intersector(scene, settings.accel)
        self.surfaces = SurfaceEvaluator(scene)
        self.plan = plan_scene(scene, settings)
        self.timer = StageTimer(profile_stages, scene.device)

    # ------------------------------------------------------------------------------------------
    def trace(self, pixel: torch.Tensor, sample: torch.Tensor, holds_sample0: bool = False) -> BatchResult:
        """Trace one path per (pixel, sample) pair: both (P,) int64 on the scene's device.

        ``holds_sample0``: the batch contains sample 0, whose first hit gives the
        material-id AOV.
        """
        self._holds_sample0 = holds_sample0
        scene, plan, st, stage = self.scene, self.plan, self.settings, self.timer
        mat = scene.materials
        cam = scene.camera
        P = pixel.shape[0]
        HW = cam.width * cam.height
        dtype = mat.base_color.dtype
        device = pixel.device

        # ---- generate --------------------------------------------------------------------------
        with stage("generate"):
            rng = SampleStream(st.seed, sample, pixel)
            origin, direction = generate_rays(cam, pixel, rng, antialias=st.antialias, dtype=dtype)
            rays = RayBatch(origin=origin, direction=direction,
                            throughput=torch.ones(P, 3, device=device, dtype=dtype),
                            path=torch.arange(P, device=device), pixel=pixel, sample=sample)
            radiance = torch.zeros(P, 3, device=device, dtype=dtype)
            aov_sums: dict[str, torch.Tensor] = {}
            first_material = None

        for bounce in range(self.max_depth):
            if len(rays) == 0:
                break
            # ---- intersect ---------------------------------------------------------------------
            with stage("intersect"):
                hit = self.accel.closest_hit(rays.origin, rays.direction)
            # ---- route: misses and emitters end here, surfaces go on to their BSDF -------------
            with stage("route"):
                is_hit = hit.prim >= 0
                surf = self.surfaces(rays.origin, rays.direction, hit)
                mid = torch.where(is_hit, surf.material, torch.zeros_like(surf.material))
                if plan.has_emitters:
                    emitted = mat.emission[mid] * is_hit[:, None].to(dtype)
                    radiance = radiance.index_add(0, rays.path, rays.throughput * emitted)
                if bounce == 0:
                    aov_sums, first_material = self._first_hit_aovs(rays, hit, surf, mid, is_hit, HW)
                if bounce == self.max_depth - 1:
                    break
                route = torch.where(is_hit, plan.kind_of[mid], torch.full_like(mid, plan.route_terminate))
            rays = self._shade_and_compact(rays, surf, mid, route, rng, bounce)
            rng = SampleStream(st.seed, rays.sample, rays.pixel)

        return BatchResult(radiance=radiance, pixel=pixel, aov_sums=aov_sums, material=first_material)

    # ------------------------------------------------------------------------------------------
    def _first_hit_aovs(self, rays, hit, surf, mid, is_hit, HW):
        """Sums over samples of first-hit position, normal, albedo and z-depth, by pixel."""
        with torch.no_grad():
            w = is_hit[:, None].to(surf.position.dtype)
            depth = hit.t.nan_to_num(posinf=0.0)[:, None] * (rays.direction @ self.plan.view)[:, None]
            vals = {"position": surf.position * w, "normal": surf.shading_normal * w,
                    "albedo": self.plan.albedo[mid] * w, "depth": depth * w}
            sums = {k: torch.zeros(HW, v.shape[1], device=v.device, dtype=v.dtype).index_add_(0, rays.pixel, v)
                    for k, v in vals.items()}
            material = None
            if self._holds_sample0:
                first = rays.sample == 0
                material = torch.full((HW,), -1, device=mid.device, dtype=torch.int64)
                material[rays.pixel[first]] = torch.where(is_hit[first], mid[first], -1)
            return sums, material

    def _shade_and_compact(self, rays: RayBatch, surf, mid, route, rng: SampleStream, bounce: int) -> RayBatch:
        plan, st, stage = self.plan, self.settings, self.timer
        terminate = plan.route_terminate
        with stage("shade"):
            if plan.use_sort:
                # One sort puts each material type in a contiguous run and the dead last.
                order = torch.argsort(route)
                counts = torch.bincount(route, minlength=terminate + 1).tolist()
                rays, surf, mid, route = rays.select(order), surf.select(order), mid[order], route[order]
                rng = rng.select(order)
                u = rng.uniform(bounce + 1, 4, rays.origin.dtype)
                starts = [0]
                for c in counts:
                    starts.append(starts[-1] + c)
                outs = []
                for k in plan.bsdf_kinds:
                    sl = slice(starts[k], starts[k + 1])
                    if counts[k]:
                        with record_function(f"shade:{KIND_NAMES[k]}"):
                            outs.append(self._scatter(k, rays.direction[sl], surf.select(sl), mid[sl], u[sl]))
                n_live = starts[terminate]
                direction = torch.cat([o[0] for o in outs]) if outs else rays.direction[:0]
                origin = torch.cat([o[1] for o in outs]) if outs else rays.origin[:0]
                weight = torch.cat([o[2] for o in outs]) if outs else rays.throughput[:0]
                if not st.compact:  # keep the dead rows, weightless, to measure what compaction saves
                    n_dead = len(rays) - n_live
                    direction = torch.cat([direction, rays.direction[n_live:]])
                    origin = torch.cat([origin, rays.origin[n_live:]])
                    weight = torch.cat([weight, weight.new_zeros(n_dead, 3)])
                    n_live = len(rays)
                rays = RayBatch(origin=origin, direction=direction, throughput=rays.throughput[:n_live] * weight,
                                path=rays.path[:n_live], pixel=rays.pixel[:n_live], sample=rays.sample[:n_live])
                u_rr = u[:n_live, 3]
                alive = None
            else:
                u = rng.uniform(bounce + 1, 4, rays.origin.dtype)
                if len(plan.bsdf_kinds) == 1:
                    # One scattering type: shade every row, no grouping at all.
                    k = plan.bsdf_kinds[0]
                    with record_function(f"shade:{KIND_NAMES[k]}"):
                        direction, origin, weight = self._scatter(k, rays.direction, surf, mid, u)
                else:
                    direction, origin = rays.direction, rays.origin
                    weight = torch.zeros_like(rays.throughput)
                    for k in plan.bsdf_kinds:
                        idx = (route == k).nonzero().squeeze(1)
                        with record_function(f"shade:{KIND_NAMES[k]}"):
                            d_k, o_k, w_k = self._scatter(k, rays.direction[idx], surf.select(idx), mid[idx], u[idx])
                        direction = direction.index_copy(0, idx, d_k)
                        origin = origin.index_copy(0, idx, o_k)
                        weight = weight.index_copy(0, idx, w_k)
                alive = route != terminate
                weight = weight * alive[:, None].to(weight.dtype)
                rays = RayBatch(origin=origin, direction=direction, throughput=rays.throughput * weight,
                                path=rays.path, pixel=rays.pixel, sample=rays.sample)
                u_rr = u[:, 3]
        with stage("compact"):
            if st.russian_roulette and bounce + 1 >= st.rr_depth:
                q = rays.throughput.detach().amax(-1).clamp(max=1.0)
                survive = u_rr < q
                q_safe = torch.where(survive, q, torch.ones_like(q))
                rays = RayBatch(origin=rays.origin, direction=rays.direction,
                                throughput=rays.throughput * (survive.to(q.dtype) / q_safe)[:, None],
                                path=rays.path, pixel=rays.pixel, sample=rays.sample)
                alive = survive if alive is None else (alive & survive)
            if st.compact and alive is not None:
                rays = rays.select(alive.nonzero().squeeze(1))
        return rays

    def _scatter(self, kind: int, direction, surf, mid, u):
        """Sample the BSDF of ``kind``; returns new (direction, origin, weight), each (n, 3)."""
        n, ng = surf.shading_normal, surf.geo_normal
        s, t = orthonormal_basis(n)
        wi_w = -direction
        wi = torch.stack([(wi_w * s).sum(-1), (wi_w * t).sum(-1), (wi_w * n).sum(-1)], dim=-1)
        bs = BSDFS[kind].sample(self.scene.materials, mid, wi, u)
        wo = bs.wo[:, 0:1] * s + bs.wo[:, 1:2] * t + bs.wo[:, 2:3] * n
        wo = wo / wo.norm(dim=-1, keepdim=True).clamp_min(1e-30)
        # The shading frame may disagree with the true surface about which side wo is on;
        # such samples would leak light through the surface, so they carry no weight.
        cos_o_geo = (wo * ng).sum(-1)
        crossing_local = bs.wo[:, 2] * wi[:, 2] < 0
        crossing_geo = cos_o_geo * (wi_w * ng).sum(-1) < 0
        ok = (crossing_local == crossing_geo) & (cos_o_geo != 0)
        weight = torch.where(ok[:, None], bs.weight, torch.zeros_like(bs.weight))
        side = torch.where(cos_o_geo >= 0, 1.0, -1.0).to(ng.dtype)[:, None]
        origin = offset_origin(surf.position, ng * side)
        return wo, origin, weight
