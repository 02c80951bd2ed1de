"""PHC primitives and composer: K frozen primitive actors mixed by a trained composer.

As the released code (ZhengyiLuo/PHC phc/learning/amp_network_mcp_builder.py,
phc/env/tasks/humanoid_im_mcp.py, phc/learning/pnn.py):
- each primitive is a full actor MLP on the imitation obs, normalised with the running stats it
  was trained with (frozen with it);
- the composer is an MLP on the normalised obs giving one weight per primitive; the PHC+ config
  has no softmax and the MLP ends with its activation (SiLU; ReLU for the ICCV models), so the
  weights are unnormalised and (for ReLU) non-negative;
- executed action = sum_k w_k * mu_k. (The paper describes a normalised multiplicative-Gaussian
  composition; the code form is used so released checkpoints behave the same.)
PPO acts in weight space: the composer's output is the action mean the trainer perturbs with its
fixed std, and the env receives `compose_action(weights, means)`.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from train.networks import ACTIVATIONS, Actor, mlp
from train.normalizer import RunningNormalizer


class PrimitiveStack(nn.Module):
    """K frozen primitive actors. `means(obs)` -> (B, K, act_dim) action means.

    With `obs_normalizer` (the primitives' training stats, frozen) `obs` is the raw observation;
    without it `obs` must already be normalised the way the primitives expect."""

    def __init__(self, actors: list[Actor], obs_normalizer: RunningNormalizer | None = None):
        super().__init__()
        if len(actors) == 0:
            raise ValueError("PrimitiveStack: needs at least one primitive actor")
        dims = {(a.obs_dim, a.act_dim) for a in actors}
        if len(dims) != 1:
            raise ValueError(f"PrimitiveStack: primitives disagree on (obs_dim, act_dim): {sorted(dims)}")
        self.obs_dim, self.act_dim = actors[0].obs_dim, actors[0].act_dim
        # Copies, so freezing here never touches a primitive that is still being trained elsewhere.
        self.primitives = nn.ModuleList(copy.deepcopy(a) for a in actors)
        self.obs_normalizer = copy.deepcopy(obs_normalizer) if obs_normalizer is not None else None
        for p in self.parameters():
            p.requires_grad_(False)
        self.eval()

    @property
    def num_primitives(self) -> int:
        return len(self.primitives)

    def train(self, mode: bool = True):  # frozen: stays in eval mode whatever the caller's mode
        return super().train(False)

    @torch.no_grad()
    def means(self, obs: torch.Tensor) -> torch.Tensor:
        obs_norm = self.obs_normalizer(obs) if self.obs_normalizer is not None else obs
        return torch.stack([actor(obs_norm) for actor in self.primitives], dim=1)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.means(obs)


class Composer(nn.Module):
    """Normalised observation (B, obs_dim) -> primitive weights (B, K): MLP ending with its
    activation, no softmax."""

    def __init__(self, obs_dim: int, num_primitives: int, hidden: tuple[int, ...], activation: str = "silu"):
        super().__init__()
        self.obs_dim, self.num_primitives = obs_dim, num_primitives
        self.net = nn.Sequential(mlp(obs_dim, tuple(hidden), num_primitives, activation), ACTIVATIONS[activation]())

    @property
    def last_linear(self) -> nn.Linear:
        return self.net[0][-1]

    def forward(self, obs_norm: torch.Tensor) -> torch.Tensor:
        return self.net(obs_norm)


def compose_action(weights: torch.Tensor, primitive_means: torch.Tensor) -> torch.Tensor:
    """sum_k w_k * mu_k: weights (B, K), primitive_means (B, K, act_dim) -> (B, act_dim)."""
    if weights.shape != primitive_means.shape[:2]:
        raise ValueError(f"compose_action: weights {tuple(weights.shape)} do not match primitive means "
                         f"{tuple(primitive_means.shape)} in (batch, primitives)")
    return torch.einsum("bk,bka->ba", weights, primitive_means)
