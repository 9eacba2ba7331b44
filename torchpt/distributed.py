"""Spreading one render over processes with ``torch.distributed`` (launched by torchrun).

Samples are split, not pixels: batch ``b`` of the render (a fixed run of samples
per pixel) belongs to rank ``b % world_size``. Random numbers are keyed by (seed,
sample, pixel), so each sample is the same whichever rank draws it, and N ranks give
the single-process image up to float summation order. One ``all_reduce`` (NCCL on
GPUs, gloo on CPUs) sums the film; rank 0 writes the outputs.
"""

from __future__ import annotations

import datetime
import os
from dataclasses import dataclass

import torch

from torchpt.errors import TorchptError


@dataclass(frozen=True)
class Shard:
    rank: int = 0
    world_size: int = 1

    def owns(self, batch_index: int) -> bool:
        return batch_index % self.world_size == self.rank

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_from_env(device: str | None = None, timeout_s: float = 600.0) -> tuple[Shard, torch.device]:
    """Join the process group torchrun describes (RANK, WORLD_SIZE, LOCAL_RANK, MASTER_*).

    Picks NCCL and ``cuda:LOCAL_RANK`` when CUDA is available (or requested), else gloo
    on the CPU. Collectives time out after ``timeout_s``, so a dead rank fails the job
    instead of hanging it.
    """
    import torch.distributed as dist

    if "RANK" not in os.environ or "WORLD_SIZE" not in os.environ:
        raise TorchptError("--distributed needs torchrun (RANK/WORLD_SIZE are not set): "
                           "torchrun --nproc_per_node N -m torchpt render --distributed ...")
    local_rank = int(os.environ.get("LOCAL_RANK", 0))
    want_cuda = (device or "auto").startswith("cuda") or (device in (None, "auto") and torch.cuda.is_available())
    if want_cuda:
        dev = torch.device("cuda", local_rank)
        torch.cuda.set_device(dev)
        backend = "nccl"
    else:
        dev = torch.device("cpu")
        backend = "gloo"
    if not dist.is_initialized():
        dist.init_process_group(backend=backend, timeout=datetime.timedelta(seconds=timeout_s))
    return Shard(dist.get_rank(), dist.get_world_size()), dev


def current_shard() -> Shard:
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return Shard(dist.get_rank(), dist.get_world_size())
    return Shard()


def all_reduce_sum(tensors: list[torch.Tensor]) -> list[torch.Tensor]:
    """Sum tensors over ranks (one flattened collective), out of place."""
    import torch.distributed as dist

    flat = torch.cat([t.detach().reshape(-1).to(torch.float64) for t in tensors])
    dist.all_reduce(flat, op=dist.ReduceOp.SUM)
    out, i = [], 0
    for t in tensors:
        n = t.numel()
        out.append(flat[i:i + n].reshape(t.shape).to(t.dtype))
        i += n
    return out


def all_reduce_max(t: torch.Tensor) -> torch.Tensor:
    import torch.distributed as dist

    t = t.clone()
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return t
