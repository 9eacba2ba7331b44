from pathlib import Path

import pytest
import torch

from torchpt.geometry.accel_testing import load_mesh_scene, mesh_scene, soup

BUNNY = Path(__file__).resolve().parents[2].parent / "shared" / "assets" / "bunny.obj"


@pytest.fixture(autouse=True, scope="package")
def _one_thread():
    """Run the geometry tests on one intra-op thread, then restore the setting.

    The traversal loops issue thousands of small tensor ops; on the shared 2-core box a
    second OpenMP thread only adds spin-wait contention (measured 5-20x slower), and
    elsewhere it buys little at these sizes.
    """
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def bunny():
    """The Stanford bunny (3,674 triangles) from ../shared/assets, as a one-mesh scene."""
    if not BUNNY.is_file():
        pytest.skip("bunny.obj is not present")
    return load_mesh_scene(BUNNY)


@pytest.fixture(scope="module")
def soup_scene():
    """300 random overlapping triangles (``accel_testing.soup``)."""
    return mesh_scene(*soup())
