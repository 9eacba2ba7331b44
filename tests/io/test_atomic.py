"""Atomic outputs: a failed or interrupted write leaves the old file and no temporary."""

from __future__ import annotations

import os
import stat

import pytest

from torchpt.bench import readoffs as R
from torchpt.errors import TorchptError
from torchpt.io.atomic import atomic_path, write_text_atomic


def test_failure_inside_keeps_old_file_and_no_temp(tmp_path):
    p = tmp_path / "table.json"
    write_text_atomic(p, "old")
    with pytest.raises(KeyboardInterrupt):
        with atomic_path(p) as tmp:
            assert tmp.parent == tmp_path and tmp.suffix == ".json" and tmp != p
            tmp.write_text("half a tab")
            raise KeyboardInterrupt
    assert p.read_text() == "old"
    assert sorted(os.listdir(tmp_path)) == ["table.json"]


def test_new_file_gets_umask_mode_and_existing_keeps_its_mode(tmp_path):
    umask = os.umask(0o022)
    try:
        p = write_text_atomic(tmp_path / "a.md", "x")
        assert stat.S_IMODE(p.stat().st_mode) == 0o644
        os.chmod(p, 0o600)
        write_text_atomic(p, "y")
        assert stat.S_IMODE(p.stat().st_mode) == 0o600 and p.read_text() == "y"
    finally:
        os.umask(umask)


def test_errors_name_the_path(tmp_path):
    with pytest.raises(TorchptError, match=r"nodir.*does not exist"):
        write_text_atomic(tmp_path / "nodir" / "a.json", "{}")
    (tmp_path / "d.json").mkdir()
    with pytest.raises(TorchptError, match=r"d.json: is a folder"):
        write_text_atomic(tmp_path / "d.json", "{}")


def test_bench_table_failing_mid_write_keeps_the_old_table(tmp_path, monkeypatch):
    """A row that fails halfway through points.csv (here: a key the header lacks) leaves
    the previous table whole; nothing half-written and no temporary stays behind."""
    out = tmp_path / "out"
    monkeypatch.setattr(R, "summary_markdown", lambda result, baseline: "summary\n")
    pts = [{"scene": "s", "variant": "naive", "spp": 1, "time_s": 1.0, "relmse": 0.5}]
    R.write_outputs({"points": pts}, out, "naive", plots=False)
    old_csv = (out / "points.csv").read_text()
    bad = [dict(pts[0], spp=4), {"scene": "s", "variant": "naive", "spp": 2, "time_s": 2.0, "relmse": 0.25, "extra": 1}]
    with pytest.raises(ValueError, match="extra"):
        R.write_outputs({"points": bad}, out, "naive", plots=False)
    assert (out / "points.csv").read_text() == old_csv
    assert sorted(os.listdir(out)) == ["points.csv", "points.json", "summary.md"]
