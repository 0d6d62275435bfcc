"""Data-parallel training across processes (``torchrun``): process group, rank and shard.

``torchrun --nproc_per_node=K -m cir.train DATASET --out DIR ...`` starts K
processes; each reads RANK / WORLD_SIZE / LOCAL_RANK from its environment,
joins the group (gloo on CPU, NCCL on GPU), trains on its own shard of the
instances with its own renderer, and DistributedDataParallel averages the
gradients, so K ranks with batch B step like one process with batch K*B.
"""
from __future__ import annotations

import torch
import torch.distributed as dist

# ranks and shards are shared with cir refine / cir estimate
from ..distributed import DistInfo, from_environment, shard as shard_items  # noqa: F401
from ..io import NO_CUDA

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
    """This rank's share of the training instances (every world_size-th, from its rank); none is an error."""
    part = shard_items(items, info)
    if info.enabled and not part:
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
