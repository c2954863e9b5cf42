"""Data-parallel training's plumbing: which rank this process is (torchrun's
environment), the process group, the network and loss as one module so that
DistributedDataParallel averages every gradient, and a digest of the weights to check
that the ranks agree."""

from __future__ import annotations

import hashlib
import os
import sys
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn


@dataclass
class Distributed:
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


def setup_distributed() -> Distributed:
    """torchrun sets WORLD_SIZE / RANK / LOCAL_RANK; without them, one process."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Distributed()
    backend = "nccl" if torch.cuda.is_available() else "gloo"
    dist.init_process_group(backend)
    d = Distributed(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))
    if torch.cuda.is_available():
        torch.cuda.set_device(d.local_rank)
    return d


class Objective(nn.Module):
    """The network and its loss as one module, so that DistributedDataParallel also
    averages the gradients of the learnable alpha and beta across ranks."""

    def __init__(self, model: nn.Module, criterion: nn.Module):
        super().__init__()
        self.model, self.criterion = model, criterion

    def forward(self, x: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        if x.dim() == 5:  # MapNet's tuples [N, T, 3, S, S]: one pass over all N x T frames
            n, t = x.shape[:2]
            return self.criterion(self.model(x.flatten(0, 1)).float().view(n, t, -1), target)
        return self.criterion(self.model(x).float(), target)


def weights_digest(model: nn.Module) -> str:
    """The first hex digits of the SHA-256 of every tensor of `model`, by name: equal on
    every rank after a step, or the ranks diverged."""
    h = hashlib.sha256()
    for name, tensor in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def log(d: Distributed, message: str) -> None:
    """A line of the training log on stderr, from rank 0 only."""
    if d.main:
        print(f"[train] {message}", file=sys.stderr, flush=True)
