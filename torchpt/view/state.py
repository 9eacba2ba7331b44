"""The progressive render behind ``torchpt view``: a film that the library's own
:class:`~torchpt.integrator.PathTracer` adds small batches to, and the edits that
start it afresh (camera, resolution, materials, integrator).

Nothing here knows about threads or the browser: :mod:`torchpt.view.loop` calls it
from one render thread, and the tests call it directly.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from dataclasses import dataclass

import torch

from torchpt.api import RenderResult, check_film_fits, memory_budget_mb, resolve_device
from torchpt.config import RenderSettings
from torchpt.errors import ConfigError
from torchpt.film import Film
from torchpt.geometry.intersect import make_intersector
from torchpt.graphs import GraphedTrace, graphed_trace
from torchpt.integrator import PathTracer
from torchpt.scene_values import check_scene_extent, check_scene_values

__all__ = ["CameraPose", "Accumulator", "MAX_VIEW_PIXELS"]

# The largest image the viewer renders: a 4K window's worth. A bigger request (a
# mistyped height) is an error, not minutes of a frozen first batch.
MAX_VIEW_PIXELS = 3840 * 2160


@dataclass(frozen=True)
class CameraPose:
    """Where the camera is, in the scene's world coordinates: eye, lookat and up are
    (x, y, z) tuples; fov_y is the full vertical field of view in degrees."""

    eye: tuple[float, float, float]
    lookat: tuple[float, float, float]
    up: tuple[float, float, float]
    fov_y: float

    def close_to(self, other: "CameraPose", tol: float = 1e-6) -> bool:
        """Equal up to ``tol`` relative to the eye-lookat distance (a browser echoes a
        camera it was sent after a float32 round trip)."""
        scale = max(math.dist(self.eye, self.lookat), 1e-12)
        pts = all(math.dist(a, b) <= tol * scale for a, b in ((self.eye, other.eye), (self.lookat, other.lookat)))
        return pts and math.dist(self.up, other.up) <= tol * 10 and abs(self.fov_y - other.fov_y) <= 1e-4


def _finite3(value, what: str) -> tuple[float, float, float]:
    try:
        v = tuple(float(x) for x in value)
    except (TypeError, ValueError):
        raise ConfigError(f"{what} must be three numbers, got {value!r}") from None
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise ConfigError(f"{what} must be three finite numbers, got {value!r}")
    return v


class Accumulator:
    """A progressive render of ``scene``: each :meth:`step` traces one batch with the
    library's tracer and adds it to the film; :meth:`snapshot` is the image so far as
    a :class:`~torchpt.api.RenderResult` (what ``torchpt.render`` returns).

    Sample indices run 0, 1, 2, ... from every reset, with the random streams of
    ``torchpt.render``: after N samples per pixel the image equals
    ``torchpt.render(scene, spp=N)`` of the same camera and settings (up to the order
    of float additions). A batch is ``batch_spp`` samples of every pixel, or, when one
    sample of every pixel is over the memory budget, a tile of pixels (as a tiled
    render). Edits (:meth:`set_camera`, :meth:`set_resolution`, :meth:`set_material`,
    :meth:`set_integrator`) keep the acceleration structure and reset the film.
    """

    def __init__(self, scene, settings: RenderSettings | None = None, device: str | torch.device | None = None,
                 *, resolution: tuple[int, int] | None = None) -> None:
        settings = dataclasses.replace(settings or RenderSettings()).validate()
        self.device = resolve_device(device) if device is not None else scene.device
        self.dtype = settings.tracing_dtype(scene.materials.base_color.dtype)
        check_scene_values(scene)
        check_scene_extent(scene, self.dtype)
        if scene.device != self.device or scene.materials.base_color.dtype != self.dtype:
            scene = scene.to(self.device, self.dtype)
        # Traced near the origin, as torchpt.render does; edits arrive in world coordinates.
        self._scene, shift = scene.recentered()
        self.shift = tuple(float(s) for s in shift.tolist())
        self.scene_name = scene.name
        self.settings = settings
        self.accel = make_intersector(self._scene, settings.accel, compiled=settings.compile)
        cam = scene.camera
        self.pose = CameraPose(cam.eye, cam.lookat, cam.up, float(cam.fov_y))
        self.batch_spp = 1
        self.generation = 0  # counts resets: a snapshot of an older generation is stale
        self.scene_size = (cam.width, cam.height)  # the scene's own, which the viewer starts from
        w, h = resolution or (cam.width, cam.height)
        self._tracer: PathTracer | None = None
        self._graphs: GraphedTrace | None = None
        # Held while a CUDA graph is captured; a thread drawing frames on the same GPU
        # holds it around its device work (torchpt.graphs.GraphedTrace).
        self.device_lock = threading.Lock()
        self._set_size(int(w), int(h))
        self._rebuild()

    # ---- what it shows ------------------------------------------------------------------------
    @property
    def width(self) -> int:
        return self._scene.camera.width

    @property
    def height(self) -> int:
        return self._scene.camera.height

    @property
    def tracer(self) -> PathTracer:
        """The library tracer the batches are traced with (a new one after an edit other
        than a camera move)."""
        return self._tracer

    @property
    def materials(self):
        """The current material table (names, base colours, emission), on the device."""
        return self._scene.materials

    @property
    def spp(self) -> int:
        """Samples every pixel has since the last reset."""
        return self._done_spp

    @property
    def render_seconds(self) -> float:
        """Time spent tracing batches since the last reset."""
        return self._seconds

    @property
    def graph_counts(self) -> dict[str, int]:
        """CUDA graphs captured and replayed by the current tracer (zeros without graphs)."""
        g = self._graphs
        return {"captures": g.captures if g else 0, "replays": g.replays if g else 0}

    @property
    def graph_failure(self) -> str | None:
        """Why the first failed CUDA graph capture failed, after which the batches of that
        size are traced eagerly (None while graphs work, or where there are none)."""
        return self._graphs.failed if self._graphs is not None else None

    @property
    def samples_per_second(self) -> float:
        return self._samples / self._seconds if self._seconds > 0 else 0.0

    # ---- edits --------------------------------------------------------------------------------
    def reset(self) -> None:
        """Drop every sample; the next batch starts again at sample 0."""
        self.film = Film(self.width, self.height, self.device, self.dtype)
        self._next_sample, self._next_pixel = 0, 0
        self._done_spp, self._samples, self._seconds = 0, 0, 0.0
        self.generation += 1

    def set_camera(self, pose: CameraPose) -> bool:
        """Move the camera (world coordinates); returns whether it moved (and the film reset)."""
        eye, lookat, up = (_finite3(v, f"camera {k}") for k, v in
                           (("eye", pose.eye), ("lookat", pose.lookat), ("up", pose.up)))
        if not (0.0 < float(pose.fov_y) < 180.0):
            raise ConfigError(f"camera fov_y must lie in (0, 180) degrees, got {pose.fov_y!r}")
        pose = CameraPose(eye, lookat, up, float(pose.fov_y))
        if pose.close_to(self.pose):
            return False
        s = self.shift
        try:
            cam = dataclasses.replace(self._scene.camera, eye=tuple(e - o for e, o in zip(eye, s)),
                                      lookat=tuple(e - o for e, o in zip(lookat, s)), up=up, fov_y=pose.fov_y)
        except ValueError as e:  # the camera's own checks: eye == lookat, up along the view
            raise ConfigError(f"camera: {e}") from None
        self.pose = pose
        self._scene = dataclasses.replace(self._scene, camera=cam)
        # The same tracer and graphs: a camera being dragged replays the captured batches
        # with the new placement written into the tracer's camera constants.
        self._tracer.set_camera(cam)
        self.reset()
        return True

    def set_resolution(self, width: int, height: int) -> bool:
        """Render ``width`` x ``height`` pixels from now on; returns whether that changed."""
        if (int(width), int(height)) == (self.width, self.height):
            return False
        self._set_size(int(width), int(height))
        self._rebuild()
        return True

    def set_material(self, index: int, *, base_color=None, emission=None) -> None:
        """Change material ``index``'s base colour (linear RGB in [0, 1]) and/or emission
        (linear RGB >= 0); the scene's own value checks apply."""
        mat = self._scene.materials
        if not 0 <= int(index) < len(mat):
            raise ConfigError(f"material index {index} out of range (the scene has {len(mat)})")
        changes = {}
        for key, value in (("base_color", base_color), ("emission", emission)):
            if value is not None:
                col = getattr(mat, key).detach().clone()
                col[int(index)] = torch.tensor(_finite3(value, f"material {index} {key}"), dtype=col.dtype,
                                               device=col.device)
                changes[key] = col
        if not changes:
            return
        scene = dataclasses.replace(self._scene, materials=dataclasses.replace(mat, **changes))
        check_scene_values(scene)
        self._scene = scene
        self._rebuild()

    def set_integrator(self, name: str) -> None:
        """``nee`` or ``naive`` from now on."""
        if name == self.settings.integrator:
            return
        self.settings = dataclasses.replace(self.settings, integrator=name).validate()
        self._rebuild()

    def _set_size(self, width: int, height: int) -> None:
        if width < 1 or height < 1 or width * height > MAX_VIEW_PIXELS:
            raise ConfigError(f"view resolution {width}x{height}: width and height must be >= 1 and "
                              f"at most {MAX_VIEW_PIXELS} pixels in all")
        check_film_fits(width, height, self.device, self.dtype)
        cam = dataclasses.replace(self._scene.camera, width=width, height=height)
        self._scene = dataclasses.replace(self._scene, camera=cam)

    def _rebuild(self) -> None:
        # The intersector depends on the geometry alone, which no edit changes.
        self._tracer = PathTracer(self._scene, self.settings, intersector=self.accel)
        # Whole-image batches of one size repeat while nothing is edited: on CUDA they
        # replay as graphs (torchpt.graphs), one launch a batch instead of ~1000, which
        # is what keeps small batches from being bound by the host. An edit other than a
        # camera move builds a new tracer, and with it new graphs.
        self._graphs = graphed_trace(self._tracer, capture_lock=self.device_lock)
        self.reset()

    # ---- rendering ----------------------------------------------------------------------------
    def step(self, max_spp: int | None = None) -> float:
        """Trace one batch (at most ``max_spp`` samples per pixel) and add it to the film;
        returns its wall time in seconds (the device is synchronised, so the time is
        the batch's own)."""
        hw = self.width * self.height
        paths = memory_budget_mb(self.settings, self.device) * 2**20 // self.settings.tracer.bytes_per_path
        if paths < hw:  # a tile of one sample: the pixels from _next_pixel on
            n, p0 = 1, self._next_pixel
            p1 = min(hw, p0 + max(self.settings.tracer.min_tile_pixels, int(paths)))
        else:
            n, p0, p1 = max(1, min(self.batch_spp, int(paths // hw), max_spp or self.batch_spp)), 0, hw
        s0, dev = self._next_sample, self.device
        t0 = time.perf_counter()
        with torch.no_grad():
            pixel = torch.arange(p0, p1, device=dev).repeat(n)
            sample = s0 + torch.arange(n, device=dev).repeat_interleave(p1 - p0)
            trace = self._graphs.trace if self._graphs is not None and (p0, p1) == (0, hw) else self._tracer.trace
            batch = trace(pixel, sample, holds_sample0=(s0 == 0), pixels=(p0, p1))
            self.film.add(batch, n)
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        dt = time.perf_counter() - t0
        self._samples += n * (p1 - p0)
        self._seconds += dt
        if p1 == hw:
            self._next_sample, self._next_pixel, self._done_spp = s0 + n, 0, s0 + n
        else:
            self._next_pixel = p1
        return dt

    def snapshot(self) -> RenderResult:
        """The image so far, as ``torchpt.render`` returns it (fresh tensors: later batches
        do not change them). Positions are in world coordinates."""
        with torch.no_grad():
            aovs = self.film.aovs()
            if any(self.shift):
                shift = torch.tensor(self.shift, device=self.device, dtype=aovs["position"].dtype)
                aovs["position"] = torch.where(aovs["depth"] > 0, aovs["position"] + shift, aovs["position"])
            return RenderResult(color=self.film.color(), variance=self.film.variance(), aovs=aovs,
                                spp=self._done_spp, seed=self.settings.seed, scene_name=self.scene_name,
                                time_seconds=self._seconds, nonfinite_paths=int(self.film.nonfinite),
                                settings={**dataclasses.asdict(self.settings), "spp": self._done_spp,
                                          "device": str(self.device)})
