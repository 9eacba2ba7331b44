from __future__ import annotations


import pytest
import torch

from torchpt.errors import SceneError
from torchpt.io.mesh import load_mesh

QUAD_OBJ = """v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
vt 0 0
vt 1 0
vt 1 1
vt 0 1
vn 0 0 1
f 1/1/1 2/2/1 3/3/1 4/4/1
"""
PLY_NORMALS = """ply
format ascii 1.0
element vertex 3
property float x
property float y
property float z
property float nx
property float ny
property float nz
element face 1
property list uchar int vertex_indices
end_header
0 0 0 0 0 1
1 0 0 0 0 1
0 1 0 0 0 1
3 0 1 2
"""


def test_obj_with_uvs_and_normals(tmp_path):
    p = tmp_path / "quad.obj"
    p.write_text(QUAD_OBJ)
    m = load_mesh(p)
    assert m.vertices.dtype == torch.float64 and m.faces.dtype == torch.int64
    assert m.faces.shape == (2, 3) and m.vertices.shape == (4, 3)  # the quad is triangulated
    assert m.normals is not None and torch.allclose(m.normals, torch.tensor([[0.0, 0, 1]] * 4, dtype=torch.float64))
    assert m.uvs is not None and m.uvs.shape == (4, 2)
    # UVs kept in the OBJ convention, v = 0 at the bottom: vertex (x, y) has uv (x, y) here
    assert torch.allclose(m.uvs, m.vertices[:, :2])


def test_obj_without_normals_gets_none(tmp_path):
    p = tmp_path / "tri.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    m = load_mesh(p)
    assert m.normals is None and m.uvs is None and m.num_triangles == 1


def test_ply_with_normals(tmp_path):
    p = tmp_path / "tri.ply"
    p.write_text(PLY_NORMALS)
    m = load_mesh(p)
    assert m.normals is not None and m.normals.shape == (3, 3)


def test_shared_assets(shared):
    bunny = load_mesh(shared / "assets" / "bunny.obj")
    assert bunny.num_triangles == 3674 and bunny.normals is None
    assert load_mesh(shared / "assets" / "teapot.obj").num_triangles == 992
    dragon = load_mesh(shared / "assets" / "dragon_11k.ply")
    assert dragon.num_triangles == 11102 and dragon.normals is None


@pytest.mark.parametrize("name, text, snippet", [
    ("points.obj", "v 0 0 0\nv 1 0 0\n", "not a triangle mesh"),
    ("empty.obj", "", "no triangles"),
    ("broken.ply", "ply\nformat ascii 1.0\nelement vertex 3\nnonsense\n", "cannot read mesh"),
])
def test_unreadable(tmp_path, name, text, snippet):
    p = tmp_path / name
    p.write_text(text)
    with pytest.raises(SceneError, match=snippet) as info:
        load_mesh(p)
    assert str(info.value).startswith(str(p))


def test_missing(tmp_path):
    with pytest.raises(SceneError, match="not found"):
        load_mesh(tmp_path / "nope.obj")
