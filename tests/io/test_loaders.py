from __future__ import annotations

from pathlib import Path

import pytest

from torchpt.errors import SceneError
from torchpt.io.loaders import LOADERS, list_builtin_scenes, load_scene

DATA = Path(__file__).resolve().parents[1] / "data"


def test_builtins_listed():
    assert list_builtin_scenes() == ["cornell", "cornell-spheres"]


@pytest.mark.parametrize("name", ["cornell", "cornell-spheres"])
def test_builtin_by_name(name):
    assert load_scene(name).name == name


def test_by_path_and_suffix(tmp_path):
    assert set(LOADERS) >= {".txt", ".yaml", ".yml"}
    assert load_scene(DATA / "tiny.txt").name == "tiny"
    assert load_scene(str(DATA / "tiny.yaml")).name == "tiny"
    yml = tmp_path / "tiny.yml"
    yml.write_text((DATA / "tiny.yaml").read_text())
    assert load_scene(yml).name == "tiny"


def test_unknown_builtin_lists_known():
    with pytest.raises(SceneError, match=r"unknown builtin scene 'cornel'.*cornell, cornell-spheres"):
        load_scene("cornel")


def test_missing_file():
    with pytest.raises(SceneError, match="not found") as info:
        load_scene(DATA / "nope.yaml")
    assert "nope.yaml" in str(info.value)


def test_unknown_suffix(tmp_path):
    p = tmp_path / "scene.json"
    p.write_text("{}")
    with pytest.raises(SceneError, match=r"unknown scene file type '.json'.*\.txt") as info:
        load_scene(p)
    assert "scene.json" in str(info.value)


def test_top_level_lazy_name():
    import torchpt
    assert torchpt.load_scene is load_scene
