"""How a render is cut into batches: growing batches, pixel tiles for large images,
per-pixel sample counts, and the memory check for the image buffers."""

import pytest
import torch

import torchpt
from torchpt.api import check_film_fits, plan_batches
from torchpt.config import RenderSettings
from torchpt.errors import ConfigError
from torchpt.film import Film
from torchpt.options import TracerOptions
from scenes_for_tests import cornell


def _render(scene, spp, **kw):
    return torchpt.render(scene, spp=spp, settings=RenderSettings(**kw))


def test_batches_start_small_and_double_to_the_cap():
    s = RenderSettings()
    plan = list(plan_batches(64, 64, 4096, s, "cpu"))
    sizes = [n for _, n, _, _ in plan]
    # 2^19 paths first (128 spp of 64x64), then doubling to the cap (256 spp of 1 KiB
    # paths in the 1 GiB budget).
    assert sizes[:3] == [128, 256, 256] and max(sizes) == 256
    assert sum(sizes) == 4096 and all(p0 == 0 and p1 == 64 * 64 for _, _, p0, p1 in plan)
    assert [s0 for s0, *_ in plan] == [sum(sizes[:i]) for i in range(len(sizes))]
    fixed = [n for _, n, _, _ in plan_batches(64, 64, 10, RenderSettings(batch_spp=4), "cpu")]
    assert fixed == [4, 4, 2]


def test_large_images_are_tiled_within_the_memory_budget():
    tracer = TracerOptions(min_tile_pixels=1)
    plan = list(plan_batches(2000, 1000, 2, RenderSettings(memory_budget_mb=512, tracer=tracer), "cpu"))
    tile = 512 * 2**20 // tracer.bytes_per_path
    assert all(n == 1 and p1 - p0 <= tile for _, n, p0, p1 in plan)
    # every pixel once per pass, passes in order
    for s in range(2):
        ranges = [(p0, p1) for s0, _, p0, p1 in plan if s0 == s]
        assert ranges[0][0] == 0 and ranges[-1][1] == 2_000_000
        assert all(a[1] == b[0] for a, b in zip(ranges, ranges[1:]))


def test_tiled_render_equals_the_untiled_one():
    scene = cornell(24, 20, glass=True)
    whole = _render(scene, 3, batch_spp=3)
    # 1 MiB of 100 paths: 5 tiles a pass
    tiled = _render(scene, 3, memory_budget_mb=1, tracer=TracerOptions(min_tile_pixels=1, bytes_per_path=2**20 // 100))
    assert tiled.spp == 3
    torch.testing.assert_close(tiled.color, whole.color, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(tiled.variance, whole.variance, atol=1e-5, rtol=1e-4)
    for k in whole.aovs:
        torch.testing.assert_close(tiled.aovs[k], whole.aovs[k], atol=1e-5, rtol=1e-5, msg=k)


def test_interrupted_tiled_render_keeps_every_finished_tile():
    scene = cornell(24, 20)
    one, two = _render(scene, 1, batch_spp=1), _render(scene, 2, batch_spp=2)
    tracer = TracerOptions(min_tile_pixels=1, bytes_per_path=2**20 // 200)  # 200 pixels a tile: 3 a pass
    seen = []

    def progress(done, total):
        seen.append(done)
        if len(seen) == 4:  # a whole pass and the first tile of the second
            raise KeyboardInterrupt

    r = torchpt.render(scene, spp=8, settings=RenderSettings(memory_budget_mb=1, tracer=tracer), progress=progress)
    assert r.interrupted and r.spp == 1
    assert seen[2] == 1 and 1 < seen[3] < 2  # progress counts tiles as fractions of a pass
    got, a, b = (x.color.reshape(-1, 3) for x in (r, one, two))
    torch.testing.assert_close(got[:200], b[:200], atol=1e-5, rtol=1e-5)  # two samples there
    torch.testing.assert_close(got[200:], a[200:], atol=1e-5, rtol=1e-5)  # one elsewhere


def test_a_film_too_large_for_memory_is_a_clear_error():
    with pytest.raises(ConfigError, match=r"resolution 100000x100000 needs .* GiB"):
        check_film_fits(100000, 100000, torch.device("cpu"), torch.float32)
    check_film_fits(64, 64, torch.device("cpu"), torch.float32)
    assert Film.bytes_per_pixel(torch.float32) == (3 + 3 + 10 + 1) * 4 + 8
