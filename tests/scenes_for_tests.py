"""Small scenes built in code, so core tests do not depend on the file loaders."""

from __future__ import annotations

from torchpt.geometry.transforms import trs
from torchpt.camera import Camera
from torchpt.scene_builder import SceneBuilder


def cornell(width=32, height=32, depth=8, sphere="mirror", glass=False):
    b = SceneBuilder("cornell")
    light = b.add_material("emitter", emission=[5, 5, 5])
    white = b.add_material("diffuse", color=0.98)
    red = b.add_material("diffuse", color=[0.85, 0.35, 0.35])
    green = b.add_material("diffuse", color=[0.35, 0.85, 0.35])
    b.add_cube(trs((0, 10, 0), (0, 0, 0), (3, 0.3, 3)), light)
    b.add_cube(trs((0, 0, 0), (0, 0, 0), (10, 0.01, 10)), white)
    b.add_cube(trs((0, 10, 0), (0, 0, 90), (0.01, 10, 10)), white)
    b.add_cube(trs((0, 5, -5), (0, 90, 0), (0.01, 10, 10)), white)
    b.add_cube(trs((-5, 5, 0), (0, 0, 0), (0.01, 10, 10)), red)
    b.add_cube(trs((5, 5, 0), (0, 0, 0), (0.01, 10, 10)), green)
    if sphere:
        m = b.add_material(sphere, color=0.98) if sphere != "dielectric" else b.add_material("dielectric", ior=1.5)
        b.add_sphere(trs((-1, 4, -1), (0, 0, 0), (3, 3, 3)), m)
    if glass:
        g = b.add_material("dielectric", ior=1.5)
        b.add_sphere(trs((2, 2, 1.5), (0, 0, 0), (3, 3, 3)), g)
    b.camera = Camera(eye=(0, 5, 10.5), lookat=(0, 5, 0), up=(0, 1, 0), fov_y=90, width=width, height=height)
    b.max_depth = depth
    return b.build()


def furnace(inner="diffuse", albedo=0.5, radiance=2.0, width=8, height=8, depth=64, ior=1.5):
    """A camera inside an emitting sphere of radiance L, looking at a sphere of ``inner``."""
    b = SceneBuilder("furnace")
    em = b.add_material("emitter", emission=[radiance] * 3)
    if inner == "dielectric":
        m = b.add_material("dielectric", ior=ior)
    else:
        m = b.add_material(inner, color=albedo)
    b.add_sphere(trs((0, 0, 0), (0, 0, 0), (100, 100, 100)), em)
    b.add_sphere(trs((0, 0, 0), (0, 0, 0), (2, 2, 2)), m)
    # The inner sphere (radius 1, distance 4) fills the central pixels only.
    b.camera = Camera(eye=(0, 0, 4), lookat=(0, 0, 0), up=(0, 1, 0), fov_y=60, width=width, height=height)
    b.max_depth = depth
    return b.build()
