"""Running mean / variance normalizer (as ZhengyiLuo/PHC phc/utils/running_mean_std.py): float64 buffers, y = (x - mean) /
sqrt(var + eps) clamped to [-clip, clip]. Statistics change only in `update` / `merge`, which the
trainer calls once per rollout, so they stay frozen during an update."""

from __future__ import annotations

import torch
from torch import nn

from train import distributed


class RunningNormalizer(nn.Module):
    def __init__(self, dim: int, eps: float = 1e-5, clip: float = 5.0, device=None):
        super().__init__()
        self.dim, self.eps, self.clip = dim, eps, clip
        self.register_buffer("mean", torch.zeros(dim, dtype=torch.float64, device=device))
        self.register_buffer("var", torch.ones(dim, dtype=torch.float64, device=device))
        # A float count avoids an int -> float conversion in the merge; starts at eps like rl_games,
        # so the first batch fully replaces the initial (0, 1) statistics.
        self.register_buffer("count", torch.full((), 1e-4, dtype=torch.float64, device=device))

    @torch.no_grad()
    def merge(self, batch_count: float, batch_sum: torch.Tensor, batch_sumsq: torch.Tensor) -> None:
        """Merge the statistics of a batch given as count (a python number: no host-to-device
        copy), sum and sum of squares (float64, possibly accumulated on device over many steps).
        Chan et al.'s parallel update."""
        batch_count = float(batch_count)
        batch_mean = batch_sum / batch_count
        batch_var = (batch_sumsq / batch_count - batch_mean**2).clamp_min(0.0)
        total = self.count + batch_count
        delta = batch_mean - self.mean
        new_mean = self.mean + delta * (batch_count / total)
        m2 = self.var * self.count + batch_var * batch_count + delta**2 * (self.count * batch_count / total)
        self.mean.copy_(new_mean)
        self.var.copy_(m2 / total)
        self.count.copy_(total)

    @torch.no_grad()
    def merge_across_ranks(self, batch_count: float, batch_sum: torch.Tensor, batch_sumsq: torch.Tensor) -> None:
        """merge() with the sums of all ranks added first, so every rank ends with identical
        statistics. batch_count is this rank's count; all ranks must have the same one (same
        number of worlds and horizon). In one process this is merge()."""
        if distributed.is_distributed():
            packed = distributed.all_reduce_sum_(torch.stack([batch_sum, batch_sumsq]))
            batch_sum, batch_sumsq = packed[0], packed[1]
            batch_count = batch_count * distributed.world_size()
        self.merge(batch_count, batch_sum, batch_sumsq)

    @torch.no_grad()
    def update(self, x: torch.Tensor, across_ranks: bool = False) -> None:
        """Merge a batch x (..., dim); across_ranks: the batches of all ranks together."""
        x64 = x.reshape(-1, self.dim).to(torch.float64)
        merge = self.merge_across_ranks if across_ranks else self.merge
        merge(x64.shape[0], x64.sum(0), (x64 * x64).sum(0))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        std = torch.sqrt(self.var + self.eps)
        y = (x - self.mean.to(x.dtype)) / std.to(x.dtype)
        return y.clamp(-self.clip, self.clip)

    def denormalize(self, y: torch.Tensor) -> torch.Tensor:
        std = torch.sqrt(self.var + self.eps)
        return y.clamp(-self.clip, self.clip) * std.to(y.dtype) + self.mean.to(y.dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.normalize(x)
