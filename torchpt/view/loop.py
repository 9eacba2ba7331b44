"""The viewer's two threads: one renders batches into an :class:`~torchpt.view.state.Accumulator`,
the other draws the newest accumulation and hands it to a sink (the browser page).

The render thread never waits on the sink: it publishes each batch's snapshot into a
single slot, and the presenter draws whatever is newest when it is free, so frames
that come faster than they can be drawn or sent are dropped, never queued. Edits from
the page (camera, materials, ...) are queued by key, the newest of each kind
replacing an older one, and applied by the render thread between batches.
"""

from __future__ import annotations

import collections
import dataclasses
import statistics
import threading
import time
from typing import Callable

import torch

from torchpt.api import RenderResult
from torchpt.denoise import DenoiseSettings
from torchpt.denoise.image import warm_denoiser
from torchpt.errors import TorchptError
from torchpt.view.display import Compositor, DisplaySettings, Frame
from torchpt.view.state import Accumulator, CameraPose

__all__ = ["ViewerLoop", "one_line"]

# Batch sizes double or halve towards this many seconds a batch: short enough that a
# camera move shows within a frame or two, long enough to keep the device busy.
BATCH_SECONDS = 1.0 / 20.0
MAX_BATCH_SPP = 1024


def one_line(e: BaseException) -> str:
    """An exception as one line of text (its first line; the type when it has no text)."""
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


class ViewerLoop:
    """Renders ``acc`` progressively on a background thread and calls ``sink(frame, stats)``
    with each drawn :class:`~torchpt.view.display.Frame` from another one.

    ``on_error(message)`` hears of a failed edit (the render goes on as it was) or a
    failed batch (the render pauses). ``spp_target``: stop adding samples there
    (None: never). ``max_fps`` bounds the frames drawn per second.
    """

    def __init__(self, acc: Accumulator, sink: Callable[[Frame, dict], None], *,
                 display: DisplaySettings | None = None, denoise: DenoiseSettings | None = None,
                 spp_target: int | None = None, max_fps: float = 30.0,
                 on_error: Callable[[str], None] | None = None) -> None:
        self.acc = acc
        self.sink = sink
        self.display = display or DisplaySettings()
        self.denoise = denoise or DenoiseSettings()
        self.spp_target = spp_target
        self.max_fps = float(max_fps)
        self.on_error = on_error or (lambda message: None)
        self.paused = False
        self.error: str | None = None
        self._lock = threading.Lock()
        self._edits: dict[str, Callable[[Accumulator], object]] = {}
        self._latest: tuple[RenderResult, int] | None = None
        # On CUDA the presenter draws on a stream of its own, at high priority, so that its
        # few small kernels and copies run beside the render's batch instead of queueing
        # behind it (on one stream each of a frame's waits would last a batch); it starts
        # once the event recorded after the newest snapshot has passed.
        self._ready = None  # torch.cuda.Event of the newest snapshot, written before _latest
        self._present_stream = (torch.cuda.Stream(acc.device, priority=-1)
                                if acc.device.type == "cuda" else None)
        self._published = 0       # snapshots the render thread put in the slot
        self._drawn = 0           # of those, the ones the presenter drew
        self._frames = 0          # frames handed to the sink (a redraw counts too)
        self._frame_times: collections.deque[float] = collections.deque(maxlen=64)
        self._draw_seconds: collections.deque[float] = collections.deque(maxlen=64)
        self._batches = 0
        self._wake_render = threading.Event()
        self._wake_present = threading.Event()
        self._stop = threading.Event()
        self._compositor = Compositor()
        self._threads: list[threading.Thread] = []

    # ---- life -------------------------------------------------------------------------------
    def start(self) -> "ViewerLoop":
        # On a GPU the denoised views' kernels compile meanwhile (seconds, the first time),
        # not when the view is first switched to.
        warm_denoiser(self.acc.width, self.acc.height, self.acc.device, self.denoise)
        for target, name in ((self._render_loop, "torchpt-view-render"), (self._present_loop, "torchpt-view-present")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def stop(self, timeout: float = 10.0) -> None:
        """Stop both threads (the batch in flight finishes first)."""
        self._stop.set()
        self._wake_render.set()
        self._wake_present.set()
        for t in self._threads:
            t.join(timeout)

    # ---- edits from the page ----------------------------------------------------------------
    def edit(self, key: str, change: Callable[[Accumulator], object]) -> None:
        """Apply ``change(acc)`` on the render thread before the next batch; a pending
        edit of the same ``key`` is replaced."""
        with self._lock:
            self._edits.pop(key, None)
            self._edits[key] = change
        self._wake_render.set()

    def set_camera(self, pose: CameraPose) -> None:
        self.edit("camera", lambda acc: acc.set_camera(pose))

    def set_resolution(self, width: int, height: int) -> None:
        self.edit("resolution", lambda acc: acc.set_resolution(width, height))

    def set_material(self, index: int, *, base_color=None, emission=None) -> None:
        if base_color is not None:
            self.edit(f"material {index} base_color", lambda acc: acc.set_material(index, base_color=base_color))
        if emission is not None:
            self.edit(f"material {index} emission", lambda acc: acc.set_material(index, emission=emission))

    def set_integrator(self, name: str) -> None:
        self.edit("integrator", lambda acc: acc.set_integrator(name))

    def restart(self) -> None:
        self.edit("reset", lambda acc: acc.reset())

    def set_paused(self, paused: bool) -> None:
        self.paused = bool(paused)
        if not paused:
            self.error = None
        self._wake_render.set()
        self._wake_present.set()  # the status line says so

    def set_spp_target(self, spp: int | None) -> None:
        self.spp_target = None if not spp else int(spp)
        self._wake_render.set()

    def set_display(self, **changes) -> None:
        """Change how frames are drawn (see :class:`DisplaySettings`); redraws at once."""
        self.display = dataclasses.replace(self.display, **changes)
        self._wake_present.set()

    def set_denoise(self, settings: DenoiseSettings) -> None:
        """Filter the current accumulation with ``settings`` from the next frame on."""
        self.denoise = settings
        self._wake_present.set()

    # ---- what it is doing -------------------------------------------------------------------
    @property
    def latest(self) -> tuple[RenderResult, int] | None:
        """The newest snapshot and its generation (None before the first batch)."""
        return self._latest

    def done(self) -> bool:
        return self.spp_target is not None and self.acc.spp >= self.spp_target

    def stats(self) -> dict:
        acc, now = self.acc, time.perf_counter()
        recent = [t for t in self._frame_times if now - t <= 1.0]
        return {"spp": acc.spp, "spp_target": self.spp_target, "seconds": acc.render_seconds,
                "samples_per_second": acc.samples_per_second, "batches": self._batches, "batch_spp": acc.batch_spp,
                "frames": self._frames, "dropped": self._published - self._drawn, "fps": float(len(recent)),
                "draw_seconds": statistics.median(self._draw_seconds) if self._draw_seconds else 0.0,
                "paused": self.paused, "done": self.done(), "error": self.error, "width": acc.width,
                "height": acc.height, "integrator": acc.settings.integrator}

    def wait_for(self, condition: Callable[[dict], bool], timeout: float) -> bool:
        """Poll :meth:`stats` until ``condition(stats)`` holds; False after ``timeout`` seconds."""
        end = time.perf_counter() + timeout
        while time.perf_counter() < end:
            if condition(self.stats()):
                return True
            time.sleep(0.01)
        return condition(self.stats())

    # ---- threads ----------------------------------------------------------------------------
    def _apply_edits(self) -> None:
        with self._lock:
            edits, self._edits = list(self._edits.values()), {}
        for change in edits:
            try:
                change(self.acc)
            except TorchptError as e:  # a bad value from the page: say so, keep rendering
                self.on_error(one_line(e))
            else:
                self.error = None  # e.g. a smaller image after running out of memory: try again

    def _render_loop(self) -> None:
        acc = self.acc
        while not self._stop.is_set():
            self._apply_edits()
            if self.paused or self.error is not None or self.done():
                self._wake_render.wait(0.1)
                self._wake_render.clear()
                continue
            try:
                left = None if self.spp_target is None else self.spp_target - acc.spp
                dt = acc.step(max_spp=left)
                snapshot = (acc.snapshot(), acc.generation)
            except (TorchptError, RuntimeError, MemoryError) as e:  # out of memory, a device failure
                self.error = one_line(e)
                self.on_error(f"render stopped: {self.error}")
                self._wake_present.set()
                continue
            self._batches += 1
            if dt < BATCH_SECONDS / 2:
                acc.batch_spp = min(MAX_BATCH_SPP, acc.batch_spp * 2)
            elif dt > BATCH_SECONDS * 2:
                acc.batch_spp = max(1, acc.batch_spp // 2)
            if self._present_stream is not None:
                ready = torch.cuda.Event()
                ready.record(torch.cuda.current_stream(acc.device))  # the snapshot's stream, on its device
                self._ready = ready
            self._latest = snapshot
            self._published += 1
            self._wake_present.set()

    def _draw(self, latest: tuple[RenderResult, int]) -> Frame:
        if self._present_stream is None:
            return self._compositor.draw(latest[0], latest[1], self.display, self.denoise)
        # _ready was written before _latest: it is this snapshot's event or a later one
        ready = self._ready
        # Not while the render thread captures a CUDA graph, which a frame's copy to the
        # host or its synchronisation would spoil (captures are rare: once per batch size).
        with self.acc.device_lock, torch.cuda.stream(self._present_stream):
            if ready is not None:
                self._present_stream.wait_event(ready)
            return self._compositor.draw(latest[0], latest[1], self.display, self.denoise)

    def _present_loop(self) -> None:
        last_drawn: tuple[RenderResult, int] | None = None
        last_time = 0.0
        while not self._stop.is_set():
            if not self._wake_present.wait(0.25):
                continue  # nothing new to draw
            if self._stop.is_set():
                break
            self._wake_present.clear()
            wait = 1.0 / self.max_fps - (time.perf_counter() - last_time)
            if wait > 0 and self._stop.wait(wait):
                break
            latest = self._latest  # the newest after the wait: older ones are dropped
            if latest is None:
                continue
            t0 = time.perf_counter()
            try:
                frame = self._draw(latest)
            except (TorchptError, RuntimeError) as e:  # e.g. a denoiser setting the filter refuses
                self.on_error(f"cannot draw the frame: {one_line(e)}")
                continue
            self._draw_seconds.append(time.perf_counter() - t0)
            if latest is not last_drawn:
                self._drawn += 1
                last_drawn = latest
            last_time = time.perf_counter()
            self._frames += 1
            self._frame_times.append(last_time)
            try:
                self.sink(frame, self.stats())
            except Exception as e:  # a closed connection: the render goes on for the next client
                self.on_error(f"cannot send the frame: {one_line(e)}")
