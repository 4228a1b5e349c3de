"""Distributed training helpers: one process (CPU, one GPU) or several under torchrun, behind the same calls."""

from __future__ import annotations

import os

import torch
import torch.distributed as torch_dist
from torch import nn


def is_main_process() -> bool:
    """True unless this is a non-zero rank under torchrun: only the main process writes files and reports."""
    return int(os.environ.get("RANK", "0")) == 0


def seed_everything(seed: int) -> None:
    """Seed torch's generator with `seed` + this process's rank (each rank draws its own noise)."""
    torch.manual_seed(seed + int(os.environ.get("RANK", "0")))


def resolve_device(device: str) -> str:
    """'auto' -> 'cuda' when a GPU is visible, else 'cpu'; anything else as given."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return device


def setup(device: str) -> tuple[int, int, torch.device]:
    """(rank, world size, device); initialises the process group when launched by torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    device = resolve_device(device)
    if world == 1:
        return 0, 1, torch.device(device)
    if not torch_dist.is_initialized():
        torch_dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    rank = torch_dist.get_rank()
    if device.startswith("cuda"):
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)
        return rank, world, torch.device("cuda", local)
    return rank, world, torch.device(device)


def mean_over_ranks(value: float, world: int, device: torch.device) -> float:
    """The mean of a scalar over all ranks (the value itself in one process)."""
    if world == 1:
        return value
    t = torch.tensor([value], device=device)
    torch_dist.all_reduce(t)
    return float(t) / world


def barrier(world: int) -> None:
    """Wait for every rank (nothing in one process)."""
    if world > 1:
        torch_dist.barrier()


def broadcast_weights(module: nn.Module, world: int) -> None:
    """Every rank starts from rank 0's weights (a randomly initialised encoder differs from process to process)."""
    if world > 1:
        for t in module.state_dict().values():
            torch_dist.broadcast(t, 0)
