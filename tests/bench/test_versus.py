"""The torchpt-against-Mitsuba efficiency table, CI-sized on the CPU (skipped without mitsuba)."""

import argparse
import json
import math

import pytest

from torchpt.bench.cli import fill_bench_parser, run
from torchpt.bench.error import load_bench_config

CONFIG = "configs/bench/cpu-vs-mitsuba-smoke.yaml"


def test_gpu_config_parses_with_its_four_scenes():
    cfg = load_bench_config("configs/bench/gpu-vs-mitsuba.yaml")
    assert not cfg.ladder and len(cfg.versus["scenes"]) == 4 and cfg.versus["resolution"] == (512, 512)
    assert set(cfg.versus["variants"]) == {"eager", "compile", "compile-b8", "compile-b8-nographs"}


def test_cpu_smoke_table(tmp_path, monkeypatch):
    pytest.importorskip("mitsuba")
    monkeypatch.chdir(__import__("pathlib").Path(__file__).resolve().parents[2])
    args = fill_bench_parser(argparse.ArgumentParser()).parse_args(["--config", CONFIG, "--out", str(tmp_path), "--quiet"])
    assert run(args) == 0
    result = json.loads((tmp_path / "versus" / "versus_mitsuba.json").read_text())
    assert [r["scene"] for r in result["rows"]] == ["cornell", "cornell-spheres"]
    for r in result["rows"]:
        t, m = r["torchpt"], r["mitsuba"]
        assert t["msamples_per_s"] > 0 and m["msamples_per_s"] > 0 and math.isfinite(r["efficiency_ratio"])
        # Both images are the scene: nearer the reference than a black image is (a flipped
        # camera, a lost light or a wrong conversion would not be).
        assert t["relmse"] < m["black_relmse"] and m["relmse"] < m["black_relmse"]
        # Steady times are the fastest of the rounds in which the renderers took turns.
        assert r["rounds"] == 2 and len(t["round_s"]) == len(m["round_s"]) == 2
        assert t["render_s"] == min(t["round_s"]) and m["render_s"] == min(m["round_s"])
    assert "efficiency ratio" in (tmp_path / "versus" / "versus_mitsuba.md").read_text()


@pytest.mark.parametrize("rounds", [0, -1, 1.5, True, "3"])
def test_rounds_must_be_a_positive_integer(rounds):
    pytest.importorskip("mitsuba")
    from torchpt.bench.versus import run_versus
    from torchpt.errors import ConfigError

    with pytest.raises(ConfigError, match="versus.rounds must be a positive integer"):
        run_versus(["cornell"], resolution=(8, 8), spp=1, ref_spp=1, device="cpu", rounds=rounds)
