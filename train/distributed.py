"""Multi-process training with torch.distributed, launched by torchrun:

    torchrun --standalone --nproc_per_node N -m train.imitate --motions ... --out ...

torchrun sets RANK, WORLD_SIZE and LOCAL_RANK. With WORLD_SIZE > 1, `init` joins the process group
(nccl on CUDA, gloo on CPU) and gives each rank its own device (cuda:LOCAL_RANK). Every helper
below is a no-op in a single process (no process group), so one-process runs are unchanged.

What is combined across ranks (all explicit, no DDP): gradients (averaged before clipping),
normalizer statistics (sums and counts), advantage mean/std, logged statistics and the stop
decision. Rank 0 alone writes files.
"""

from __future__ import annotations

import os

import torch
import torch.distributed as dist

_owned_group = False  # init() created the process group, so shutdown() may destroy it


def is_distributed() -> bool:
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def world_size() -> int:
    return dist.get_world_size() if is_distributed() else 1


def rank() -> int:
    return dist.get_rank() if is_distributed() else 0


def is_main() -> bool:
    return rank() == 0


def init(device: str) -> str:
    """Join the process group when torchrun started more than one process; returns the device this
    rank works on (cuda:LOCAL_RANK for a CUDA device, the given device otherwise)."""
    size = int(os.environ.get("WORLD_SIZE", "1"))
    if size <= 1:
        return device
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    on_cuda = torch.device(device).type == "cuda"
    if on_cuda:
        device = f"cuda:{local_rank}"
        torch.cuda.set_device(torch.device(device))
    global _owned_group
    if not dist.is_initialized():
        _owned_group = True
        kwargs = {"device_id": torch.device(device)} if on_cuda else {}
        dist.init_process_group(backend="nccl" if on_cuda else "gloo", **kwargs)
    return device


def shutdown() -> None:
    """Leave the process group if init() joined it (one made by the caller stays)."""
    global _owned_group
    if _owned_group and dist.is_initialized():
        dist.destroy_process_group()
    _owned_group = False


def all_reduce_sum_(tensor: torch.Tensor) -> torch.Tensor:
    """In-place sum over ranks (no-op in one process)."""
    if is_distributed():
        dist.all_reduce(tensor, op=dist.ReduceOp.SUM)
    return tensor


def all_reduce_max_(tensor: torch.Tensor) -> torch.Tensor:
    if is_distributed():
        dist.all_reduce(tensor, op=dist.ReduceOp.MAX)
    return tensor


def average_gradients_(params: list[torch.Tensor]) -> None:
    """Average .grad over ranks through one flat buffer (one collective per gradient step)."""
    if not is_distributed():
        return
    grads = [p.grad for p in params if p.grad is not None]
    if len(grads) != len(params):
        # every rank must reduce the same buffer layout; a parameter without a gradient breaks that
        raise RuntimeError("average_gradients_: some parameters have no gradient")
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat, op=dist.ReduceOp.SUM)
    flat /= dist.get_world_size()
    offset = 0
    for g in grads:
        n = g.numel()
        g.copy_(flat[offset:offset + n].view_as(g))
        offset += n


def broadcast_object(obj, src: int = 0):
    """Rank src's (picklable) obj on every rank; obj itself in one process. A collective: every
    rank must call it at the same point."""
    if not is_distributed():
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=src)
    return box[0]


def broadcast_(tensor: torch.Tensor, src: int = 0) -> torch.Tensor:
    """In place: rank src's tensor on every rank (no-op in one process)."""
    if is_distributed():
        dist.broadcast(tensor, src=src)
    return tensor


def broadcast_module_(module: torch.nn.Module, src: int = 0) -> None:
    """Copy rank src's parameters and buffers to every rank."""
    if not is_distributed():
        return
    with torch.no_grad():
        for t in list(module.parameters()) + list(module.buffers()):
            dist.broadcast(t.data, src=src)
