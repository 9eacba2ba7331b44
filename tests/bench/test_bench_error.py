"""The error ladder: metrics, read-offs, config, reference cache, outputs."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from torchpt.bench import error as E
from torchpt.bench import readoffs as R
from torchpt.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]


def tiny_config(tmp_path: Path, **over) -> E.BenchConfig:
    data = {"name": "tiny", "device": "cpu", "scenes": ["cornell"], "resolution": [8, 8], "max_depth": 3,
            "spp": [1, 2], "warmup": False, "baseline": "naive", "plots": False, "flip": False,
            "reference": {"spp": 8, "cache": str(tmp_path / "cache")}, "out": str(tmp_path / "out"),
            "variants": {"naive": {"integrator": "naive"}, "nee": {"integrator": "nee"}}}
    data.update(over)
    return E.parse_bench_config(data, "tiny")


class TestMetrics:
    def test_relmse(self):
        ref = torch.full((4, 4, 3), 1.0)
        assert E.relmse(ref, ref) == 0.0
        assert E.relmse(ref * 1.1, ref) == pytest.approx(0.01 / (1 + E.RELMSE_EPS), rel=1e-6)

    def test_psnr_ssim(self):
        ref = torch.rand(16, 16, 3, generator=torch.Generator().manual_seed(0))
        psnr, ssim = E.psnr_ssim(ref + 0.01, ref)
        assert 30 < psnr < 50 and 0.9 < ssim <= 1.0
        psnr2, ssim2 = E.psnr_ssim(ref + 0.1, ref)
        assert psnr2 < psnr and ssim2 < ssim

    def test_metrics_dict(self):
        ref = torch.rand(12, 12, 3, generator=torch.Generator().manual_seed(1))
        m = E.metrics(ref * 0.9, ref, use_flip=False)
        assert set(m) == {"relmse", "psnr", "ssim", "flip"} and m["flip"] is None


class TestReadoffs:
    @staticmethod
    def points():
        pts = []
        for spp in (1, 2, 4, 8):  # baseline: error 1/spp, 1 s per spp; fast: 4x cheaper, same error per spp
            pts.append({"scene": "s", "variant": "base", "spp": spp, "time_s": float(spp), "relmse": 1.0 / spp})
            pts.append({"scene": "s", "variant": "fast", "spp": spp, "time_s": spp / 4.0, "relmse": 1.0 / spp})
        return pts

    def test_speedup_and_error_ratio(self):
        rows = {r["variant"]: r for r in R.readoffs(self.points(), "base")}
        assert rows["base"]["speedup"] == pytest.approx(1.0)
        fast = rows["fast"]
        assert fast["speedup"] == pytest.approx(4.0)
        assert fast["time_flag"] == ""
        assert fast["error_ratio"] == pytest.approx(4.0)  # at 8 s the fast variant is extrapolated
        assert fast["error_flag"] == "~"

    def test_fit_time_smooths_noise(self):
        a, b = R.fit_time([1, 2, 4, 8], [1.1, 1.9, 4.2, 7.9])
        assert a >= 0 and b == pytest.approx(1.0, rel=0.1)
        pts = [{"scene": "s", "variant": "v", "spp": n, "time_s": t, "relmse": 1.0 / n}
               for n, t in ((1, 0.5), (2, 0.2), (4, 0.9), (8, 1.6))]
        times = [c[0] for c in R.curve_points(pts, "s", "v")]
        assert times == sorted(times)

    def test_a_time_spike_is_left_out_of_the_fit(self):
        # the shape of an H100 run: launch-bound at low spp, linear above, and one recompile
        # (2.3 s at 2 spp) that flattened the least-squares line to a constant
        spp = [1, 2, 4, 8, 16, 32, 64, 128, 256, 512]
        ms = [52.9, 2316.2, 54.1, 52.8, 52.2, 56.1, 59.5, 107.5, 199.7, 373.2]
        assert R.time_spikes([t / 1e3 for t in ms]) == [1]
        assert R.time_spikes([1.0, 1.4, 1.0, 2.0]) == []  # noise within 1.5x stays
        pts = [{"scene": "s", "variant": "v", "spp": n, "time_s": t / 1e3, "relmse": 1.0 / n} for n, t in zip(spp, ms)]
        clean = [p for p in pts if p["spp"] != 2]
        assert [c[0] for c in R.curve_points(pts, "s", "v")][-1] == pytest.approx([c[0] for c in R.curve_points(clean, "s", "v")][-1])
        assert R.curve_points(pts, "s", "v")[-1][0] == pytest.approx(0.3657, rel=1e-3)  # not the flat 0.332

    def test_flags(self):
        curve = [(1.0, 1.0, 1), (2.0, 0.5, 2)]
        assert R.time_at_error(curve, 2.0) == (1.0, "<=")
        t, f = R.time_at_error(curve, 0.25)
        assert f == "~" and t == pytest.approx(4.0)
        t, f = R.time_at_error(curve, 0.7071067811865476)
        assert f == "" and t == pytest.approx(math.sqrt(2))

    def test_summary_sentence(self):
        res = {"config": "c", "points": [dict(p, psnr=1.0, ssim=0.5, samples_per_s=1.0) for p in self.points()],
               "references": {}, "skipped": {}, "machine": E.machine_info("cpu")}
        md = R.summary_markdown(res, "base")
        assert ("**fast** is 4.00× faster than base at base's relMSE of 1.250e-01: base needs 8000.0 ms (8 spp), "
                "fast 2000.0 ms.") in md
        assert "its relMSE is 4.00× lower than base's: 3.125e-02 (extrapolated) against 1.250e-01." in md
        assert "| base | 8 |" in md and "| baseline |" in md and "**base**" not in md  # no read-off of itself

    def test_sentences_say_slower_and_bounds_plainly(self):
        pts = self.points()
        for spp in (1, 2, 4, 8):
            pts.append({"scene": "s", "variant": "slow", "spp": spp, "time_s": 4.0 * spp, "relmse": 1.0 / spp})
            pts.append({"scene": "s", "variant": "early", "spp": spp, "time_s": 30 + 2.0 * spp, "relmse": 0.01 / spp})
        rows = {r["variant"]: r for r in R.readoffs(pts, "base")}
        assert rows["base"]["speedup"] == 1.0 and rows["base"]["error_ratio"] == 1.0
        slow = R.readoff_sentence(rows["slow"])
        assert "**slow** is 4.00× slower than base" in slow and "4.00× higher than base's" in slow
        early = R.readoff_sentence(rows["early"])
        assert "at most 4.00× slower than base" in early and "cannot tell" in early
        for text in (slow, early):
            assert "<=" not in text and "≥" not in text and "speed-up" not in text


class TestConfig:
    def test_unknown_key(self, tmp_path):
        with pytest.raises(ConfigError, match="unknown key"):
            E.parse_bench_config({"scenes": ["cornell"], "bogus": 1})

    def test_bad_variant_and_baseline(self):
        with pytest.raises(ConfigError, match="variants.x"):
            E.parse_bench_config({"variants": {"x": {"integrator": "magic"}}, "baseline": "x"})
        with pytest.raises(ConfigError, match="baseline"):
            E.parse_bench_config({"variants": {"nee": {}}, "baseline": "naive"})

    @pytest.mark.parametrize("data, words", [
        ({"spp": "cuda"}, r"spp: invalid value 'cuda' \(expected a list\)"),
        ({"spp": [1, "x"]}, r"spp\[1\]: invalid value 'x'"),
        ({"spp": []}, r"spp: the ladder must be non-empty"),
        ({"scenes": "cornell"}, r"scenes: invalid value 'cornell' \(expected a list\)"),
        ({"resolution": "8x0"}, r"resolution: invalid value '8x0'"),
        ({"repeats": 0}, r"repeats: must be >= 1"),
        ({"warmup": [1, 2]}, r"warmup: invalid value \[1, 2\]"),
        ({"reference": 3.0}, r"reference: expected a mapping"),
        ({"reference": {"spp": "abc"}}, r"reference\.spp: invalid value 'abc'"),
        ({"reference": {"integrator": "magic"}}, r"reference\.integrator: expected one of"),
        ({"seed": 10**40}, r"seed: seed must be an integer in \[0, 2\*\*32\)"),
        ({"tonemap": "filmic"}, r"tonemap mode must be one of"),
        ({"baseline": ["naive"]}, r"baseline: invalid value \['naive'\]"),
        ({"variants": {"naive": 1.5}}, r"variants\.naive: expected a mapping of render settings"),
        ({"variants": {"naive": {"max_spp": 0}}}, r"variants\.naive: max_spp must be an integer >= 1"),
        ({"variants": {"naive": {"denoise": 5}}}, r"variants\.naive: denoise must be true, false or a mapping"),
        ({"variants": {"naive": {"denoise": {"levls": 3}}}}, r"variants\.naive: denoise: unknown key\(s\) \['levls'\]"),
        ({"stress": {"spp": "abc"}}, r"stress\.spp: invalid value 'abc'"),
        ({"stress": {"bogus": 1}}, r"stress: unknown key\(s\) \['bogus'\]"),
        ({"mitsuba": {"resolution": "abc"}}, r"mitsuba\.resolution: invalid value 'abc'"),
    ])
    def test_bad_values_name_the_source_and_key(self, data, words):
        with pytest.raises(ConfigError, match=r"^tiny: " + words):
            E.parse_bench_config(data, "tiny")

    def test_section_values_are_coerced(self):
        cfg = E.parse_bench_config({"resolution": 16, "stress": {"resolution": 8, "spp": 4},
                                    "mitsuba": {"resolution": 32, "scenes": ["cornell"]}}, "tiny")
        assert cfg.resolution == (16, 16) and cfg.stress == {"resolution": 8, "spp": 4}
        assert cfg.mitsuba == {"resolution": (32, 32), "scenes": ["cornell"]}

    @pytest.mark.parametrize("name", sorted(p.name for p in (ROOT / "configs" / "bench").glob("*.yaml")))
    def test_shipped_configs_parse(self, name):
        cfg = E.load_bench_config(ROOT / "configs" / "bench" / name)
        assert cfg.spp == sorted(cfg.spp) and cfg.baseline in cfg.variants

    def test_denoise_variant(self):
        s, den = E.variant_settings({"integrator": "nee", "denoise": {"levels": 3}, "sort_materials": False})
        assert s.integrator == "nee" and not s.sort_materials and den == {"levels": 3}
        assert E.variant_settings({"denoise": True})[1] == {}


class TestReference:
    def test_cache_hit_and_key(self, tmp_path):
        scene = E.prepare_scene("cornell", (6, 6))
        ref = E.ReferenceSpec(spp=2, cache=str(tmp_path))
        img, meta = E.reference_image(scene, ref, "cpu", 2, log=lambda s: None)
        assert not meta["cache_hit"] and img.shape == (6, 6, 3)
        img2, meta2 = E.reference_image(scene, ref, "cpu", 2, log=lambda s: None)
        assert meta2["cache_hit"] and torch.equal(img, img2)
        k = E.reference_key(scene, ref, 2)
        assert E.reference_key(scene, E.ReferenceSpec(spp=4), 2) != k
        assert E.reference_key(scene, ref, 3) != k
        scene.materials.base_color[1, 0] = 0.5
        assert E.reference_key(scene, ref, 2) != k
        other = E.prepare_scene("cornell", (6, 7))
        assert E.scene_hash(other) != E.scene_hash(E.prepare_scene("cornell", (6, 6)))

    def test_interrupted_reference_is_not_cached(self, tmp_path, monkeypatch):
        import torchpt.api as api

        scene = E.prepare_scene("cornell", (6, 6))
        calls = []

        def ctrl_c_in_the_second_batch(done, total):
            calls.append(done)
            if len(calls) == 2:
                raise KeyboardInterrupt

        real = api.render
        monkeypatch.setattr(api, "render", lambda *a, **k: real(*a, progress=ctrl_c_in_the_second_batch, **k))
        ref = E.ReferenceSpec(spp=8, cache=str(tmp_path), batch_spp=2)
        with pytest.raises(KeyboardInterrupt):
            E.reference_image(scene, ref, "cpu", 2, log=lambda s: None)
        assert len(calls) == 2 and not list(tmp_path.iterdir())  # a partial render is no reference


def test_run_bench_writes_outputs(tmp_path):
    cfg = tiny_config(tmp_path, variants={"naive": {"integrator": "naive"}, "nee": {"integrator": "nee"},
                                          "nee+dn": {"integrator": "nee", "denoise": {}}})
    said = []
    res = E.run_bench(cfg, log=said.append)
    out = Path(cfg.out)
    assert any(line.startswith("cornell: nee ") and "naive's relMSE of " in line for line in said)
    pts = json.loads((out / "points.json").read_text())["points"]
    n_variants = 3 if E.get_atrous() is not None else 2
    assert len(pts) == 2 * n_variants
    for p in pts:
        assert p["time_s"] == pytest.approx(p["render_s"] + p["denoise_s"])
        assert p["relmse"] >= 0 and math.isfinite(p["psnr"]) and p["nonfinite_paths"] == 0
    header = (out / "points.csv").read_text().splitlines()[0]
    assert "relmse" in header and "denoise_s" in header
    md = (out / "summary.md").read_text()
    assert "## cornell" in md and "× faster" in md
    if n_variants == 2:
        assert "nee+dn" in res["skipped"]


def test_ladder_variants_take_turns(tmp_path, monkeypatch):
    # Each repeat of a point times every variant once before the next repeat starts, so a
    # slow spell of the machine lands on all of them; max_spp still caps a variant.
    order = []
    real = E.timed_render

    def spy(scene, spp, seed, device, settings):
        order.append((spp, settings.integrator))
        return real(scene, spp, seed, device, settings)

    monkeypatch.setattr(E, "timed_render", spy)
    cfg = tiny_config(tmp_path, variants={"naive": {"integrator": "naive"},
                                          "nee": {"integrator": "nee", "max_spp": 1}})
    cfg.repeats, cfg.warmup = 2, False
    res = E.run_ladder(cfg, log=lambda s: None)
    assert order[0] == (8, "nee")  # the reference
    assert order[1:] == [(1, "naive"), (1, "nee"), (1, "naive"), (1, "nee"), (2, "naive"), (2, "naive")]
    assert [(p["spp"], p["variant"]) for p in res["points"]] == [(1, "naive"), (1, "nee"), (2, "naive")]
