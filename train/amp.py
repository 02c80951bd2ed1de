"""Adversarial motion prior (AMP) pieces: discriminator, its loss, the style reward and the
replay buffer of past policy AMP observations.

Follows the released code (ZhengyiLuo/PHC phc/learning/amp_agent.py, same values as
nv-tlabs/ASE ase/learning/amp_agent.py and ase/data/cfg/train/rlg/amp_humanoid.yaml):

    loss = 0.5 * (BCE(D(agent & replay), 0) + BCE(D(demo), 1))
         + 0.01 * sum(w_logit^2)                         # logit-layer L2
         + 5    * mean_b ||d logit_b / d demo_norm_b||^2 # gradient penalty
         + 1e-4 * sum over all layers of w^2             # weight decay (weights, not biases)
    r_style = -log(max(1 - sigmoid(logit), 1e-4)) * 2

The gradient penalty is taken with respect to the *normalised* demo input (what the MLP sees),
as in the released code where `requires_grad_` is set after `_preproc_amp_obs`.
The total is returned unweighted; the trainer multiplies it by `AMPConfig.disc_coef` (5) when it
adds it to the PPO loss, as the released code does.

Inputs are the env's AMP observations: `env.amp_obs` / `info["amp_obs"]` (policy, fake), each
(W, amp_steps * amp_obs_dim), and for the real side (AMPConfig.demo_source) either histories of
the motion library at random clip times, `env.sample_amp_demo(n)` ("library", as the released
code's demo buffer), or the reference's history of the same samples, `info["amp_obs_ref"]`
("reference").
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from train.networks import ACTIVATIONS
from train.normalizer import RunningNormalizer


DEMO_SOURCES = ("library", "reference")


@dataclass
class AMPConfig:
    # off: the plain imitator (no discriminator, env reward unchanged, checkpoints as before)
    enabled: bool = False
    disc_hidden: tuple[int, ...] = (1024, 512)
    disc_activation: str = "relu"
    logit_reg: float = 0.01  # L2 on the final linear layer's weights
    grad_penalty: float = 5.0  # on ||d logit / d normalised demo obs||^2
    weight_decay: float = 1e-4  # sum of squared weights of every linear layer
    disc_coef: float = 5.0  # weight of the discriminator loss in the total loss
    disc_reward_scale: float = 2.0
    task_reward_w: float = 0.5  # r = task_reward_w * (r_im + r_pow) + disc_reward_w * r_amp
    disc_reward_w: float = 0.5
    replay_capacity: int = 200_000
    replay_keep_prob: float = 0.01
    amp_minibatch: int = 4096  # agent (and as many replay and demo) rows per PPO minibatch
    # the discriminator's real rows: "library" (histories of the motion library at random clip times,
    # drawn afresh every iteration by env.sample_amp_demo, as the released code's demo buffer) or
    # "reference" (the reference's history of the same samples; during a fail-state hold that is one
    # frozen pose repeated, which no motion looks like)
    demo_source: str = "library"
    # the public code's getup_schedule (its composer config): while the run's sample count is below
    # this (after --init-from the count goes on from the file's), every new episode starts fallen (fail-state probabilities recovery 0, fallen 1, far 0)
    # and the reward is the style reward (disc 1) plus getup_task_reward_w times the task reward
    # (the public code: 0), so that getting up is rewarded for looking like the motion data; then
    # the env's own probabilities and the mix above. 0: off
    getup_samples: int = 0
    # the task reward's weight in that phase (r = w * (r_task + r_pow) + 1 * r_amp). The public code's
    # 0 relies on motion data that shows getting up (AMASS has such clips); ours (Bandai Namco, CMU
    # 131) has none, so the style reward has no way up from the ground to reward, while the env's
    # point-goal reward (zero_out_far) pays for every cm the root rises towards the reference's
    getup_task_reward_w: float = 0.0

    def __post_init__(self):
        self.disc_hidden = tuple(int(h) for h in self.disc_hidden)
        if self.getup_samples < 0:
            raise ValueError(f"AMPConfig.getup_samples must be >= 0 (0: off), got {self.getup_samples}")
        if not 0.0 <= self.getup_task_reward_w < float("inf"):  # NaN fails too
            raise ValueError(f"AMPConfig.getup_task_reward_w must be a finite number >= 0, got {self.getup_task_reward_w}")
        if self.disc_activation not in ACTIVATIONS:
            raise ValueError(f"AMPConfig.disc_activation must be one of {sorted(ACTIVATIONS)}, "
                             f"got {self.disc_activation!r}")
        if not 0.0 <= self.replay_keep_prob <= 1.0:
            raise ValueError(f"AMPConfig.replay_keep_prob must be in [0, 1], got {self.replay_keep_prob}")
        for name in ("replay_capacity", "amp_minibatch"):
            if getattr(self, name) < 1:
                raise ValueError(f"AMPConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.demo_source not in DEMO_SOURCES:
            raise ValueError(f"AMPConfig.demo_source must be one of {DEMO_SOURCES}, got {self.demo_source!r}")


class Discriminator(nn.Module):
    """Raw AMP observation (B, obs_dim) -> logit (B,). Input normalised by its own running stats."""

    def __init__(self, obs_dim: int, hidden: tuple[int, ...] = (1024, 512), activation: str = "relu", device=None):
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(f"unknown activation {activation!r}; expected one of {sorted(ACTIVATIONS)}")
        self.obs_dim = obs_dim
        self.normalizer = RunningNormalizer(obs_dim, device=device)
        layers: list[nn.Module] = []
        width = obs_dim
        for h in hidden:
            layers += [nn.Linear(width, h), ACTIVATIONS[activation]()]
            width = h
        self.trunk = nn.Sequential(*layers)
        self.logit = nn.Linear(width, 1)
        # As the released code: logit layer uniform(-1, 1), zero bias.
        nn.init.uniform_(self.logit.weight, -1.0, 1.0)
        nn.init.zeros_(self.logit.bias)
        self.to(device)

    def linear_layers(self) -> list[nn.Linear]:
        return [m for m in self.trunk if isinstance(m, nn.Linear)] + [self.logit]

    def logit_from_normalized(self, obs_norm: torch.Tensor) -> torch.Tensor:
        return self.logit(self.trunk(obs_norm)).squeeze(-1)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.logit_from_normalized(self.normalizer(obs))


def discriminator_loss(
    disc: Discriminator, demo_obs: torch.Tensor, agent_obs: torch.Tensor, cfg: AMPConfig
) -> dict[str, torch.Tensor]:
    """Loss terms (0-d tensors) for raw demo obs (real) and agent obs (fake: current rollout and
    replay samples concatenated by the caller). Keys: bce_agent, bce_demo, bce (0.5 * sum),
    logit_l2, grad_penalty, weight_l2 (unweighted values), total (weighted sum), and the
    accuracies agent_acc / demo_acc for logging."""
    agent_logit = disc(agent_obs)
    # The penalty is w.r.t. the normalised input; a leaf copy so no grad reaches the caller's tensor.
    demo_norm = disc.normalizer(demo_obs).detach().requires_grad_(True)
    demo_logit = disc.logit_from_normalized(demo_norm)

    bce_agent = F.binary_cross_entropy_with_logits(agent_logit, torch.zeros_like(agent_logit))
    bce_demo = F.binary_cross_entropy_with_logits(demo_logit, torch.ones_like(demo_logit))
    bce = 0.5 * (bce_agent + bce_demo)

    logit_l2 = disc.logit.weight.square().sum()

    # create_graph so the penalty itself is differentiated w.r.t. the weights.
    (demo_grad,) = torch.autograd.grad(demo_logit.sum(), demo_norm, create_graph=True)
    grad_penalty = demo_grad.square().sum(-1).mean()

    weight_l2 = sum(layer.weight.square().sum() for layer in disc.linear_layers())

    total = bce + cfg.logit_reg * logit_l2 + cfg.grad_penalty * grad_penalty + cfg.weight_decay * weight_l2
    with torch.no_grad():
        agent_acc = (agent_logit < 0).float().mean()
        demo_acc = (demo_logit > 0).float().mean()
    return {
        "bce_agent": bce_agent,
        "bce_demo": bce_demo,
        "bce": bce,
        "logit_l2": logit_l2,
        "grad_penalty": grad_penalty,
        "weight_l2": weight_l2,
        "total": total,
        "agent_acc": agent_acc,
        "demo_acc": demo_acc,
    }


@torch.no_grad()
def style_reward(disc: Discriminator, obs: torch.Tensor, scale: float = 2.0) -> torch.Tensor:
    """(B,) style reward -log(max(1 - D(obs), 1e-4)) * scale for raw AMP obs (B, obs_dim)."""
    prob_real = torch.sigmoid(disc(obs))
    return -torch.log(torch.clamp_min(1.0 - prob_real, 1e-4)) * scale


def mix_rewards(task_reward: torch.Tensor, style: torch.Tensor, cfg: AMPConfig) -> torch.Tensor:
    """r = task_reward_w * task + disc_reward_w * style; task already holds r_im + r_pow."""
    return cfg.task_reward_w * task_reward + cfg.disc_reward_w * style


class ReplayBuffer:
    """Fixed-capacity ring of past agent AMP observations, on device.

    As the released code (`_store_replay_amp_obs`): until the buffer has been filled once every row
    is stored; afterwards each row is kept with probability `keep_prob`, so the buffer holds a slow
    sample of older policies. Insert and sample stay on device with no host sync: the write head
    and counts are device tensors, and rows that are not kept are written to one spare slot past
    the end instead of being removed by a boolean mask (which would need the kept count on host).
    """

    def __init__(self, obs_dim: int, capacity: int = 200_000, keep_prob: float = 0.01, device=None,
                 generator: torch.Generator | None = None):
        if capacity < 1:
            raise ValueError(f"ReplayBuffer: capacity must be >= 1, got {capacity}")
        self.obs_dim, self.capacity, self.keep_prob = obs_dim, capacity, keep_prob
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.generator = generator
        self._rows = torch.zeros(capacity + 1, obs_dim, device=self.device)  # last row: discard slot
        self._head = torch.zeros((), dtype=torch.long, device=self.device)  # next write position
        self._size = torch.zeros((), dtype=torch.long, device=self.device)  # valid rows, <= capacity
        self._total = torch.zeros((), dtype=torch.long, device=self.device)  # rows ever stored

    def __len__(self) -> int:  # host sync; for tests and logging only
        return int(self._size)

    @property
    def total_stored(self) -> int:
        return int(self._total)

    def _rand(self, n: int) -> torch.Tensor:
        return torch.rand(n, device=self.device, generator=self.generator)

    @torch.no_grad()
    def insert(self, obs: torch.Tensor) -> None:
        obs = obs.reshape(-1, self.obs_dim).to(self._rows.dtype)
        if obs.shape[0] > self.capacity:
            # More rows than fit: shuffle, so the kept rows that get a slot (rank < capacity) are a
            # random subset of the kept rows, as the released code's randperm after the keep mask.
            obs = obs[torch.randperm(obs.shape[0], device=self.device, generator=self.generator)]
        filled_once = self._total > self.capacity
        keep = ~filled_once | (self._rand(obs.shape[0]) < self.keep_prob)
        rank = torch.cumsum(keep.long(), 0) - 1  # position among the kept rows
        keep = keep & (rank < self.capacity)
        slot = torch.where(keep, (self._head + rank) % self.capacity, torch.full_like(rank, self.capacity))
        self._rows[slot] = obs
        n_kept = keep.long().sum()
        self._head.copy_((self._head + n_kept) % self.capacity)
        self._size.copy_(torch.clamp_max(self._size + n_kept, self.capacity))
        self._total.add_(n_kept)

    @torch.no_grad()
    def sample(self, n: int) -> torch.Tensor:
        """n rows drawn uniformly with replacement from the stored rows (zeros if empty)."""
        idx = (self._rand(n) * self._size).long().clamp_max(self.capacity - 1)
        return self._rows[idx]

    def state_dict(self) -> dict:
        return {"rows": self._rows, "head": self._head, "size": self._size, "total": self._total}

    def load_state_dict(self, state: dict) -> None:
        if state["rows"].shape != self._rows.shape:
            raise ValueError(f"ReplayBuffer.load_state_dict: field 'rows' has shape {tuple(state['rows'].shape)}, "
                             f"expected {tuple(self._rows.shape)}")
        self._rows.copy_(state["rows"])
        self._head.copy_(state["head"])
        self._size.copy_(state["size"])
        self._total.copy_(state["total"])


class AMP:
    """The discriminator's share of a PPO run (the runner calls it; PPO holds the optimizer):

        reward = amp.mix_step(t, env_reward, info)      # per rollout step: stores the AMP obs,
                                                        # returns 0.5 * env_reward + 0.5 * style
        amp.prepare_update()                            # after the rollout: normalizer merge
        ppo.update(aux_loss=amp.minibatch_loss)         # disc_coef * discriminator loss per minibatch
        amp.finish_update()                             # the rollout's agent obs into the replay

    As the released code: the style reward of a step is scored on the transition's agent
    history with the discriminator of the rollout (it changes only in the update); each PPO
    minibatch trains the discriminator on its first `amp_minibatch` agent rows plus as many
    replay rows (the agent rows again while the replay is empty) against as many demo rows:
    with demo_source "library" a fresh draw of horizon x worlds motion-library histories per
    rollout (`demo_source(n)`, the env's sample_amp_demo), with "reference" the reference
    motion's features of the same samples (`info["amp_obs_ref"]`). The input
    normalizer merges the rollout's agent and demo rows once per rollout (frozen in the update,
    like the observation normalizer). Replay draws use torch's global RNG, which the runner's
    checkpoints restore.
    """

    def __init__(self, amp_obs_dim: int, horizon: int, num_worlds: int, cfg: AMPConfig, device=None,
                 demo_source=None):
        if cfg.demo_source == "library" and demo_source is None:
            raise ValueError("AMPConfig.demo_source is 'library' but the env has no sample_amp_demo(n); "
                             "use demo_source = 'reference'")
        self.cfg, self.amp_obs_dim = cfg, amp_obs_dim
        self.demo_source = demo_source if cfg.demo_source == "library" else None
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.disc = Discriminator(amp_obs_dim, cfg.disc_hidden, cfg.disc_activation, device=self.device)
        self.replay = ReplayBuffer(amp_obs_dim, cfg.replay_capacity, cfg.replay_keep_prob, device=self.device)
        shape = (horizon, num_worlds)
        self.agent_obs = torch.zeros(*shape, amp_obs_dim, device=self.device)
        self.demo_obs = torch.zeros(*shape, amp_obs_dim, device=self.device)
        self.style = torch.zeros(*shape, device=self.device)
        self._replay_empty = True

    @torch.no_grad()
    def mix_step(self, t: int, task_reward: torch.Tensor, info: dict, getup: bool = False) -> torch.Tensor:
        """Store step t's AMP obs; return the training reward mix_rewards(task_reward, style), or
        in the get-up phase getup_task_reward_w * task_reward + style (the public code: task
        weight 0, style weight 1)."""
        if "amp_obs" not in info or "amp_obs_ref" not in info:
            raise KeyError("AMP: the env's step info has no 'amp_obs' / 'amp_obs_ref' (ImitationConfig.compute_amp_obs)")
        self.agent_obs[t].copy_(info["amp_obs"])
        if self.demo_source is None:
            self.demo_obs[t].copy_(info["amp_obs_ref"])
        style = style_reward(self.disc, self.agent_obs[t], self.cfg.disc_reward_scale)
        self.style[t].copy_(style)
        if getup:
            w = self.cfg.getup_task_reward_w
            return w * task_reward + style if w else style
        return mix_rewards(task_reward, style, self.cfg)

    @torch.no_grad()
    def prepare_update(self) -> None:
        d = self.amp_obs_dim
        if self.demo_source is not None:  # this rollout's demo rows, fresh from the motion library
            self.demo_obs.view(-1, d).copy_(self.demo_source(self.demo_obs[..., 0].numel()))
        # every rank ends with the same statistics (a plain merge in one process)
        self.disc.normalizer.update(torch.cat([self.agent_obs.view(-1, d), self.demo_obs.view(-1, d)]),
                                    across_ranks=True)
        self._replay_empty = len(self.replay) == 0  # one host read per iteration

    def minibatch_loss(self, idx: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """(disc_coef * discriminator loss, stats) on the PPO minibatch of sample indices idx."""
        d = self.amp_obs_dim
        rows = idx[: min(self.cfg.amp_minibatch, idx.numel())]
        agent = self.agent_obs.view(-1, d)[rows]
        demo = self.demo_obs.view(-1, d)[rows]
        replay = agent if self._replay_empty else self.replay.sample(rows.numel())
        out = discriminator_loss(self.disc, demo, torch.cat([agent, replay]), self.cfg)
        stats = {"amp/disc_loss": out["total"], "amp/disc_bce": out["bce"],
                 "amp/disc_grad_penalty": out["grad_penalty"],
                 "amp/disc_acc_fake": out["agent_acc"], "amp/disc_acc_real": out["demo_acc"]}
        return self.cfg.disc_coef * out["total"], stats

    @torch.no_grad()
    def finish_update(self) -> None:
        self.replay.insert(self.agent_obs.view(-1, self.amp_obs_dim))

    def rollout_stats(self) -> dict[str, torch.Tensor]:
        """0-d device tensors of the last rollout (read when logging)."""
        return {"amp/style_reward": self.style.mean()}

    def state_dict(self, include_replay: bool = True) -> dict:
        return {"amp_obs_dim": self.amp_obs_dim, "disc": self.disc.state_dict(),
                "replay": self.replay.state_dict() if include_replay else None}

    def load_state_dict(self, state: dict, where: str = "AMP state") -> None:
        if int(state["amp_obs_dim"]) != self.amp_obs_dim:
            raise ValueError(f"{where}: field 'amp.amp_obs_dim' is {state['amp_obs_dim']}, the env has {self.amp_obs_dim}")
        try:
            self.disc.load_state_dict(state["disc"])
        except RuntimeError as e:  # shapes of another AMPConfig.disc_hidden
            raise ValueError(f"{where}: field 'amp.disc' does not fit AMPConfig.disc_hidden "
                             f"{self.cfg.disc_hidden} ({e})") from e
        if state["replay"] is None:  # a numbered checkpoint: the replay refills from the next rollouts
            print(f"[amp] note: {where} holds no replay buffer; it starts empty (not a bitwise resume)")
        else:
            self.replay.load_state_dict(state["replay"])
