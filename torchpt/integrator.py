"""The wavefront path integrator.

One batch of paths goes through named stages until every path is dead or DEPTH
segments have been traced:

    generate -> [intersect -> route -> shade:<type> -> shadow -> compact] x DEPTH -> accumulate

``nee`` (the default) samples a light at every non-delta vertex and traces a shadow
ray; emitters found by BSDF sampling are weighted against that by the power
heuristic (multiple importance sampling). ``naive`` only gathers light that paths
happen to hit, like the original tracer.

Textures (``scene.textures``) enter through one gathering step per shaded batch:
:func:`~torchpt.trace_plan.textured_rows` reads each ray's material row, multiplies in the
texels at its uv and perturbs the shading normal by the normal map, and hands the
BSDF a per-ray :class:`~torchpt.trace_plan.ShadingView` (with local ids ``arange(n)``), so every BSDF works
unchanged. Scenes without textures never build one. Rays that miss take radiance
from ``scene.background`` (an :class:`~torchpt.environment.Environment`), weighted
by MIS against environment sampling in NEE.

The integrator inspects the scene once (:class:`~torchpt.trace_plan.ScenePlan`) and
afterwards launches nothing for absent features: no sphere or triangle test without
such primitives, no sort with one material type, no lens sampling for a pinhole camera.

Two versions of the bounce loop give the same image (``TracerOptions.fixed_shapes``):
the CPU's sorts rays by material and compacts the dead away; the GPU's keeps every row
at a fixed shape and masks instead, with no host sync, so that :mod:`torchpt.graphs`
can capture a batch as a CUDA graph (docs/cuda_graphs.md). Where it takes the scene, the diffuse
bounce with its light sample is one kernel of :mod:`torchpt.fused` (Triton on CUDA, C on the CPU).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch.profiler import record_function

from torchpt.camera import Camera, CameraConstants, camera_layout, generate_rays
from torchpt.compiling import compiled_or_eager, compiles_ray_query
from torchpt.config import RenderSettings
from torchpt.errors import ConfigError
from torchpt.geometry.intersect import make_intersector
from torchpt.geometry.queries import Intersector, add_unoccluded
from torchpt.geometry.surface import SurfaceEvaluator
from torchpt.materials import BSDFS, KIND_NAMES
from torchpt.rays import rows, RayBatch, offset_origin
from torchpt.lights import LightSampler
from torchpt import sampling_cuda
from torchpt.sampling import SampleStream, orthonormal_frame
from torchpt.scene import Scene
from torchpt.environment import Environment
from torchpt.vector import dot, matvec, matvec_transposed
from torchpt.trace_plan import (DIFFUSE_KIND, StageTimer, eager_below_two_rows, first_hit_aovs, fused_diffuse,
                                geometry_requires_grad, plan_scene, sample_functions, textured_rows)

STRATIFIED_BOUNCES = 2  # the camera and the first vertex: deeper ones measured no better
STAGES = ("generate", "intersect", "route", "shade", "shadow", "compact", "accumulate")


AOV_CHANNELS = {"position": 3, "normal": 3, "albedo": 3, "depth": 1}


@dataclass
class BatchResult:
    """Per-path radiance and per-pixel first-hit sums for one batch.

    radiance (P, 3) per path; pixel (P,) its pixel. The batch covers the n =
    ``pixel_count`` pixels from ``pixel_start`` on (the whole image unless the render
    is tiled; None: to the image's end): aov_sums[name] (n, C) are their first-hit
    values summed over the batch's samples, and material (n,) their sample 0's
    first-hit material id (-1 on a miss), present only if the batch holds sample 0.
    """

    radiance: torch.Tensor
    pixel: torch.Tensor
    aov_sums: dict[str, torch.Tensor]
    material: torch.Tensor | None
    pixel_start: int = 0
    pixel_count: int | None = None  # None: to the end of the image


class PathTracer:
    """Traces batches of paths through a scene. Build once per scene and settings."""

    def __init__(self, scene: Scene, settings: RenderSettings, intersector: Intersector | None = None,
                 profile_stages: bool = False) -> None:
        self.scene = scene
        self.settings = settings.validate()
        self.max_depth = int(settings.max_depth or scene.max_depth)
        tracer = settings.tracer
        # The sampler's kernels compile in the background while the rest is built.
        sampling_cuda.precompile(scene.device)
        # Without a graph: hit distances and barycentrics are not differentiated (no
        # visibility term), the same whether autograd records the render or it is replayed.
        with torch.no_grad():
            self.accel = intersector or make_intersector(scene, settings.accel, compiled=settings.compile,
                                                         options=tracer)
        self.plan = plan_scene(scene, settings)
        # Every row kept and every kind shading every row under a mask (GPUs): no host
        # sync from generate to accumulate, so a batch can be a CUDA graph (docs/cuda_graphs.md).
        self.fixed_shapes = tracer.fixed_shapes_on(scene.device)
        pose = scene.camera.pose
        self.surfaces = SurfaceEvaluator(scene, tangents=self.plan.has_normal_maps,
                                         track_rays=pose is not None and pose.requires_grad,
                                         compiled=settings.compile and compiles_ray_query("surfaces", scene.device),
                                         dynamic=tracer.compile_dynamic, fixed_shapes=self.fixed_shapes,
                                         fused=tracer.fused)
        self.env = scene.background if isinstance(scene.background, Environment) else None
        self.timer = StageTimer(profile_stages, scene.device)
        self.extent = scene.extent()
        self.lights = None
        if settings.integrator == "nee" and (self.plan.has_emission or self.env is not None):
            lights = LightSampler(scene, masked_lookups=self.fixed_shapes)
            if lights.num_lights and any(BSDFS[k].has_smooth for k in self.plan.bsdf_kinds):
                self.lights = lights  # otherwise there is nothing light sampling could do
        self._holds_sample0 = False
        # First-hit caching: with pixel-centre camera rays (no anti-aliasing) through a
        # pinhole, every sample of a pixel starts with the same ray, so its first hit and
        # surface are found once per pixel and gathered for each sample. Not with a
        # differentiable geometry, whose one shared graph a replayed backward would free.
        self.cache_first_hit = (settings.first_hit_cache and not settings.antialias
                                and not scene.camera.aperture > 0 and not geometry_requires_grad(scene))
        self._first_hits = None  # (key, HitBatch, SurfaceBatch): pixels p0 ... p1 - 1 and the camera
        # Shadow rays of every row under a mask instead of the usable rows compacted: on
        # GPUs, where a compaction is a host sync and ~6 launches; CPUs compact.
        self.masked_shadows = self.fixed_shapes or tracer.masked_shadows_on(scene.device)
        self._camera: CameraConstants | None = None  # made once, so a batch copies nothing from the host
        # Counts rebuilds of the cached tensors (camera constants, first hits), which a
        # captured CUDA graph reads in place (torchpt.graphs).
        self.cache_version = 0
        if self.fixed_shapes:
            # Where the fixed-shape loop parks a dead row: outside the scene's bounding
            # sphere, pointing away, so that its queries end at the root (it adds 0 anyway).
            lo, hi = scene.bounds()
            self._park = ((0.5 * (lo + hi)).to(device=scene.device, dtype=scene.materials.base_color.dtype),
                          2.0 * float((hi - lo).norm()) + 1.0)
        # The normal map's neutral texel, made once: a new small tensor per bounce would be
        # a host-to-device copy inside a captured graph.
        self._flat_texel = (torch.tensor([0.5, 0.5, 1.0], dtype=scene.materials.base_color.dtype,
                                         device=scene.device) if self.plan.has_normal_maps else None)
        # Random numbers per bounce: 0-2 BSDF sampling, 3 Russian roulette, 4-6 the light
        # sample. Dimensions nobody reads are not hashed.
        self.dims = 7 if self.lights is not None else 4
        self._fused_diffuse = fused_diffuse(scene, self.plan, self.lights, self.masked_shadows, self.fixed_shapes,
                                            self.extent, tracer.fused)
        # Where each route code's run starts in the sorted rows, and where they end.
        self._route_codes = torch.arange(self.plan.route_terminate + 2, dtype=torch.uint8, device=scene.device)
        if settings.compile:
            dyn = tracer.compile_dynamic
            self._scatter_rows = eager_below_two_rows(compiled_or_eager(self._scatter_rows, dynamic=dyn),
                                                      self._scatter_rows, 3)
            mis = compiled_or_eager(self._mis_weight_of_hit, dynamic=dyn)
            # With fixed shapes every call has the batch's rows (and lit is None).
            self._mis_weight_of_hit = (mis if self.fixed_shapes else
                                       eager_below_two_rows(mis, self._mis_weight_of_hit, 0))
        self.sampling = sample_functions(scene.device)  # a SampleFunctions
        # sampler 'sobol': pairs stratified over each pixel's samples: the pixel jitter and
        # lens (bounce 0), then at the first vertex BSDF direction, light point, and lobe
        # with light choice. Deeper vertices gain little for the cost of the scrambles.
        self.strata = None
        if settings.sampler == "sobol":
            self.strata = {0: ((0, 1), (2, 3)), **{b: ((1, 2), (5, 6), (0, 4)) for b in range(1, STRATIFIED_BOUNCES)}}

    # ------------------------------------------------------------------------------------------
    def trace(self, pixel: torch.Tensor, sample: torch.Tensor, holds_sample0: bool = False,
              pixels: tuple[int, int] | None = None, live: torch.Tensor | None = None) -> BatchResult:
        """Trace one path per (pixel, sample) pair: both (P,) int64 on the scene's device.

        ``holds_sample0``: the batch contains sample 0, whose first hit gives the
        material-id AOV. ``pixels`` = (start, stop): every ``pixel`` lies in this range
        (a tile of the image; default: the whole image), which the AOV sums cover.
        ``live`` (P,) bool: False marks padding rows (a batch brought to a captured
        graph's size), which start with zero throughput and add no AOVs; None: all live.

        With :attr:`fixed_shapes` no tensor changes its row count and nothing waits on
        the device: rows are paths (``rays.path`` is ``arange(P)`` throughout), dead ones
        carry zero throughput on a ray parked outside the scene, and each material kind
        present shades every row under a mask.
        """
        self._holds_sample0 = holds_sample0
        scene, plan, st, stage = self.scene, self.plan, self.settings, self.timer
        mat = scene.materials
        cam = scene.camera
        P = pixel.shape[0]
        p0, p1 = pixels if pixels is not None else (0, cam.width * cam.height)
        # Cached first hits pay where they are reused: several samples of a pixel in this
        # batch, or later batches of the same (whole-image) range. A tile of one sample is
        # not seen again before the other tiles.
        reuse_first_hits = self.cache_first_hit and (P > p1 - p0 or (p0, p1) == (0, cam.width * cam.height))
        dtype = mat.base_color.dtype
        device = pixel.device

        # ---- generate --------------------------------------------------------------------------
        with stage("generate"):
            rng = SampleStream(st.seed, sample, pixel, strata=self.strata, functions=self.sampling)
            origin, direction = generate_rays(cam, pixel, rng, antialias=st.antialias, dtype=dtype,
                                              constants=self.camera_constants(device, dtype))
            ones = torch.ones(P, device=device, dtype=dtype)
            throughput = (torch.ones(P, 3, device=device, dtype=dtype) if live is None else
                          live[:, None].to(dtype).expand(P, 3).contiguous())
            rays = RayBatch(origin=origin, direction=direction, throughput=throughput,
                            path=torch.arange(P, device=device), pixel=pixel, sample=sample, pdf=ones,
                            delta=ones > 0, key=rng.key)
            radiance = torch.zeros(P, 3, device=device, dtype=dtype)
            aov_sums: dict[str, torch.Tensor] = {}
            first_material = None

        for bounce in range(self.max_depth):
            if len(rays) == 0:
                break
            # ---- intersect ---------------------------------------------------------------------
            with stage("intersect"):
                cached = bounce == 0 and reuse_first_hits
                if cached:
                    hit, surf = self._first_hit_of(rays.pixel, p0, p1)
                else:
                    # Detached: where a ray is hit is not differentiated (the surfaces
                    # track the hit on a triangle, SurfaceEvaluator.tracks_hits).
                    hit = self.accel.closest_hit(rays.origin.detach(), rays.direction.detach())
            # ---- route: misses and emitters end here, surfaces go on to their BSDF -------------
            with stage("route"):
                is_hit = hit.prim >= 0
                if not cached:
                    surf = self.surfaces(rays.origin, rays.direction, hit)
                mid = torch.where(is_hit, surf.material, 0)
                if plan.has_emission:
                    radiance = self._add_emitted(rays, hit, surf, mid, is_hit, bounce, radiance)
                if self.env is not None:
                    radiance = self._add_environment(rays, is_hit, radiance)
                if bounce == 0:
                    aov_sums, first_material = first_hit_aovs(rays, hit, surf, rows(plan.albedo, mid), mid, is_hit,
                                                                self.camera_constants(device, dtype)[0], p0, p1,
                                                                self._holds_sample0, live)
                if bounce == self.max_depth - 1:
                    break
                route = torch.where(is_hit, rows(plan.kind_of, mid), torch.full_like(mid, plan.route_terminate))
                if bounce == 0 and live is not None:  # padding rows end at once
                    route = torch.where(live, route, plan.route_terminate)
            shade = self._shade_fixed if self.fixed_shapes else self._shade_and_compact
            rays, radiance = shade(rays, surf, mid, route, bounce, radiance)

        return BatchResult(radiance=radiance, pixel=pixel, aov_sums=aov_sums, material=first_material,
                           pixel_start=p0, pixel_count=p1 - p0)

    def _first_hit_of(self, pixel: torch.Tensor, p0: int, p1: int):
        """(HitBatch, SurfaceBatch) of the pixel-centre camera rays of ``pixel`` (P,), all in
        p0 ... p1 - 1: traced once for the whole range, then gathered per sample."""
        cam = self.scene.camera
        # The camera's values too: a camera edited in place must not see the old hits.
        key = (p0, p1, self.camera_key())
        if self._first_hits is None or self._first_hits[0] != key:
            self._first_hits = None  # the previous range's tensors go before the new ones come
            pix = torch.arange(p0, p1, device=pixel.device)
            rng = SampleStream(self.settings.seed, torch.zeros_like(pix), pix, functions=self.sampling)
            dtype = self.scene.materials.base_color.dtype
            o, d = generate_rays(cam, pix, rng, antialias=False, dtype=dtype,
                                 constants=self.camera_constants(pixel.device, dtype))
            hit = self.accel.closest_hit(o, d)
            self._first_hits = (key, hit, self.surfaces(o, d, hit))
            self.cache_version += 1
        _, hit, surf = self._first_hits
        local = pixel - p0 if p0 else pixel
        return hit.select(local), surf.select(local)

    def camera_key(self) -> tuple:
        """The camera's values, which the tracer's cached tensors (camera constants, first
        hits) depend on: its placement and :func:`~torchpt.camera.camera_layout`."""
        cam = self.scene.camera
        return (cam.eye, cam.lookat, cam.up, camera_layout(cam))

    def graph_key(self) -> tuple:
        """What a CUDA graph of :meth:`trace` bakes in beyond tensors read in place: the
        camera's layout (its placement is written into the camera constants, unless the
        first hits it is cached with), and :attr:`cache_version`."""
        key = self.camera_key() if self.cache_first_hit else camera_layout(self.scene.camera)
        return key, self.cache_version

    def set_camera(self, camera: Camera) -> None:
        """Trace from ``camera`` (of this image size) from now on. The acceleration
        structure, lights and caches stay: a moved camera costs no set-up."""
        cam = self.scene.camera
        if (camera.width, camera.height) != (cam.width, cam.height):
            raise ConfigError(f"set_camera: the image is {cam.width}x{cam.height}, the camera's "
                              f"{camera.width}x{camera.height}; build a tracer for another size")
        self.scene = dataclasses.replace(self.scene, camera=camera)

    def camera_constants(self, device, dtype) -> tuple[torch.Tensor, ...]:
        """:class:`~torchpt.camera.CameraConstants` of the current camera, updated in place."""
        if self._camera is None or (self._camera.device, self._camera.dtype) != (device, dtype):
            self._camera = CameraConstants(device, dtype)
        before = self._camera.rebuilt
        out = self._camera.of(self.scene.camera)
        self.cache_version += self._camera.rebuilt - before
        return out

    def _stream(self, rays: RayBatch) -> SampleStream:
        return SampleStream.from_key(rays.key, self.settings.seed, rays.sample, rays.pixel, self.strata, self.sampling)

    # ------------------------------------------------------------------------------------------
    def _add_emitted(self, rays, hit, surf, mid, is_hit, bounce: int, radiance):
        """``radiance`` plus the light of the emissive surfaces the rays hit, MIS-weighted
        against light sampling after the camera ray (which is delta: weight 1)."""
        plan, mat = self.plan, self.scene.materials
        lit = is_hit & rows(plan.emissive, mid)
        if self.fixed_shapes:  # every row, under the mask
            m_lit, uv, idx = mid, surf.uv, None
        else:
            # Only the rows that hit something emissive: few, and the MIS pdf is costly.
            idx = lit.nonzero().squeeze(1)
            if not idx.numel():
                return radiance
            m_lit, uv = rows(mid, idx), rows(surf.uv, idx)
        emitted = rows(mat.emission, m_lit)
        if plan.has_emission_textures:
            emitted = emitted * self.scene.textures.lookup(rows(mat.tex_emission, m_lit), uv, masked=idx is None)
        if self.lights is not None and bounce > 0:
            # Only the fields the weight reads (a full select gathers 18); the gathers
            # happen inside, where compile: true fuses them.
            emitted = emitted * self._mis_weight_of_hit(idx, rays.origin, rays.direction, rays.pdf, rays.delta, hit.t,
                                                        hit.prim, surf.position, surf.geo_normal)[:, None]
        if idx is None:
            return radiance + torch.where(lit[:, None], rays.throughput * emitted, 0.0)
        return radiance.index_add(0, rows(rays.path, idx), rows(rays.throughput, idx) * emitted)

    def _add_environment(self, rays, is_hit, radiance):
        """``radiance`` plus the environment's light along the rays that miss, MIS-weighted
        against environment sampling."""
        miss = ~is_hit
        if self.fixed_shapes:
            d, pdf, delta, throughput = rays.direction, rays.pdf, rays.delta, rays.throughput
        else:
            miss = miss.nonzero().squeeze(1)
            if not miss.numel():
                return radiance
            d, pdf, delta, throughput = rays.direction[miss], rays.pdf[miss], rays.delta[miss], rays.throughput[miss]
        le = self.env.eval(d)
        if self.lights is not None and self.lights.env is not None:
            b2 = pdf ** 2
            l2 = self.lights.env_pdf(d) ** 2
            w = torch.where(delta, 1.0, b2 / (b2 + l2).clamp_min(1e-30))
            le = le * w[:, None]
        if self.fixed_shapes:
            return radiance + torch.where(miss[:, None], throughput * le, 0.0)
        return radiance.index_add(0, rays.path[miss], throughput * le)

    def _mis_weight_of_hit(self, lit, origin, direction, pdf, delta, t, prim, position, geo_normal) -> torch.Tensor:
        """Power-heuristic weight (n,) of the emitter hits at rows ``lit`` (n,; None: every
        row) found by BSDF sampling: rays (origin, direction (N, 3), BSDF pdf (N,), delta
        (N,)), hits (t, prim (N,)) and the surfaces hit (position, geo_normal (N, 3))."""
        if lit is not None:
            origin, direction, pdf, delta, t, prim, position, geo_normal = (
                rows(v, lit) for v in (origin, direction, pdf, delta, t, prim, position, geo_normal))
        p_light = self.lights.pdf(origin, direction, t.nan_to_num(posinf=0.0), prim, position, geo_normal)
        b2, l2 = (pdf * pdf).detach(), p_light * p_light  # detached, as in _light_rows
        w = b2 / (b2 + l2).clamp_min(1e-30)
        return torch.where(delta | (p_light <= 0), 1.0, w)

    def _shade_and_compact(self, rays: RayBatch, surf, mid, route, bounce: int, radiance: torch.Tensor):
        plan, st, stage = self.plan, self.settings, self.timer
        terminate = plan.route_terminate
        shadows = []
        with stage("shade"):
            if plan.use_sort:
                # One sort puts each material type in a contiguous run and the dead last.
                # Route codes are below 255 (plan_scene), so the key is one byte: a radix
                # sort then makes one pass instead of eight (~9x faster on a CPU). The
                # runs' starts come from the sorted keys: a histogram's atomics on a few
                # bins cost a GPU more than the sort.
                keys, order = torch.sort(route.to(torch.uint8), stable=True)
                starts = torch.searchsorted(keys, self._route_codes).tolist()
                counts = [b - a for a, b in zip(starts, starts[1:])]
                if st.compact:  # the paths that end are gathered no further
                    order = order[:starts[terminate]]
                rays, surf, mid = rays.select(order), surf.select(order), mid.index_select(0, order)
                u = self._stream(rays).uniform(bounce + 1, self.dims, rays.origin.dtype)
                outs = []
                for k in plan.bsdf_kinds:
                    sl = slice(starts[k], starts[k + 1])
                    if counts[k]:
                        with record_function(f"shade:{KIND_NAMES[k]}"):
                            out = self._scatter(k, rays.select(sl), surf.select(sl), mid[sl], u[sl])
                        outs.append(out)
                        if "shadow" in out:
                            shadows.append(out["shadow"])
                n_live = starts[terminate]
                new = {key: torch.cat([o[key] for o in outs]) if outs else None
                       for key in ("direction", "origin", "weight", "pdf", "delta")}
                if not outs:
                    new = {"direction": rays.direction[:0], "origin": rays.origin[:0], "weight": rays.throughput[:0],
                           "pdf": rays.pdf[:0], "delta": rays.delta[:0]}
                if not st.compact:  # keep the dead rows, weightless, to measure what compaction saves
                    dead = slice(n_live, len(rays))
                    new = {"direction": torch.cat([new["direction"], rays.direction[dead]]),
                           "origin": torch.cat([new["origin"], rays.origin[dead]]),
                           "weight": torch.cat([new["weight"], new["weight"].new_zeros(len(rays) - n_live, 3)]),
                           "pdf": torch.cat([new["pdf"], rays.pdf[dead]]),
                           "delta": torch.cat([new["delta"], rays.delta[dead]])}
                    n_live = len(rays)
                keep = slice(0, n_live)
                rays = RayBatch(origin=new["origin"], direction=new["direction"],
                                throughput=rays.throughput[keep] * new["weight"], path=rays.path[keep],
                                pixel=rays.pixel[keep], sample=rays.sample[keep], pdf=new["pdf"], delta=new["delta"],
                                key=rays.key[keep])
                u_rr = u[keep, 3]
                alive = None
            else:
                u = self._stream(rays).uniform(bounce + 1, self.dims, rays.origin.dtype)
                if len(plan.bsdf_kinds) == 1:
                    # One scattering type: shade every row, no grouping at all.
                    k = plan.bsdf_kinds[0]
                    with record_function(f"shade:{KIND_NAMES[k]}"):
                        new = self._scatter(k, rays, surf, mid, u, valid=route != terminate)
                    if "shadow" in new:
                        shadows.append(new["shadow"])
                else:
                    new = {"direction": rays.direction, "origin": rays.origin,
                           "weight": torch.zeros_like(rays.throughput), "pdf": rays.pdf, "delta": rays.delta}
                    for k in plan.bsdf_kinds:
                        idx = (route == k).nonzero().squeeze(1)
                        with record_function(f"shade:{KIND_NAMES[k]}"):
                            out = self._scatter(k, rays.select(idx), surf.select(idx), rows(mid, idx), rows(u, idx))
                        for key in new:
                            new[key] = new[key].index_copy(0, idx, out[key])
                        if "shadow" in out:
                            shadows.append(out["shadow"])
                alive = route != terminate
                weight = new["weight"] * alive[:, None].to(new["weight"].dtype)
                rays = RayBatch(origin=new["origin"], direction=new["direction"], throughput=rays.throughput * weight,
                                path=rays.path, pixel=rays.pixel, sample=rays.sample, pdf=new["pdf"],
                                delta=new["delta"], key=rays.key)
                u_rr = u[:, 3]
        if shadows:
            with stage("shadow"):
                radiance = self._trace_shadows(shadows, radiance)
        with stage("compact"):
            if st.russian_roulette and bounce + 1 >= st.rr_depth:
                q = rays.throughput.detach().amax(-1).clamp(max=1.0)
                survive = u_rr < q
                q_safe = torch.where(survive, q, 1.0)
                rays = dataclasses.replace(rays, throughput=rays.throughput * (survive.to(q.dtype) / q_safe)[:, None])
                alive = survive if alive is None else (alive & survive)
            if st.compact and alive is not None:
                rays = rays.select(alive.nonzero().squeeze(1))
        return rays, radiance

    def _shade_fixed(self, rays: RayBatch, surf, mid, route, bounce: int, radiance: torch.Tensor):
        """:meth:`_shade_and_compact` without a sort, a compaction or a sync: each kind
        present samples every row under its mask and torch.where merges the results by
        route; the shadow rays of all kinds merge the same way (one per row, t_max 0
        where none is usable). Rows that end (a miss, an emitter, Russian roulette) keep
        their direction, finite, with zero throughput, from a point past the scene's
        bounds (so that their queries stop at once): what they meet adds exactly 0."""
        plan, st, stage = self.plan, self.settings, self.timer
        alive = route != plan.route_terminate
        shadow = None
        with stage("shade"):
            u = self._stream(rays).uniform(bounce + 1, self.dims, rays.origin.dtype)
            new = {"direction": rays.direction, "origin": rays.origin, "weight": torch.zeros_like(rays.throughput),
                   "pdf": rays.pdf, "delta": rays.delta}
            for k in plan.bsdf_kinds:
                mine = alive if len(plan.bsdf_kinds) == 1 else route == k
                # The other rows read a material of this kind: parameters the BSDF was
                # made for, so that nothing it computes for them (and drops) is NaN,
                # whose gradient would pass the mask.
                mid_k = torch.where(mine, mid, plan.example[k])
                with record_function(f"shade:{KIND_NAMES[k]}"):
                    out = self._scatter(k, rays, surf, mid_k, u, valid=mine)
                for key in new:
                    new[key] = torch.where(mine[:, None] if new[key].dim() > 1 else mine, out[key], new[key])
                if "shadow" in out:
                    shadow = out["shadow"] if shadow is None else tuple(
                        torch.where(mine[:, None] if a.dim() > 1 else mine, a, b)
                        for a, b in zip(out["shadow"], shadow))
            throughput = rays.throughput * new["weight"]
        if shadow is not None:
            with stage("shadow"):
                radiance = self._trace_shadows([shadow], radiance)
        with stage("compact"):
            if st.russian_roulette and bounce + 1 >= st.rr_depth:
                q = throughput.detach().amax(-1).clamp(max=1.0)
                survive = u[:, 3] < q
                q_safe = torch.where(survive, q, 1.0)
                throughput = throughput * (survive.to(q.dtype) / q_safe)[:, None]
                alive = alive & survive
            center, reach = self._park
            parked = center + reach * rays.direction
            keep = {key: torch.where(alive[:, None] if new[key].dim() > 1 else alive, new[key], old)
                    for key, old in (("origin", parked), ("direction", rays.direction), ("pdf", rays.pdf),
                                     ("delta", rays.delta))}
            rays = dataclasses.replace(rays, throughput=throughput, **keep)
        return rays, radiance

    def _scatter(self, kind: int, rays: RayBatch, surf, mid, u, valid: torch.Tensor | None = None) -> dict:
        """Sample the BSDF of ``kind`` for n rays; with NEE also a light sample.

        Returns new ``direction``, ``origin``, ``weight`` (n, 3), ``pdf`` (n,),
        ``delta`` (n,) and, where light sampling applies, ``shadow``: the shadow rays'
        (origin, direction, t_max, path, unoccluded contribution (m, 3)).
        """
        bsdf = BSDFS[kind]
        mat = self.scene.materials
        n = surf.shading_normal
        if self.plan.has_textures:
            mat, n = textured_rows(self.scene, self.plan, mid, surf, self.fixed_shapes, self._flat_texel)
            mid = torch.arange(mid.shape[0], device=mid.device)
        light = self.lights is not None and bsdf.has_smooth
        if kind == DIFFUSE_KIND and self._fused_diffuse is not None:
            out = self._fused_diffuse(mat.base_color, mid, rays.direction, rays.throughput, surf.position, n,
                                      surf.geo_normal, u, valid)
        else:
            out = self._scatter_rows(bsdf, light, mat, mid, rays.direction, rays.throughput, surf.position, n,
                                     surf.geo_normal, u, valid)
        if light:
            origin, wl, t_max, contrib, usable = out.pop("light")
            if self.masked_shadows:  # every row; the unusable ones were zeroed in _light_rows
                out["shadow"] = (origin, wl, t_max, rays.path, contrib)
            else:
                idx = usable.nonzero().squeeze(1)
                out["shadow"] = (rows(origin, idx), rows(wl, idx), rows(t_max, idx), rows(rays.path, idx),
                                 rows(contrib, idx))
        return out

    def _scatter_rows(self, bsdf, light: bool, mat, mid, direction, throughput, position, n, ng, u, valid) -> dict:
        """The per-row arithmetic of :meth:`_scatter`: no host syncs and no data-dependent
        shapes, so ``compile: true`` can fuse it (one graph per BSDF type). With
        ``light``, ``out['light']`` = the shadow rays' (origin (n, 3), direction (n, 3),
        t_max (n,), unoccluded contribution (n, 3)) and usable (n,) (None with masked shadows)."""
        # Rows s, t, n: frame @ v takes a vector into the frame, frame.T @ v out of it.
        frame = orthonormal_frame(n)
        wi_w = -direction
        wi = matvec(frame, wi_w)
        cos_i_geo = dot(wi_w, ng)
        # Where the shading frame or the incoming direction carry gradients (normal maps,
        # vertices, the camera), the sampled direction is fixed in the world, as the lobe's
        # parameters are for its sampling (see pbr_sample): a smooth lobe's weight is then
        # f / pdf with only f differentiated, at that fixed direction, in the moving frame.
        # Sampling in the moving frame instead would carry the derivative on into what the
        # moved ray sees and across the lobe choice's moving threshold, neither of which is
        # differentiated. Values are the same either way, to the bit.
        moving = torch.is_grad_enabled() and (frame.requires_grad or wi.requires_grad)
        bs = bsdf.sample(mat, mid, wi.detach() if moving else wi, u)
        wo = matvec_transposed(frame.detach() if moving else frame, bs.wo)
        wo = wo / wo.norm(dim=-1, keepdim=True).clamp_min(1e-30)
        if moving and bsdf.has_smooth:
            f = bsdf.eval(mat, mid, wi, matvec(frame, wo))
            smooth = ~bs.delta[:, None]  # a Dirac lobe's sample keeps its weight as sampled
            bs = dataclasses.replace(bs, weight=torch.where(
                smooth, bs.weight.detach() + (f - f.detach()) / bs.pdf.clamp_min(1e-30)[:, None], bs.weight))
        # The shading frame may disagree with the true surface about which side wo is on;
        # such samples would leak light through the surface, so they carry no weight.
        cos_o_geo = dot(wo, ng)
        ok = ((bs.wo[:, 2] * wi[:, 2] < 0) == (cos_o_geo * cos_i_geo < 0)) & (cos_o_geo != 0)
        weight = torch.where(ok[:, None], bs.weight, 0.0)
        side = torch.where(cos_o_geo >= 0, 1.0, -1.0).to(ng.dtype)[:, None]
        out = {"direction": wo, "origin": offset_origin(position, ng * side, self.extent), "weight": weight,
               "pdf": bs.pdf, "delta": bs.delta}
        if light:
            out["light"] = self._light_rows(bsdf, mat, mid, throughput, position, ng, wi, cos_i_geo, frame,
                                            u[:, 4:7], valid)
        return out

    def _light_rows(self, bsdf, mat, mid, throughput, position, ng, wi, cos_i_geo, frame, u, valid):
        """Next-event estimation for every row: one light sample, weighted by the power
        heuristic. Returns the shadow rays' (origin, direction, t_max, contribution) and
        usable; with masked shadows, the unusable rows have t_max 0 and no contribution,
        and usable is None."""
        ls = self.lights.sample(position, u)
        wl = ls.direction
        wo = matvec(frame, wl)
        f = bsdf.eval(mat, mid, wi, wo)
        p_bsdf = bsdf.pdf(mat, mid, wi, wo)
        # Detached, as the BSDF's sampling is (see pbr_sample): weights that sum to 1 over
        # the two strategies keep the derivative unbiased without being differentiated.
        l2, b2 = ls.pdf * ls.pdf, (p_bsdf * p_bsdf).detach()
        w_mis = l2 / (l2 + b2).clamp_min(1e-30)
        cos_l_geo = dot(wl, ng)
        # Same leak guard as for BSDF samples: reflection must stay on the incoming side.
        geo_ok = (cos_l_geo * cos_i_geo > 0) == (wo[:, 2] * wi[:, 2] > 0)
        usable = (ls.pdf > 0) & geo_ok
        if valid is not None:
            usable = usable & valid
        contrib = throughput * f * ls.radiance * (w_mis / ls.pdf.clamp_min(1e-30))[:, None]
        usable = usable & (contrib.detach().abs().amax(-1) > 0)
        side = torch.where(cos_l_geo >= 0, 1.0, -1.0).to(ng.dtype)[:, None]
        origin = offset_origin(position, ng * side, self.extent)
        # Stop short of the light's own surface; the relative margin exceeds float error.
        t_max = ls.distance * (1.0 - 1e-4)
        if self.masked_shadows:
            # t_max 0: no query enters a node for these rows; a where, not a product, as
            # their values may be anything. Done here so that compile fuses it.
            t_max = torch.where(usable, t_max, 0.0)
            contrib = torch.where(usable[:, None], contrib, 0.0)
            usable = None  # read by nobody: an output less for the compiled graph
        return origin, wl, t_max, contrib, usable

    def _trace_shadows(self, shadows, radiance):
        origin, direction, t_max, path, contrib = (shadows[0] if len(shadows) == 1 else
                                                   (torch.cat(parts) for parts in zip(*shadows)))
        if origin.shape[0] == 0:
            return radiance
        return add_unoccluded(self.accel, origin, direction, t_max, path, contrib, radiance)
