"""Two gloo processes render the same image as one process (sample split by batch)."""

import os
import socket

import pytest
import torch
import torch.multiprocessing as mp

import torchpt
from torchpt.config import RenderSettings


@pytest.fixture(autouse=True)
def _workers_importable(monkeypatch):
    """A spawned rank unpickles its function by this module's name, ``tests.core...``
    (pytest's importlib mode), so the repository root must be on the path it inherits:
    plain ``pytest`` does not put it there, ``python -m pytest`` does."""
    monkeypatch.syspath_prepend(os.path.join(os.path.dirname(__file__), "..", ".."))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank, world, port, out_path):
    import torch.distributed as dist

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world)
    import sys

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
    from scenes_for_tests import cornell

    r = torchpt.render(cornell(12, 12, glass=True, depth=4), spp=6, seed=3, settings=RenderSettings(batch_spp=1))
    if rank == 0:
        torch.save({"color": r.color, "spp": r.spp, "material": r.aovs["material"], "normal": r.aovs["normal"]},
                   out_path)
    dist.destroy_process_group()


def test_two_ranks_equal_one_process(tmp_path):
    out = tmp_path / "rank0.pt"
    mp.start_processes(_worker, args=(2, _free_port(), str(out)), nprocs=2, join=True, start_method="spawn")
    dist_result = torch.load(out, weights_only=True)
    from scenes_for_tests import cornell

    single = torchpt.render(cornell(12, 12, glass=True, depth=4), spp=6, seed=3, settings=RenderSettings(batch_spp=1))
    assert dist_result["spp"] == 6
    assert torch.allclose(dist_result["color"], single.color, atol=1e-5, rtol=1e-5)
    assert torch.equal(dist_result["material"], single.aovs["material"])
    assert torch.allclose(dist_result["normal"], single.aovs["normal"], atol=1e-5)


def test_distributed_flag_without_torchrun_is_a_clear_error(capsys, monkeypatch):
    from torchpt.cli import main

    monkeypatch.delenv("RANK", raising=False)
    assert main(["render", "--distributed", "--no-progress", "--spp", "1"]) == 2
    assert "torchrun" in capsys.readouterr().err


def _dying_worker(rank, world, port, out_path):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    if rank == 1:
        import torch.distributed as dist

        dist.init_process_group("gloo", rank=rank, world_size=world)
        os._exit(3)  # dies before the film is reduced
    import contextlib
    import io

    from torchpt.cli import main

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc = main(["render", "cornell", "--distributed", "--dist-timeout", "20", "--device", "cpu", "--spp", "4",
                   "--resolution", "8x8", "--no-progress", "--out", os.path.dirname(out_path)])
    with open(out_path, "w") as f:
        f.write(f"{rc}\n{err.getvalue()}")


def test_a_dead_rank_fails_the_job_with_a_message(tmp_path):
    out = tmp_path / "rank0.txt"
    ctx = mp.start_processes(_dying_worker, args=(2, _free_port(), str(out)), nprocs=2, join=False,
                             start_method="spawn")
    for p in ctx.processes:
        p.join(timeout=90)
    alive = [p for p in ctx.processes if p.is_alive()]
    for p in alive:
        p.kill()
    assert not alive, "a rank hung"
    rc, message = out.read_text().split("\n", 1)
    assert rc == "2" and "rank 0/2" in message and "Traceback" not in message
    assert not (tmp_path / "cornell.exr").exists()
