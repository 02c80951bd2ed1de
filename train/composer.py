"""PHC primitives and composer: K frozen primitive actors mixed by a trained composer.

As the released code (ZhengyiLuo/PHC phc/learning/amp_network_mcp_builder.py,
phc/env/tasks/humanoid_im_mcp.py, phc/learning/pnn.py):
- each primitive is a full actor MLP on the imitation obs, normalised with the running stats it
  was trained with (frozen with it);
- the composer is an MLP on the normalised obs giving one weight per primitive; the PHC+ config
  has no softmax and the MLP ends with its activation (SiLU; ReLU for the ICCV models), so the
  weights are unnormalised and (for ReLU) non-negative;
- executed action = sum_k w_k * mu_k with each w_k clamped to [-1, 1] (the weights are the PPO
  actions, which rl_games clamps). (The paper describes a normalised multiplicative-Gaussian
  composition; the code form is used so released checkpoints behave the same.) The env then
  clamps the composite as it clamps every action (clip_actions); the public code passes it to
  the PD targets unclamped.
PPO acts in weight space: the composer's output is the action mean the trainer perturbs with its
fixed std, and the env receives `compose_action(weights, means)` (`ComposedActionEnv` wraps an
env that way for the runner and the clip evaluator).
"""

from __future__ import annotations

import copy
import math

import torch
from torch import nn

from train.action_env import MappedActionEnv
from train.networks import ACTIVATIONS, Actor, mlp
from train.normalizer import RunningNormalizer


class PrimitiveStack(nn.Module):
    """K frozen primitive actors. `means(obs)` -> (B, K, act_dim) action means.

    With `obs_normalizer` (the primitives' training stats, frozen) `obs` is the raw observation;
    without it `obs` must already be normalised the way the primitives expect. A list of K
    normalizers gives each primitive its own (the PHC+ stages train each primitive with its own
    running statistics); one normalizer is shared by all."""

    def __init__(self, actors: list[Actor],
                 obs_normalizer: RunningNormalizer | list[RunningNormalizer] | None = None):
        super().__init__()
        if len(actors) == 0:
            raise ValueError("PrimitiveStack: needs at least one primitive actor")
        dims = {(a.obs_dim, a.act_dim) for a in actors}
        if len(dims) != 1:
            raise ValueError(f"PrimitiveStack: primitives disagree on (obs_dim, act_dim): {sorted(dims)}")
        self.obs_dim, self.act_dim = actors[0].obs_dim, actors[0].act_dim
        # Copies, so freezing here never touches a primitive that is still being trained elsewhere.
        self.primitives = nn.ModuleList(copy.deepcopy(a) for a in actors)
        if isinstance(obs_normalizer, (list, tuple)):
            if len(obs_normalizer) != len(actors):
                raise ValueError(f"PrimitiveStack: {len(obs_normalizer)} normalizers for {len(actors)} primitives")
            self.obs_normalizers = nn.ModuleList(copy.deepcopy(n) for n in obs_normalizer)
            self.obs_normalizer = None
        else:
            self.obs_normalizers = None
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
        if self.obs_normalizers is not None:
            return torch.stack([actor(norm(obs)) for actor, norm in zip(self.primitives, self.obs_normalizers)], dim=1)
        obs_norm = self.obs_normalizer(obs) if self.obs_normalizer is not None else obs
        return torch.stack([actor(obs_norm) for actor in self.primitives], dim=1)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.means(obs)


class Composer(nn.Module):
    """Normalised observation (B, obs_dim) -> primitive weights (B, K): MLP ending with its
    activation, no softmax."""

    kind = "composer"  # the runner records it in checkpoints (PPO's actor is not the MLP Actor)

    def __init__(self, obs_dim: int, num_primitives: int, hidden: tuple[int, ...], activation: str = "silu"):
        super().__init__()
        self.obs_dim, self.num_primitives, self.activation = obs_dim, num_primitives, activation
        self.act_dim = num_primitives
        self.net = nn.Sequential(mlp(obs_dim, tuple(hidden), num_primitives, activation), ACTIVATIONS[activation]())

    @property
    def last_linear(self) -> nn.Linear:
        return self.net[0][-1]

    @torch.no_grad()
    def start_as_primitive(self, k: int) -> None:
        """Output weights close to the one-hot e_k for every obs: a tiny last layer and a bias with
        act(b_k) = 1, act(b_j) = 0. The composed policy then starts as primitive k (the all-clip
        tracker P(0) in PHC+) instead of as a zero action."""
        if not 0 <= k < self.num_primitives:
            raise ValueError(f"Composer.start_as_primitive: k must be in [0, {self.num_primitives}), got {k}")
        nn.init.uniform_(self.last_linear.weight, -1e-3, 1e-3)
        bias = torch.zeros(self.num_primitives)
        bias[k] = _inverse_activation_at_one(self.activation)
        self.last_linear.bias.copy_(bias)

    def forward(self, obs_norm: torch.Tensor) -> torch.Tensor:
        return self.net(obs_norm)


def _inverse_activation_at_one(activation: str) -> float:
    """b with act(b) = 1 (relu: 1; silu: b * sigmoid(b) = 1, b ~ 1.2785, by bisection)."""
    if activation == "relu":
        return 1.0
    lo, hi = 0.0, 2.0  # silu is increasing on [0, inf): silu(0) = 0 < 1 < silu(2)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if mid / (1.0 + math.exp(-mid)) < 1.0 else (lo, mid)
    return 0.5 * (lo + hi)


class ComposedActionEnv(MappedActionEnv):
    """An env whose actions are primitive weights (B, K): ``step(w)`` runs the wrapped env on
    ``compose_action(w, stack.means(obs))`` for the obs the weights were chosen on. Everything
    else (motions, set_clip_weights, AMP observations, state_dict) is the wrapped env's."""

    def __init__(self, env, stack: PrimitiveStack):
        if stack.obs_dim != env.obs_dim or stack.act_dim != env.act_dim:
            raise ValueError(f"ComposedActionEnv: primitives take {stack.obs_dim} obs and give {stack.act_dim} "
                             f"actions, the env has {env.obs_dim} / {env.act_dim}")
        super().__init__(env, stack.num_primitives)
        self.stack = stack

    def env_actions(self, obs: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        return compose_action(weights, self.stack.means(obs))


def compose_action(weights: torch.Tensor, primitive_means: torch.Tensor) -> torch.Tensor:
    """sum_k clamp(w_k, -1, 1) * mu_k: weights (B, K), primitive_means (B, K, act_dim) -> (B, act_dim).
    The clamp is rl_games's of every PPO action, here the composer's weights (training and play)."""
    if weights.shape != primitive_means.shape[:2]:
        raise ValueError(f"compose_action: weights {tuple(weights.shape)} do not match primitive means "
                         f"{tuple(primitive_means.shape)} in (batch, primitives)")
    return torch.einsum("bk,bka->ba", weights.clamp(-1.0, 1.0), primitive_means)
