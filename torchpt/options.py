"""How a render runs, where that does not change what it computes: one frozen object,
carried by :class:`~torchpt.config.RenderSettings` (``render.tracer`` in YAML, e.g.
``--set render.tracer.bvh_width=4``) and handed to the code it tunes.

A leaf module (it imports only the error types), so that every package can take it.
"""

from __future__ import annotations

from dataclasses import dataclass

from torchpt.errors import ConfigError

#: The ray-query accelerators ``RenderSettings.accel`` names (see
#: :func:`torchpt.geometry.intersect.resolve_accel`).
ACCELERATORS = ("auto", "brute", "torch", "embree", "triton")


@dataclass(frozen=True)
class TracerOptions:
    """Tuning of the tracer; each default is the measured best (docs/accel.md, docs/PERFORMANCE.md).

    masked_shadows: shadow rays of every path row under a mask (True) or of the usable
        rows compacted (False). None: masked on GPUs, where a compaction is a host sync
        and several launches; compacted on CPUs.
    compile_dynamic: ``dynamic`` of the tracer's ``torch.compile`` calls (with
        ``compile: true``). True: every dimension symbolic from the first call (one
        compile). None: the first call's shapes static, then the dimensions that changed
        (the ray count) symbolic, at the cost of a second compile.
    bvh_width: node width of the wide BVH the torch traversal walks. None: 4 on CPUs
        (widths 3 to 6 within 6 %, 8 about 10 % slower), 8 elsewhere (the shallowest
        tree: the fewest steps, so the fewest launches).
    triton_block / triton_warps: rays per program and warps of the Triton traversal
        kernel (closest hits, any hits, shadow rays). A program loops until its last ray
        is done, so a small one idles fewer finished lanes: one warp of 32 rays was the
        fastest shape on an H100 (docs/accel.md).
    bytes_per_path: working set of one path in flight (rays, surfaces, BSDF temporaries,
        candidate pairs; measured on the Cornell scenes), which ``memory_budget_mb``
        divides into batch and tile sizes.
    min_tile_pixels: the fewest pixels in a tile of a render too large for one sample of
        every pixel at once: below this a batch is mostly per-launch overhead.
    fixed_shapes: the bounce loop keeps every path row (dead ones with zero throughput),
        shades each material kind present over all rows under a mask and merges by
        route, so no tensor's size depends on the data and nothing waits on the device
        from ray generation to the film (True); or it sorts by material and compacts
        the dead away (False, the reference). The two give the same image. None: in
        ``torchpt.render``, fixed where the batches will replay as CUDA graphs (see
        :func:`torchpt.graphs.fixed_shapes_pay`: traced eagerly, the masked loop is
        slower than compaction on a GPU too) and compacting elsewhere; a tracer built
        directly (the viewer, whose frames replay as graphs) is fixed on GPUs and
        compacting on CPUs, where tracing dead rows would double the time.
    cuda_graphs: renders on CUDA with fixed shapes capture one batch's trace as a CUDA
        graph and replay it for every batch of that size (:mod:`torchpt.graphs`), so the
        host issues one launch per batch instead of ~1000. None: wherever capture is
        possible (see :func:`torchpt.graphs.capture_blockers`); True: the same, warning
        where it is not; False: never.
    replay_paths: the most paths in a batch of a render whose gradients are replayed
        (:mod:`torchpt.gradients`; one pass of the image when a pass is larger). The
        backward holds one batch's graph and the forward one batch's working set, so the
        peak memory of a gradient step is that of its largest batch whatever the spp. The
        default, one pass of 256², keeps a 256-spp step at the peak of a 1-spp one at
        that size; on a GPU a larger value buys speed (fewer batches, each paying the
        per-batch launches) with memory (docs/inverse_rendering.md).
    fused: the fused stages (:mod:`torchpt.fused`): the diffuse bounce with light sampling
        as one kernel (Triton on CUDA, C on the CPU), wherever it takes the scene (float32,
        triangle lights, no textures, no parameter requiring grad; on CUDA masked shadow
        rays), and the surface at triangle hits (Triton on CUDA, C on the CPU; float32,
        no normal maps, no moving mesh or camera); False: the torch reference. None: on where they take
        the scene. (True also runs the Triton kernel on CPU tensors under Triton's
        interpreter, for the tests.)
    """

    masked_shadows: bool | None = None
    compile_dynamic: bool | None = True
    bvh_width: int | None = None
    triton_block: int = 32
    triton_warps: int = 1
    bytes_per_path: int = 1024
    min_tile_pixels: int = 1 << 14
    fixed_shapes: bool | None = None
    cuda_graphs: bool | None = None
    replay_paths: int = 1 << 16
    fused: bool | None = None

    def __post_init__(self) -> None:
        for key in ("masked_shadows", "compile_dynamic", "fixed_shapes", "cuda_graphs", "fused"):
            value = getattr(self, key)
            if value is not None and not isinstance(value, bool):
                raise ConfigError(f"tracer.{key} must be true, false or null, got {value!r}")
        for key, low in (("bvh_width", 2), ("triton_block", 1), ("triton_warps", 1), ("bytes_per_path", 1),
                         ("min_tile_pixels", 1), ("replay_paths", 1)):
            value = getattr(self, key)
            if value is None and key == "bvh_width":
                continue
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ConfigError(f"tracer.{key} must be an integer >= {low}, got {value!r}")
        for key in ("triton_block", "triton_warps"):
            value = getattr(self, key)
            if value & (value - 1):
                raise ConfigError(f"tracer.{key} must be a power of two (Triton's block shapes), got {value}")

    def bvh_width_on(self, device) -> int:
        """:attr:`bvh_width`, or the default for ``device`` (a torch.device or its name)."""
        if self.bvh_width is not None:
            return self.bvh_width
        return 4 if str(device).split(":")[0] == "cpu" else 8

    def masked_shadows_on(self, device) -> bool:
        """:attr:`masked_shadows`, or the default for ``device``."""
        if self.masked_shadows is not None:
            return self.masked_shadows
        return str(device).split(":")[0] != "cpu"

    def fixed_shapes_on(self, device) -> bool:
        """:attr:`fixed_shapes`, or the default for ``device``."""
        if self.fixed_shapes is not None:
            return self.fixed_shapes
        return str(device).split(":")[0] != "cpu"
