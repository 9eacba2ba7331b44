import pytest
import torch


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
