"""``torchpt bench``: add_parser/run, the ladder's options, and the subcommands at tiny sizes."""

from __future__ import annotations

import argparse
import importlib.util
import json

import pytest
import yaml

from torchpt.bench import cli
from torchpt.cli import main as torchpt_main


def _ladder_config(tmp_path) -> str:
    cfg = {"name": "t", "device": "cpu", "scenes": ["cornell"], "resolution": [6, 6], "max_depth": 2,
           "spp": [1, 2], "warmup": False, "plots": False, "flip": False, "baseline": "naive",
           "reference": {"spp": 4, "cache": str(tmp_path / "cache")},
           "variants": {"naive": {"integrator": "naive"}, "nee": {}}}
    path = tmp_path / "t.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return str(path)


def test_add_parser_and_run(tmp_path):
    ap = argparse.ArgumentParser(prog="torchpt")
    sub = ap.add_subparsers(dest="command")
    cli.add_parser(sub)
    args = ap.parse_args(["bench", "--config", _ladder_config(tmp_path), "--out", str(tmp_path / "o"), "--quiet"])
    assert args.func(args) == 0
    data = json.loads((tmp_path / "o" / "points.json").read_text())
    assert {p["variant"] for p in data["points"]} == {"naive", "nee"}
    assert "against `naive`" in (tmp_path / "o" / "summary.md").read_text()


def test_baseline_option_replaces_the_configs(tmp_path):
    out = tmp_path / "o"
    assert torchpt_main(["bench", "--config", _ladder_config(tmp_path), "--out", str(out), "--quiet",
                         "--variants", "nee", "--baseline", "nee", "--no-plots"]) == 0
    assert "against `nee`" in (out / "summary.md").read_text()
    # the config's own baseline is not kept once another is named
    assert {p["variant"] for p in json.loads((out / "points.json").read_text())["points"]} == {"nee"}


def test_unknown_baseline_names_the_variants(tmp_path, capsys):
    assert torchpt_main(["bench", "--config", _ladder_config(tmp_path), "--baseline", "nope"]) == 2
    err = capsys.readouterr().err
    assert "--baseline 'nope'" in err and "naive, nee" in err


def test_bad_config_is_one_line_error(tmp_path, capsys):
    path = tmp_path / "bad.yaml"
    path.write_text("scenes: [cornell]\nnope: 1\n")
    assert torchpt_main(["bench", "--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert "unknown key" in err and len(err.strip().splitlines()) == 1


def test_without_config_or_subcommand_says_what_to_give(capsys):
    assert torchpt_main(["bench"]) == 2
    err = capsys.readouterr().err
    assert "--config" in err and "render, trace, stress, mitsuba" in err


def test_config_with_a_subcommand_is_an_error(tmp_path, capsys):
    assert torchpt_main(["bench", "--config", _ladder_config(tmp_path), "render"]) == 2
    assert "--config belongs to the ladder" in capsys.readouterr().err


def test_render_subcommand_tiny(tmp_path, capsys):
    out = tmp_path / "r"
    assert torchpt_main(["bench", "render", "--device", "cpu", "--resolution", "6", "--spp", "1", "--depth", "2",
                         "--repeats", "1", "--scenes", "cornell", "--variants", "sort+compact", "nosort+nocompact",
                         "--out", str(out)]) == 0
    data = json.loads((out / "bench_render.json").read_text())
    assert [r["variant"] for r in data["rows"]] == ["sort+compact", "nosort+nocompact"]
    for r in data["rows"]:
        assert r["seconds"] > 0 and r["samples_per_s"] == pytest.approx(36 / r["seconds"])
        assert r["stage_seconds"]["shade"] > 0  # the stage timer ran
    assert data["meta"]["spp"] == 1 and data["meta"]["device"] == "cpu"
    assert "| cornell | nosort+nocompact |" in capsys.readouterr().out


def test_render_subcommand_rejects_zero_spp(capsys):
    assert torchpt_main(["bench", "render", "--device", "cpu", "--spp", "0", "--scenes", "cornell"]) == 2
    assert "--spp must be at least 1" in capsys.readouterr().err


def test_trace_subcommand_tiny(tmp_path, capsys):
    out = tmp_path / "t"
    assert torchpt_main(["bench", "trace", "--device", "cpu", "--resolution", "4", "--paths", "16", "--depth", "2",
                         "--top", "3", "--stages", "--out", str(out)]) == 0
    data = json.loads((out / "trace_nee.json").read_text())
    assert data["paths"] == 16 and data["wall_ms"] > 0
    assert data["kernels"] == 0 and data["top_level_aten_ops"] > 0  # CPU: no device kernels, some aten work
    assert set(data["stage_ms"]) >= {"generate", "intersect", "shade"}
    assert "wall (median of 5, unprofiled)" in capsys.readouterr().out


@pytest.mark.skipif(importlib.util.find_spec("mitsuba") is not None, reason="mitsuba is installed")
def test_mitsuba_subcommand_without_mitsuba_says_how_to_install(capsys):
    assert torchpt_main(["bench", "mitsuba"]) == 2
    assert "pip install 'torchpt[compare]'" in capsys.readouterr().err
