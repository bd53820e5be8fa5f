"""DDP under ``torchrun``: join the process group when RANK / WORLD_SIZE are set (gloo on the CPU, NCCL on GPUs)."""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch.distributed as dist

from transcamp.errors import TransCampError


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world > 1

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.enabled:

            dist.barrier()


def init_distributed(device_kind: str) -> Dist:
    """Join the process group when launched by torchrun (RANK / WORLD_SIZE in the environment)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()

    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", str(rank)))
    if not dist.is_initialized():
        backend = "nccl" if device_kind == "cuda" else "gloo"
        try:
            dist.init_process_group(backend=backend, rank=rank, world_size=world)
        except Exception as exc:
            raise TransCampError(f"DDP: cannot initialise the {backend} process group (rank {rank}/{world}): "
                                 f"{exc}") from exc
    return Dist(rank, world, local)

