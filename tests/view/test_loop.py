"""The viewer's threads: progressive frames, resets on edits, denoising of the current
state while paused, and frames dropped (not queued) behind a slow page."""

from __future__ import annotations

import dataclasses
import threading
import time

import pytest

import torchpt
from torchpt.denoise import DenoiseSettings
from torchpt.view import Accumulator, CameraPose, DisplaySettings, ViewerLoop

TIMEOUT = 60.0  # generous: the machine may be busy; the waits end as soon as the condition holds


def small_scene():
    s = torchpt.load_scene("cornell")
    s.camera = dataclasses.replace(s.camera, width=16, height=12)
    return s


class Sink:
    def __init__(self, delay: float = 0.0) -> None:
        self.frames, self.stats, self.delay = [], [], delay
        self.lock = threading.Lock()

    def __call__(self, frame, stats) -> None:
        time.sleep(self.delay)
        with self.lock:
            self.frames.append(frame)
            self.stats.append(stats)

    def last(self):
        with self.lock:
            return self.frames[-1] if self.frames else None


@pytest.fixture
def loop_and_sink():
    sink = Sink()
    loop = ViewerLoop(Accumulator(small_scene(), device="cpu"), sink, max_fps=200)
    yield loop, sink
    loop.stop()


def test_frames_show_the_growing_accumulation(loop_and_sink):
    loop, sink = loop_and_sink
    loop.start()
    assert loop.wait_for(lambda s: s["spp"] >= 3 and s["frames"] >= 2, TIMEOUT)
    spps = [f.spp for f in list(sink.frames)]
    assert spps == sorted(spps) and spps[-1] >= 1
    assert all(f.nonfinite == 0 for f in sink.frames)


def test_camera_edit_resets_the_render(loop_and_sink):
    loop, sink = loop_and_sink
    loop.start()
    assert loop.wait_for(lambda s: s["spp"] >= 2, TIMEOUT)
    gen = loop.latest[1]
    loop.set_camera(CameraPose((1.0, 5.0, 9.0), (0.0, 5.0, 0.0), (0.0, 1.0, 0.0), 70.0))
    assert loop.wait_for(lambda s: loop.latest[1] > gen, TIMEOUT)
    result, new_gen = loop.latest
    assert new_gen == gen + 1 and result.spp >= 1
    assert loop.acc.pose.eye == (1.0, 5.0, 9.0)


def test_spp_target_stops_exactly_there(loop_and_sink):
    loop, _ = loop_and_sink
    loop.acc.batch_spp = 4
    loop.set_spp_target(3)
    loop.start()
    assert loop.wait_for(lambda s: s["done"], TIMEOUT)
    time.sleep(0.3)
    assert loop.acc.spp == 3


def test_denoiser_change_redraws_the_paused_accumulation(loop_and_sink):
    loop, sink = loop_and_sink
    loop.set_display(view="denoised")
    loop.set_denoise(DenoiseSettings(phi_color=0.001))
    loop.start()
    assert loop.wait_for(lambda s: s["spp"] >= 2 and s["frames"] >= 1, TIMEOUT)
    loop.set_paused(True)
    time.sleep(0.5)  # the batch in flight lands
    spp, n = loop.acc.spp, len(sink.frames)
    before = sink.last()
    loop.set_denoise(DenoiseSettings(phi_color=1000.0))
    assert loop.wait_for(lambda s: len(sink.frames) > n and sink.last().mean != before.mean, TIMEOUT)
    after = sink.last()
    assert after.spp == before.spp == spp == loop.acc.spp  # no sample added, none dropped
    assert after.generation == before.generation and after.nonfinite == 0


def test_a_slow_page_drops_frames_and_never_holds_the_render():
    sink = Sink(delay=0.6)
    loop = ViewerLoop(Accumulator(small_scene(), device="cpu"), sink, max_fps=200)
    loop.acc.batch_spp = 1
    try:
        loop.start()
        assert loop.wait_for(lambda s: s["batches"] >= 6, TIMEOUT)
        stats = loop.stats()
        assert stats["dropped"] > 0 and stats["frames"] < stats["batches"]
    finally:
        loop.stop()
    # Frames come in render order, each showing the newest snapshot when drawn.
    spps = [f.spp for f in sink.frames]
    assert spps == sorted(spps)


def test_a_bad_edit_is_reported_and_the_render_goes_on(loop_and_sink):
    loop, _ = loop_and_sink
    errors = []
    loop.on_error = errors.append
    loop.start()
    loop.set_camera(CameraPose((0.0, 5.0, 1.0), (0.0, 5.0, 1.0), (0.0, 1.0, 0.0), 60.0))
    assert loop.wait_for(lambda s: errors and s["spp"] >= 1, TIMEOUT)
    assert "coincide" in errors[0]
    assert loop.error is None


def test_display_settings_are_checked(loop_and_sink):
    loop, _ = loop_and_sink
    with pytest.raises(torchpt.TorchptError):
        loop.set_display(view="nope")
    assert loop.display == DisplaySettings()
