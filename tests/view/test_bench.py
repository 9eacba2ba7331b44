"""The viewer's headless frame-rate benchmark: its cases run and report sane rows."""

from __future__ import annotations

import json
import math

import torchpt
from torchpt.view.bench import orbit_camera, benchmark, format_table, write_json
from torchpt.view.state import CameraPose


def test_orbit_turns_about_the_up_axis():
    pose = CameraPose((0.0, 5.0, 10.0), (0.0, 5.0, 0.0), (0.0, 1.0, 0.0), 45.0)
    turned = orbit_camera(pose, 90.0)
    assert math.dist(turned.eye, (10.0, 5.0, 0.0)) < 1e-9 or math.dist(turned.eye, (-10.0, 5.0, 0.0)) < 1e-9
    assert turned.lookat == pose.lookat


def test_benchmark_rows(tmp_path):
    rows = benchmark(torchpt.load_scene("cornell"), device="cpu", resolution=(12, 8), frames=2, timeout=60)
    assert [r["case"] for r in rows] == ["beauty", "denoised", "orbit"]
    for r in rows:
        assert r["frames"] >= 2 and r["fps"] > 0 and (r["width"], r["height"]) == (12, 8)
    # While orbiting every frame starts afresh: at most one batch's samples (a batch size
    # halves at most once after its batch), however many frames went by.
    assert rows[2]["spp"] <= 2 * rows[2]["batch_spp"]
    assert rows[0]["spp"] >= rows[0]["frames"]  # accumulating: at least a sample per frame
    # Where a frame's time goes: only the denoised case filters, within its draw time.
    assert all(r["draw_ms"] > 0 for r in rows)
    assert rows[0]["denoise_ms"] == 0 == rows[2]["denoise_ms"]
    assert 0 < rows[1]["denoise_ms"] <= rows[1]["draw_ms"] * 1.5 + 1
    assert "orbit" in format_table(rows, "cpu")
    # No graphs on a CPU: nothing captured, nothing failed, and the table says nothing of it.
    assert all(r["graph_captures"] == 0 and r["graph_failure"] is None for r in rows)
    assert "capture failed" not in format_table(rows, "cpu")
    failed = [dict(rows[0], graph_failure="operation not permitted when stream is capturing")] * 2
    assert format_table(failed, "cpu").count("CUDA graph capture failed (operation not permitted") == 1
    write_json(tmp_path / "fps.json", rows, "cpu")
    assert json.loads((tmp_path / "fps.json").read_text())["rows"][0]["case"] == "beauty"
