"""``torchpt bench``: add_parser/run, and the script entry points."""

from __future__ import annotations

import argparse
import json

import yaml

from torchpt.bench import cli


def test_add_parser_and_run(tmp_path):
    ap = argparse.ArgumentParser(prog="torchpt")
    sub = ap.add_subparsers(dest="command")
    cli.add_parser(sub)
    cfg = {"name": "t", "device": "cpu", "scenes": ["cornell"], "resolution": [6, 6], "max_depth": 2,
           "spp": [1, 2], "warmup": False, "plots": False, "flip": False, "baseline": "naive",
           "reference": {"spp": 4, "cache": str(tmp_path / "cache")},
           "variants": {"naive": {"integrator": "naive"}, "nee": {}}}
    path = tmp_path / "t.yaml"
    path.write_text(yaml.safe_dump(cfg))
    args = ap.parse_args(["bench", "--config", str(path), "--out", str(tmp_path / "o"), "--quiet"])
    assert args.func(args) == 0
    data = json.loads((tmp_path / "o" / "points.json").read_text())
    assert {p["variant"] for p in data["points"]} == {"naive", "nee"}


def test_bad_config_is_one_line_error(tmp_path, capsys):
    path = tmp_path / "bad.yaml"
    path.write_text("scenes: [cornell]\nnope: 1\n")
    assert cli.main(["--config", str(path)]) == 2
    assert "unknown key" in capsys.readouterr().err
