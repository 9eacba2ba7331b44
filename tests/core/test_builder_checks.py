"""Bad input to the scene-building API is rejected at the call that received it,
with a ValueError/TypeError naming the argument, never deep inside a render."""

import math

import pytest
import torch

from torchpt.camera import Camera
from torchpt.scene_builder import SceneBuilder


# ---- camera -------------------------------------------------------------------------------------
@pytest.mark.parametrize("kw, words", [
    ({"eye": (math.nan, 2, 8)}, "eye"),
    ({"eye": (math.inf, 2, 8)}, "eye"),
    ({"lookat": (0, -math.inf, 0)}, "lookat"),
    ({"up": (0, math.nan, 0)}, "up"),
    ({"eye": (0, 1)}, "eye"),
    ({"eye": (0, 1, 2, 3)}, "eye"),
    ({"eye": "abc"}, "eye"),
    ({"eye": 3.0}, "eye"),
    ({"aperture": math.nan}, "aperture"),
    ({"aperture": math.inf}, "aperture"),
    ({"aperture": -1.0}, "aperture"),
    ({"focal_distance": math.nan}, "focal"),
    ({"focal_distance": math.inf}, "focal"),
    ({"fov_y": math.nan}, "fov"),
    ({"fov_y": "90"}, "fov"),
    ({"width": 32.7}, "width"),
    ({"width": 32.0}, "width"),
    ({"width": "32"}, "width"),
    ({"width": True}, "width"),
    ({"height": 0}, "height"),
    ({"height": -4}, "height"),
])
def test_camera_rejects_bad_values(kw, words):
    with pytest.raises(ValueError, match=words):
        Camera(**kw)


def test_camera_accepts_good_values():
    import numpy as np
    cam = Camera(eye=torch.tensor([0.0, 1.0, 5.0]), lookat=[0, 1, 0], width=np.int64(16), height=8,
                 aperture=0, focal_distance=2)
    assert cam.eye == (0.0, 1.0, 5.0) and cam.width == 16 and isinstance(cam.width, int)
    assert cam.aperture == 0.0 and cam.focal_distance == 2.0


# ---- transforms ---------------------------------------------------------------------------------
def _builder():
    b = SceneBuilder()
    b.camera = Camera(eye=(0, 0, 3), lookat=(0, 0, 0), width=16, height=16)
    m = b.add_material("diffuse", color=[0.5, 0.5, 0.5])
    return b, m


_TRI_V = torch.tensor([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], dtype=torch.float64)
_TRI_F = torch.tensor([[0, 1, 2], [1, 3, 2]])

_BAD_MATRICES = [
    (torch.full((4, 4), math.nan), "non-finite"),
    (torch.diag(torch.tensor([1.0, 1.0, math.inf, 1.0])), "non-finite"),
    (torch.eye(3), r"shape \(3, 3\)"),
    (torch.eye(4)[:3], r"shape \(3, 4\)"),
    ("eye", "'eye'"),
]


@pytest.mark.parametrize("m, words", _BAD_MATRICES)
@pytest.mark.parametrize("how", ["add_sphere", "add_cube", "add_mesh", "instance"])
def test_transforms_must_be_finite_4x4(how, m, words):
    b, mat = _builder()
    with pytest.raises(ValueError, match=rf"{how if how != 'instance' else 'add_mesh'}.*to_world must be a finite "
                                         rf"\(4, 4\) matrix, got .*{words}"):
        if how == "add_sphere":
            b.add_sphere(m, mat)
        elif how == "add_cube":
            b.add_cube(m, mat)
        elif how == "add_mesh":
            b.add_mesh(_TRI_V, _TRI_F, m, mat)
        else:
            b.add_mesh(_TRI_V, _TRI_F, torch.eye(4), mat, instance_key="k")
            b.add_mesh(_TRI_V, _TRI_F, m, mat, instance_key="k")



# The scene is built in float32: a value that fits float64 but not float32 would turn into
# inf at build() and surface in a render as a NaN image or an unrelated error.
@pytest.mark.parametrize("how", ["add_sphere", "add_cube", "add_mesh"])
def test_transforms_beyond_float32_are_rejected(how):
    b, mat = _builder()
    m = torch.diag(torch.tensor([1e39, 1.0, 1.0, 1.0], dtype=torch.float64))
    with pytest.raises(ValueError, match=rf"{how}.*: to_world has entries beyond float32's range"):
        if how == "add_sphere":
            b.add_sphere(m, mat)
        elif how == "add_cube":
            b.add_cube(m, mat)
        else:
            b.add_mesh(_TRI_V, _TRI_F, m, mat)


def test_a_sphere_too_small_for_float32_is_singular():
    b, mat = _builder()
    with pytest.raises(ValueError, match="singular in float32"):
        b.add_sphere(torch.diag(torch.tensor([1e-40, 1e-40, 1e-40, 1.0], dtype=torch.float64)), mat)
    b.add_sphere(torch.diag(torch.tensor([1e-30, 1e-30, 1e-30, 1.0], dtype=torch.float64)), mat)  # fits


@pytest.mark.parametrize("type_name, params, words", [
    ("emitter", {"emission": (1e39, 1, 1)}, "emission: colour values must fit in float32"),
    ("pbr", {"emission": 1e39}, "emission: colour values must fit in float32"),
    ("dielectric", {"ior": 1e39}, "ior: index of refraction"),
    ("dielectric", {"ior": 1e-50}, "ior: index of refraction"),
])
def test_material_values_beyond_float32_are_rejected(type_name, params, words):
    b = SceneBuilder()
    with pytest.raises(ValueError, match=words):
        b.add_material(type_name, **params)
    b.add_material("emitter", emission=(1e15, 1, 1))  # the largest radiance still fits


@pytest.mark.parametrize("type_name", ["emitter", "pbr"])
def test_emission_past_the_films_range_is_rejected(type_name):
    # 3e38 fits float32, but two such samples summed to an inf pixel.
    with pytest.raises(ValueError, match=r"emission: got \(3e\+38, 1\.0, 1\.0\); emitted radiance must be at most 1e\+15"):
        SceneBuilder().add_material(type_name, emission=(3e38, 1, 1))

def test_good_transforms_still_render():
    from torchpt.api import render
    b, mat = _builder()
    b.add_sphere(torch.eye(4), mat)
    b.add_cube(torch.eye(4) * 0.5, mat)
    b.add_mesh(_TRI_V, _TRI_F, None, mat)
    img = render(b.build(), spp=2, device="cpu").color
    assert bool(torch.isfinite(img).all())


# ---- add_mesh shapes ----------------------------------------------------------------------------
@pytest.mark.parametrize("kw, words", [
    ({"material": torch.tensor([0, 0, 0])}, r"material must be one id or \(F,\) = \(2,\) ids, got shape \(3,\)"),
    ({"material": torch.tensor([0])}, r"material .* got shape \(1,\)"),
    ({"material": 0.5}, "material must be integer"),
    ({"material": 7}, "material id 7 is not defined"),
    ({"uvs_per_corner": torch.rand(3, 3, 2)}, r"uvs_per_corner must be \(F, 3, 2\) = \(2, 3, 2\).*\(3, 3, 2\)"),
    ({"uvs_per_corner": torch.rand(2, 3, 3)}, r"uvs_per_corner .*\(2, 3, 3\)"),
    ({"faces": torch.tensor([[0, 1, 2, 3]])}, r"faces must be an \(N, 3\) array, got shape \(1, 4\)"),
    ({"faces": torch.tensor([0, 1, 2, 3])}, r"faces .* got shape \(4,\)"),
    ({"faces": torch.tensor([[0.0, 1.5, 2.0]])}, "faces must be an .*integer"),
    ({"faces": torch.tensor([[0, 1, 7]])}, r"face indices out of range.*\[0, 4\).*got \[0, 7\]"),
    ({"faces": torch.tensor([[0, 1, -1]])}, r"face indices out of range"),
    ({"vertices": torch.zeros(4, 2)}, r"vertices must be an \(N, 3\) array, got shape \(4, 2\)"),
    ({"normals": torch.zeros(3, 3)}, r"normals must be \(V, 3\) = \(4, 3\).*got shape \(3, 3\)"),
    ({"normals": torch.zeros(4, 2)}, r"normals must be an \(N, 3\) array"),
    ({"uvs": torch.zeros(5, 2)}, r"uvs must be \(V, 2\) = \(4, 2\).*\(5, 2\)"),
    ({"uvs": torch.zeros(4, 3)}, r"uvs must be an \(N, 2\)"),
    ({"uvs": torch.zeros(4, 2), "tangents": torch.zeros(3, 4)}, r"tangents must be \(V, 4\) = \(4, 4\)"),
])
@pytest.mark.parametrize("keyed", [False, True])
def test_add_mesh_shape_errors_name_the_argument(kw, words, keyed):
    b, mat = _builder()
    args = {"vertices": _TRI_V, "faces": _TRI_F, "to_world": None, "material": mat, **kw}
    with pytest.raises(ValueError, match=r"add_mesh 'mesh': " + words if "not defined" not in words else words):
        b.add_mesh(**args, instance_key="k" if keyed else None)


def test_add_mesh_accepts_flat_arrays_and_per_face_ids():
    b, mat = _builder()
    mat2 = b.add_material("diffuse", color=[1, 0, 0])
    assert b.add_mesh(_TRI_V.reshape(-1), _TRI_F.reshape(-1).float(), None, torch.tensor([mat, mat2]),
                      uvs_per_corner=torch.rand(2, 3, 2)) == 2
    b.build()


def test_non_finite_vertices_are_dropped_with_a_warning():
    # documented behaviour (add_mesh docstring): such faces are dropped and counted
    b, mat = _builder()
    v = _TRI_V.clone()
    v[3, 0] = math.nan
    with pytest.warns(UserWarning, match="dropped 1 degenerate"):
        assert b.add_mesh(v, _TRI_F, None, mat) == 1


# ---- textures and environment images ------------------------------------------------------------
_SLOTS = ["base_color", "normal", "roughness_metallic", "emission"]


def _bad_images():
    nan = torch.rand(4, 4, 3)
    nan[1, 2, 0] = math.nan
    inf = torch.rand(4, 4, 3)
    inf[0, 0, 1] = math.inf
    return [(torch.rand(0, 0, 3), r"H, W >= 1, got shape \(0, 0, 3\)"),
            (torch.rand(4, 0, 3), r"got shape \(4, 0, 3\)"),
            (torch.rand(4, 4, 4), r"\(H, W, 3\) image.*got shape \(4, 4, 4\)"),
            (torch.rand(4, 4), r"got shape \(4, 4\)"),
            (nan, "non-finite"), (inf, "non-finite")]


def _negative_image():
    neg = torch.rand(4, 4, 3)
    neg[3, 3, 2] = -0.25
    return neg


@pytest.mark.parametrize("image, words", _bad_images())
@pytest.mark.parametrize("slot", _SLOTS)
@pytest.mark.parametrize("label", [None, "lbl"])
def test_set_texture_rejects_bad_images(slot, image, words, label):
    b, mat = _builder()
    with pytest.raises(ValueError, match=rf"{slot} texture .*{words}"):
        b.set_texture(mat, slot, image, label=label)


@pytest.mark.parametrize("slot", _SLOTS)
def test_negative_texels_are_clamped_to_zero_with_a_warning(slot):
    b, mat = _builder()
    with pytest.warns(UserWarning, match=rf"{slot} texture .*1 negative value\(s\) \(minimum -0.25\) clamped to 0"):
        tid = b.set_texture(mat, slot, _negative_image())
    assert float(b.textures.images[tid].min()) >= 0


def test_negative_environment_pixels_are_clamped_to_zero_with_a_warning():
    from torchpt.environment import Environment
    with pytest.warns(UserWarning, match="environment image.*clamped to 0"):
        env = Environment.from_image(_negative_image())
    assert float(env.image.min()) >= 0


def test_texture_values_above_one_and_leaves_are_kept():
    b, mat = _builder()
    b.add_sphere(torch.eye(4), mat)
    tex = (torch.rand(2, 2, 3) * 3).requires_grad_()
    b.set_texture(mat, "base_color", tex)
    scene = b.build()
    assert scene.textures.images[0] is tex  # the leaf itself, not a copy


def test_bad_texture_mode_and_slot():
    b, mat = _builder()
    with pytest.raises(ValueError, match="mode"):
        b.set_texture(mat, "base_color", torch.rand(2, 2, 3), mode="mirror")
    with pytest.raises(ValueError, match="slot"):
        b.set_texture(mat, "bump", torch.rand(2, 2, 3))


@pytest.mark.parametrize("image, words", _bad_images())
def test_environment_rejects_bad_images(image, words):
    from torchpt.environment import Environment
    with pytest.raises(ValueError, match=rf"environment image.*{words}"):
        Environment.from_image(image)


def test_environment_image_keeps_the_leaf_and_renders():
    from torchpt.api import render
    from torchpt.environment import Environment
    img = torch.rand(4, 8, 3).requires_grad_()
    env = Environment.from_image(img)
    assert env.image is img
    b, mat = _builder()
    b.add_sphere(torch.eye(4), mat)
    b.background = env
    out = render(b.build(), spp=2, device="cpu").color
    assert bool(torch.isfinite(out).all()) and float(out.detach().sum()) > 0


# ---- background ---------------------------------------------------------------------------------
@pytest.mark.parametrize("value", [[1, 1, 1], (0.5, 0.5, 0.5), torch.ones(3), 1.0])
def test_background_accepts_a_constant_colour(value):
    from torchpt.api import render
    from torchpt.environment import Environment
    b, mat = _builder()
    b.add_mesh(_TRI_V * 0.1, _TRI_F, None, mat)  # small: most pixels see the background
    black = render(b.build(), spp=2, device="cpu").color
    b.background = value
    assert isinstance(b.background, Environment) and b.background.is_constant
    scene = b.build()
    assert isinstance(scene.background, Environment)
    lit = render(scene, spp=2, device="cpu").color
    assert float(lit.mean()) > float(black.mean()) + 0.1


def test_background_colour_stays_differentiable():
    from torchpt.api import render
    b, mat = _builder()
    b.add_mesh(_TRI_V * 0.1, _TRI_F, None, mat)
    c = torch.full((3,), 0.5, requires_grad=True)
    b.background = c
    render(b.build(), spp=2, device="cpu").color.sum().backward()
    assert c.grad is not None and float(c.grad.abs().sum()) > 0


@pytest.mark.parametrize("value, err, words", [
    ("white", TypeError, "background must be an Environment"),
    (torch.ones(4, 4, 3), TypeError, r"Environment.from_image.*shape \(4, 4, 3\)"),
    (True, TypeError, "background must be"),
    ({"color": [1, 1, 1]}, TypeError, "got dict"),
    ([1, 1], ValueError, "environment colour must be 3"),
    ([1, math.nan, 1], ValueError, "environment colour"),
    ([1, -1, 1], ValueError, "environment colour"),
])
def test_background_rejects_other_values(value, err, words):
    b, _ = _builder()
    with pytest.raises(err, match=words):
        b.background = value
    assert b.background is None


def test_image_errors_are_torchpt_errors_so_loaders_name_the_file():
    # the scene loaders catch TorchptError around set_texture to add the file and line
    from torchpt.errors import TorchptError
    b, mat = _builder()
    for image in (torch.rand(0, 0, 3), torch.full((2, 2, 3), math.nan)):
        with pytest.raises(TorchptError):
            b.set_texture(mat, "emission", image)


def test_an_emissive_texture_times_the_emission_is_checked_in_either_order():
    from torchpt.textures import ImageValueError

    b = SceneBuilder()
    light = b.add_material("emitter", emission=10.0)
    with pytest.raises(ImageValueError, match=r"emission texture <tensor>: .* is 1e\+16; emitted radiance"):
        b.set_texture(light, "emission", torch.full((1, 2, 3), 1e15))
    wall = b.add_material("diffuse", color=0.5)
    b.set_texture(wall, "emission", torch.full((1, 2, 3), 1e13))  # float32: 9.999999e12
    b.set_emission(wall, 100.0)  # just under 1e15 fits
    with pytest.raises(ImageValueError, match=r"is 1\.1e\+15"):
        b.set_emission(wall, 110.0)


def test_a_last_row_of_zeros_is_read_as_affine():
    # The last row is not read (the maps are affine); zeros there made the sphere's
    # 4x4 inverse raise torch's LinAlgError.
    from torchpt.api import render

    m = torch.eye(4, dtype=torch.float64)
    m[3, 3] = 0.0
    a, mat = _builder()
    a.add_sphere(m, mat)
    b, mat = _builder()
    b.add_sphere(torch.eye(4), mat)
    assert torch.equal(render(a.build(), spp=1).color, render(b.build(), spp=1).color)


@pytest.mark.parametrize("size", [1e19, 3e38])
def test_a_huge_triangle_has_a_finite_float32_normal(size):
    # In float32 its edges' cross product overflowed: a NaN normal (instanced meshes are
    # stored, and their normals taken, in float32 object space).
    from torchpt.geometry.transforms import face_normals

    corners = torch.tensor([[[-size, -size, 0], [size, -size, 0], [0, size, 0]]], dtype=torch.float32)
    assert torch.equal(face_normals(corners), torch.tensor([[0.0, 0.0, 1.0]]))


def test_a_scene_too_wide_for_float32_names_its_file():
    # Past ~7e12 the float32 ray-triangle test overflows and the geometry vanished silently.
    from torchpt.api import render
    from torchpt.errors import SceneError

    for size, ok in ((1e11, True), (1e13, False)):
        b = SceneBuilder(source="wide.yaml")
        b.camera = Camera(eye=(0, 0, 5 * size), lookat=(0, 0, 0), width=8, height=8)
        m = b.add_material("diffuse", color=0.5)
        b.add_mesh(torch.tensor([[-size, -size, -size], [size, -size, -size], [0, size, -size]], dtype=torch.float64),
                   torch.tensor([[0, 1, 2]]), None, m)
        scene = b.build()
        if ok:
            assert (render(scene, spp=1).aovs["material"] == 0).any()
        else:
            with pytest.raises(SceneError, match=r"^wide\.yaml: the scene \(.mesh. along x\) is 2e\+13 wide .* float64"):
                render(scene, spp=1)
            assert (render(scene, spp=1, settings={"dtype": "float64"}).aovs["material"] == 0).any()


def test_an_instanced_mesh_too_wide_in_object_space_is_named():
    # Instances are traced in object space: a small world size does not save them.
    from torchpt.api import render
    from torchpt.errors import SceneError

    b = SceneBuilder(source="inst.yaml")
    b.camera = Camera(eye=(0, 0, 5), lookat=(0, 0, 0), width=8, height=8)
    m = b.add_material("diffuse", color=0.5)
    v = torch.tensor([[-1, -1, 0], [1, -1, 0], [0, 1, 0]], dtype=torch.float64) * 1e13
    for x in (-1.0, 1.0):
        to_world = torch.diag(torch.tensor([1e-13, 1e-13, 1e-13, 1.0], dtype=torch.float64))
        to_world[0, 3] = x
        b.add_mesh(v, torch.tensor([[0, 1, 2]]), to_world, m, instance_key="big")
    scene = b.build()
    assert scene.instances is not None and scene.extent() < 10
    with pytest.raises(SceneError, match=r"^inst\.yaml: an instanced mesh, in its object space, is 2e\+13 wide"):
        render(scene, spp=1)
