"""Data-parallel training across processes (``torchrun``): process group, rank and shard.

``torchrun --nproc_per_node=K -m cir.train DATASET --out DIR ...`` starts K
processes; each reads RANK / WORLD_SIZE / LOCAL_RANK from its environment,
joins the group (gloo on CPU, NCCL on GPU), trains on its own shard of the
instances with its own renderer, and DistributedDataParallel averages the
gradients, so K ranks with batch B step like one process with batch K*B.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

from ..io import NO_CUDA


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def _env_int(name: str, default: int) -> int:
    raw = os.environ.get(name)
    if raw is None or raw == "":
        return default
    try:
        return int(raw)
    except ValueError:
        raise ValueError(f"environment variable {name}={raw!r} is not an integer") from None


def from_environment() -> DistInfo:
    """Rank and world size as ``torchrun`` sets them (a single process otherwise)."""
    info = DistInfo(_env_int("RANK", 0), _env_int("WORLD_SIZE", 1), _env_int("LOCAL_RANK", 0))
    if info.world_size < 1 or not 0 <= info.rank < info.world_size:
        raise ValueError(f"distributed: RANK={info.rank} must be in [0, WORLD_SIZE={info.world_size})")
    return info


DEVICES = ("auto", "cpu", "cuda")




def resolve_device(name: str, info: DistInfo) -> torch.device:
    """The device this rank trains on: "cpu", "cuda" (GPU LOCAL_RANK), or "auto" (CUDA when available)."""
    if name not in DEVICES:
        raise ValueError(f"device must be one of {DEVICES}, got {name!r}")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cpu":
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise ValueError(NO_CUDA)
    index = info.local_rank if info.enabled else 0
    if index >= torch.cuda.device_count():
        raise ValueError(f"device='cuda': LOCAL_RANK={index} but only {torch.cuda.device_count()} GPU(s) are "
                         "visible; start at most that many processes per node")
    return torch.device("cuda", index)


def init(info: DistInfo, device: torch.device) -> None:
    """Join the process group (no-op for one process or when already joined)."""
    if not info.enabled or dist.is_initialized():
        return
    backend = "nccl" if device.type == "cuda" else "gloo"
    if device.type == "cuda":
        torch.cuda.set_device(device)
    dist.init_process_group(backend=backend, rank=info.rank, world_size=info.world_size)


def shard(items: list, info: DistInfo) -> list:
    """This rank's share of ``items`` (every world_size-th, from its rank)."""
    if not info.enabled:
        return list(items)
    part = list(items[info.rank::info.world_size])
    if not part:
        raise ValueError(f"distributed: rank {info.rank} of {info.world_size} gets no training instance "
                         f"({len(items)} in all); use fewer processes")
    return part


def barrier(info: DistInfo) -> None:
    if info.enabled and dist.is_initialized():
        dist.barrier()


def average_metrics(metrics: dict, info: DistInfo) -> dict:
    """Numeric metrics averaged over the ranks (for the log; one all-reduce)."""
    if not info.enabled or not dist.is_initialized():
        return metrics
    keys = sorted(k for k, v in metrics.items() if isinstance(v, (int, float)))
    values = torch.tensor([float(metrics[k]) for k in keys], dtype=torch.float64)
    dist.all_reduce(values)
    return {**metrics, **{k: float(v) / info.world_size for k, v in zip(keys, values)}}
