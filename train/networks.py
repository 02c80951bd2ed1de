"""Actor and critic MLPs. The actor outputs action means only: the PHC+ policy has a fixed
log-std (PPOConfig.action_log_std), so there is no std head."""

from __future__ import annotations

import torch
from torch import nn

ACTIVATIONS = {"silu": nn.SiLU, "relu": nn.ReLU}


def mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int, activation: str) -> nn.Sequential:
    if activation not in ACTIVATIONS:
        raise ValueError(f"unknown activation {activation!r}; expected one of {sorted(ACTIVATIONS)}")
    layers: list[nn.Module] = []
    width = in_dim
    for h in hidden:
        layers += [nn.Linear(width, h), ACTIVATIONS[activation]()]
        width = h
    layers.append(nn.Linear(width, out_dim))
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """Normalized observation (B, obs_dim) -> action mean (B, act_dim)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], activation: str = "silu"):
        super().__init__()
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.net = mlp(obs_dim, tuple(hidden), act_dim, activation)
        # Small last layer: initial means near 0, far from the bounds penalty at |mu| = 1.
        nn.init.uniform_(self.net[-1].weight, -1e-3, 1e-3)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, obs_norm: torch.Tensor) -> torch.Tensor:
        return self.net(obs_norm)


class Critic(nn.Module):
    """Normalized observation (B, obs_dim) -> value (B,) in normalized value units."""

    def __init__(self, obs_dim: int, hidden: tuple[int, ...], activation: str = "silu"):
        super().__init__()
        self.obs_dim = obs_dim
        self.net = mlp(obs_dim, tuple(hidden), 1, activation)

    def forward(self, obs_norm: torch.Tensor) -> torch.Tensor:
        return self.net(obs_norm).squeeze(-1)
