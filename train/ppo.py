"""PPO with a fixed action std (the PHC+ recipe of ZhengyiLuo/PHC phc/data/cfg/learning/im_big.yaml), in the rsl_rl shape:

    actions = ppo.act(obs)                       # stores obs, actions, log-probs, values
    obs, reward, done, info = env.step(actions)
    ppo.process_step(reward, done, info)         # stores rewards, episode ends
    ...                                          # horizon times
    ppo.compute_returns(obs)                     # GAE; merges the rollout's normalizer statistics
    losses = ppo.update()                        # dict of 0-d device tensors

An auxiliary module trained in the same gradient steps (the AMP discriminator) joins with
``ppo.add_auxiliary(module)`` (its parameters share the Adam optimizer, the gradient averaging
and the grad-norm clip, as the single optimizer of the public code) and
``ppo.update(aux_loss=fn)``, where ``fn(sample_indices)`` returns (weighted loss, stats dict).

Nothing in act / process_step reads a value back to the host, so a rollout never waits on the GPU.
"""

from __future__ import annotations

import math

import torch

from train import distributed
from train.config import NetworkConfig, PPOConfig
from train.networks import Actor, Critic
from train.normalizer import RunningNormalizer

LOG_2PI = math.log(2.0 * math.pi)


# ---------------------------------------------------------------------------- pure functions
def gaussian_log_prob(actions: torch.Tensor, mean: torch.Tensor, log_std: float) -> torch.Tensor:
    """Log-density of a diagonal Gaussian with one fixed log-std, summed over the last dim."""
    z = (actions - mean) * math.exp(-log_std)
    return -0.5 * (z * z).sum(-1) - actions.shape[-1] * (log_std + 0.5 * LOG_2PI)


def compute_gae(rewards: torch.Tensor, values: torch.Tensor, episode_end: torch.Tensor,
                last_values: torch.Tensor, gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimation over a (H, W) rollout.

    rewards already include the time-out bootstrap (gamma * V(s_t) where truncated), so any
    episode end cuts the recursion: episode_end (H, W) is 1.0 where step t ended its episode.
    last_values (W,) = V of the obs after the last step. Returns (advantages, returns), (H, W)."""
    horizon = rewards.shape[0]
    advantages = torch.zeros_like(rewards)
    running = torch.zeros_like(last_values)
    for t in reversed(range(horizon)):
        next_values = last_values if t == horizon - 1 else values[t + 1]
        not_end = 1.0 - episode_end[t]
        delta = rewards[t] + gamma * next_values * not_end - values[t]
        running = delta + gamma * lam * not_end * running
        advantages[t] = running
    return advantages, advantages + values


def clipped_surrogate_loss(log_prob: torch.Tensor, old_log_prob: torch.Tensor, advantages: torch.Tensor,
                           clip_ratio: float) -> torch.Tensor:
    ratio = torch.exp(log_prob - old_log_prob)
    unclipped = -advantages * ratio
    clipped = -advantages * ratio.clamp(1.0 - clip_ratio, 1.0 + clip_ratio)
    return torch.maximum(unclipped, clipped).mean()


def value_loss(values: torch.Tensor, old_values: torch.Tensor, returns: torch.Tensor,
               value_clip: float | None) -> torch.Tensor:
    """Mean squared error, as the public PHC code's critic loss (ASE common_agent: c_loss =
    mean((V - R)^2), weighted by critic_coef, with no 0.5); with value_clip, the PPO2 clipped
    form: the worse of the new prediction and the prediction kept within value_clip of the old."""
    error_sq = (values - returns) ** 2
    if value_clip is not None:
        values_clipped = old_values + (values - old_values).clamp(-value_clip, value_clip)
        error_sq = torch.maximum(error_sq, (values_clipped - returns) ** 2)
    return error_sq.mean()


def bounds_loss(mean: torch.Tensor, soft_limit: float = 1.0) -> torch.Tensor:
    """Squared excess of the action mean beyond +-soft_limit, summed over action dims, batch mean."""
    high = (mean - soft_limit).clamp_min(0.0) ** 2
    low = (mean + soft_limit).clamp_max(0.0) ** 2
    return (high + low).sum(-1).mean()


def configure_precision(precision: str, device: torch.device) -> bool:
    """Set TF32 matmuls for "bf16"/"tf32" on CUDA. Returns whether to autocast to bf16."""
    if device.type == "cuda":
        torch.set_float32_matmul_precision("high" if precision in ("bf16", "tf32") else "highest")
    return precision == "bf16"


# ---------------------------------------------------------------------------- storage
class RolloutStorage:
    """Preallocated (horizon, num_worlds, ...) tensors of one rollout, on the training device."""

    def __init__(self, horizon: int, num_worlds: int, obs_dim: int, act_dim: int, device: torch.device,
                 noise_dim: int = 0):
        def zeros(*shape):
            return torch.zeros(horizon, num_worlds, *shape, device=device)

        self.horizon, self.num_worlds = horizon, num_worlds
        self.obs_norm = zeros(obs_dim)  # normalized with the statistics the actor saw
        # the actor's own noise of each step (an actor with noise_dim > 0, e.g. a sampled latent):
        # the update re-evaluates the policy with the rollout's draw, so the ratio is the policy's
        self.actor_noise = zeros(noise_dim) if noise_dim else None
        self.actions = zeros(act_dim)
        self.log_prob = zeros()
        self.values = zeros()  # V(s_t) in return units (denormalized)
        self.rewards = zeros()  # env reward + gamma * V(s_t) on time-outs
        self.episode_end = zeros()  # 1.0 where step t ended the episode
        self.advantages = zeros()
        self.returns = zeros()
        self.step = 0


# ---------------------------------------------------------------------------- algorithm
class PPO:
    def __init__(self, obs_dim: int, act_dim: int, num_worlds: int, cfg: PPOConfig, network: NetworkConfig,
                 device: str | torch.device = "cpu", precision: str = "fp32", actor: torch.nn.Module | None = None):
        """actor: a module mapping normalized obs (B, obs_dim) to action means (B, act_dim) in
        place of the MLP of ``network`` (the PHC+ composer); the critic is always the MLP."""
        self.cfg, self.network_cfg = cfg, network
        self.obs_dim, self.act_dim, self.num_worlds = obs_dim, act_dim, num_worlds
        self.device = torch.device(device)
        self.use_bf16 = configure_precision(precision, self.device)

        if actor is None:
            actor = Actor(obs_dim, act_dim, network.actor_hidden, network.activation)
        self.actor = actor.to(self.device)
        self.critic = Critic(obs_dim, network.critic_hidden, network.activation).to(self.device)
        self.obs_normalizer = RunningNormalizer(obs_dim, device=self.device)
        self.value_normalizer = RunningNormalizer(1, device=self.device)
        # every trained parameter: actor, critic and any auxiliary module (add_auxiliary)
        self.params = list(self.actor.parameters()) + list(self.critic.parameters())
        # The rate lives on the device (a 0-d float32 tensor, which the fused Adam reads there;
        # every parameter group holds this one tensor), so the adaptive schedule moves it after
        # every minibatch without a host read: the CPU keeps queueing work ahead of the GPU.
        self._lr = torch.tensor(cfg.learning_rate, dtype=torch.float32, device=self.device)
        self.optimizer = torch.optim.Adam(self.params, lr=self._lr, eps=cfg.adam_eps, fused=True)
        # an actor with noise_dim > 0 takes (obs_norm, noise): its noise is drawn here and stored
        self.storage = RolloutStorage(cfg.horizon, num_worlds, obs_dim, act_dim, self.device,
                                      noise_dim=int(getattr(self.actor, "noise_dim", 0)))
        self.action_std = math.exp(cfg.action_log_std)
        # Sums of this rollout's raw observations, merged into the normalizer after the rollout.
        self._obs_sum = torch.zeros(obs_dim, dtype=torch.float64, device=self.device)
        self._obs_sumsq = torch.zeros(obs_dim, dtype=torch.float64, device=self.device)

    def add_auxiliary(self, module: torch.nn.Module) -> None:
        """Train module's parameters with the same optimizer (a second parameter group, same
        learning rate) in the same gradient steps; its loss comes from update(aux_loss=...)."""
        params = [p for p in module.parameters() if p.requires_grad]
        self.optimizer.add_param_group({"params": params})
        self.set_learning_rate(self.learning_rate)  # the new group holds the same rate tensor
        self.params += params

    # -- helpers
    def _autocast(self):
        return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16, enabled=self.use_bf16)

    def normalize_obs(self, obs: torch.Tensor) -> torch.Tensor:
        return self.obs_normalizer.normalize(obs) if self.cfg.normalize_obs else obs

    def _values(self, obs_norm: torch.Tensor) -> torch.Tensor:
        """Critic output in return units."""
        with self._autocast():
            values_norm = self.critic(obs_norm).float()
        if self.cfg.normalize_value:
            return self.value_normalizer.denormalize(values_norm.unsqueeze(-1)).squeeze(-1)
        return values_norm

    def _actor_mean(self, obs_norm: torch.Tensor, noise: torch.Tensor | None) -> torch.Tensor:
        return (self.actor(obs_norm) if noise is None else self.actor(obs_norm, noise)).float()

    # -- rollout
    @torch.no_grad()
    def act(self, obs: torch.Tensor) -> torch.Tensor:
        """Sample actions (W, act_dim) for obs (W, obs_dim) and record the step's inputs."""
        s, t = self.storage, self.storage.step
        if t >= s.horizon:
            raise RuntimeError("PPO.act: rollout storage is full; call compute_returns and update first")
        if self.cfg.normalize_obs:
            obs64 = obs.to(torch.float64)
            self._obs_sum += obs64.sum(0)
            self._obs_sumsq += (obs64 * obs64).sum(0)
        obs_norm = self.normalize_obs(obs)
        noise = None
        if s.actor_noise is not None:
            noise = torch.randn(obs.shape[0], s.actor_noise.shape[-1], device=self.device)
            s.actor_noise[t].copy_(noise)
        with self._autocast():
            action_mean = self._actor_mean(obs_norm, noise)
        actions = action_mean + self.action_std * torch.randn_like(action_mean)
        s.obs_norm[t].copy_(obs_norm)
        s.actions[t].copy_(actions)
        s.log_prob[t].copy_(gaussian_log_prob(actions, action_mean, self.cfg.action_log_std))
        s.values[t].copy_(self._values(obs_norm))
        return actions

    @torch.no_grad()
    def process_step(self, reward: torch.Tensor, done: torch.Tensor, info: dict) -> None:
        """Record the env's answer to the last act(). Time-outs bootstrap as in rsl_rl: the value of
        the state the action was taken in stands in for the unseen value after the time-out."""
        s, t = self.storage, self.storage.step
        ended = done
        diverged = info.get("diverged")
        if diverged is not None:  # a diverged world was reset: its episode ended, with nothing to bootstrap
            ended = ended | diverged
        bootstrap = info["truncated"] & ~info["terminated"]
        if diverged is not None:
            bootstrap = bootstrap & ~diverged
        s.rewards[t].copy_(reward + self.cfg.gamma * s.values[t] * bootstrap.float())
        s.episode_end[t].copy_(ended.float())
        s.step = t + 1

    @torch.no_grad()
    def compute_returns(self, last_obs: torch.Tensor) -> None:
        s = self.storage
        if s.step != s.horizon:
            raise RuntimeError(f"PPO.compute_returns: rollout has {s.step} of {s.horizon} steps")
        last_values = self._values(self.normalize_obs(last_obs))
        advantages, returns = compute_gae(s.rewards, s.values, s.episode_end, last_values,
                                          self.cfg.gamma, self.cfg.lam)
        s.advantages.copy_(advantages)
        s.returns.copy_(returns)
        # The new statistics apply from the next rollout on; the update uses the stored inputs.
        if self.cfg.normalize_obs:
            # across ranks: every rank holds the same statistics (a plain merge in one process)
            self.obs_normalizer.merge_across_ranks(s.horizon * s.num_worlds, self._obs_sum, self._obs_sumsq)
            self._obs_sum.zero_()
            self._obs_sumsq.zero_()
        if self.cfg.normalize_value:
            self.value_normalizer.update(returns.reshape(-1, 1), across_ranks=True)

    # -- update
    def update(self, aux_loss=None, train_actor: bool = True) -> dict[str, torch.Tensor]:
        """Mini-epochs of minibatch gradient steps over the stored rollout. Returns means over all
        gradient steps as 0-d device tensors (read them when logging).

        train_actor=False: the critic (and any auxiliary module) learns alone; the actor gets no
        gradient, the learning rate is not adapted (the policy does not move), and the surrogate,
        bounds, KL and clip-fraction terms read 0 (a fresh critic's warm-up).

        aux_loss(idx) -> (loss, stats): an extra loss on the minibatch's sample indices (into the
        flattened (horizon * worlds) rollout), added to the PPO loss; its stats (0-d tensors)
        are averaged like the PPO losses and returned under their own keys."""
        cfg, s = self.cfg, self.storage
        num_samples = s.horizon * s.num_worlds
        obs_norm = s.obs_norm.reshape(num_samples, self.obs_dim)
        actions = s.actions.reshape(num_samples, self.act_dim)
        noise = None if s.actor_noise is None else s.actor_noise.reshape(num_samples, -1)
        old_log_prob = s.log_prob.reshape(num_samples)
        advantages = s.advantages.reshape(num_samples)
        if cfg.normalize_advantage:
            if distributed.is_distributed():
                advantages = self._normalize_advantages_across_ranks(advantages)
            else:
                advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        old_values, returns = s.values.reshape(num_samples), s.returns.reshape(num_samples)
        if cfg.normalize_value:  # the critic is trained in normalized units
            old_values = self.value_normalizer.normalize(old_values.unsqueeze(-1)).squeeze(-1)
            returns = self.value_normalizer.normalize(returns.unsqueeze(-1)).squeeze(-1)

        minibatch = min(cfg.minibatch_size, num_samples)
        num_minibatches = num_samples // minibatch
        params = self.params
        if not train_actor:  # the parameters that get a gradient (the same on every rank)
            actor_ids = {id(p) for p in self.actor.parameters()}
            params = [p for p in self.params if id(p) not in actor_ids]
        zero = torch.zeros((), device=self.device)
        sums = {k: zero.clone() for k in ("loss", "surrogate", "value", "bounds", "approx_kl", "clip_fraction",
                                          "grad_norm", "learning_rate")}
        for epoch in range(cfg.mini_epochs):
            order = torch.randperm(num_samples, device=self.device)
            for i in range(num_minibatches):
                idx = order[i * minibatch:(i + 1) * minibatch]
                with self._autocast():
                    action_mean = self._actor_mean(obs_norm[idx], None if noise is None else noise[idx]) \
                        if train_actor else None
                    values = self.critic(obs_norm[idx]).float()
                v_loss = value_loss(values, old_values[idx], returns[idx], cfg.value_clip if cfg.clip_value else None)
                if train_actor:
                    log_prob = gaussian_log_prob(actions[idx], action_mean, cfg.action_log_std)
                    # the KL of the policy so far; the update's first minibatch still has the
                    # rollout's policy (KL 0 by construction), so it is not counted
                    if cfg.lr_schedule == "adaptive" and (epoch, i) != (0, 0):
                        self._adapt_learning_rate(log_prob.detach() - old_log_prob[idx])
                    surrogate = clipped_surrogate_loss(log_prob, old_log_prob[idx], advantages[idx], cfg.clip_ratio)
                    b_loss = bounds_loss(action_mean, cfg.bounds_soft_limit)
                    loss = surrogate + cfg.critic_coef * v_loss + cfg.bounds_loss_coef * b_loss
                else:
                    log_prob = old_log_prob[idx]  # the policy is the rollout's
                    surrogate, b_loss = zero, zero
                    loss = cfg.critic_coef * v_loss
                if cfg.entropy_coef:  # the std is fixed: the entropy is a constant with no gradient
                    entropy = self.act_dim * (cfg.action_log_std + 0.5 * (1.0 + LOG_2PI))
                    loss = loss - cfg.entropy_coef * entropy
                # outside autocast: the discriminator's penalty wants fp32 tensors (its matmuls are
                # TF32 under the bf16 and tf32 precisions, configure_precision's process setting)
                if aux_loss is not None:
                    extra, extra_stats = aux_loss(idx)
                    loss = loss + extra
                    for k, v in extra_stats.items():
                        sums[k] = sums.get(k, zero) + v.detach()

                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                distributed.average_gradients_(params)  # before clipping: every rank clips the same gradient
                grad_norm = torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
                self.optimizer.step()

                with torch.no_grad():
                    log_ratio = log_prob - old_log_prob[idx]
                    sums["loss"] += loss.detach()
                    sums["surrogate"] += surrogate.detach()
                    sums["value"] += v_loss.detach()
                    sums["bounds"] += b_loss.detach()
                    sums["approx_kl"] += ((log_ratio.exp() - 1.0) - log_ratio).mean()
                    sums["clip_fraction"] += ((log_ratio.exp() - 1.0).abs() > cfg.clip_ratio).float().mean()
                    sums["grad_norm"] += grad_norm.detach()
                    sums["learning_rate"] += self._lr
        s.step = 0
        steps = cfg.mini_epochs * num_minibatches
        return {k: v / steps for k, v in sums.items()}

    @property
    def learning_rate(self) -> float:
        return float(self._lr)  # a host read: for logs and checkpoints, not the update loop

    def set_learning_rate(self, lr: float) -> None:
        """Every parameter group (the AMP discriminator too) follows this one rate."""
        self._lr.fill_(float(lr))
        for group in self.optimizer.param_groups:
            group["lr"] = self._lr

    def _adapt_learning_rate(self, log_ratio: torch.Tensor) -> None:
        """rsl_rl's adaptive rule on the approximate KL ((r - 1) - log r, mean over the minibatch,
        averaged over ranks so every rank keeps the same rate), computed on the device. Every
        parameter group (the AMP discriminator too) follows the policy's rate."""
        cfg = self.cfg
        kl = ((log_ratio.exp() - 1.0) - log_ratio).mean()
        if distributed.is_distributed():
            kl = distributed.all_reduce_sum_(kl.clone()) / distributed.world_size()
        lr = self._lr
        lowered = torch.clamp(lr / cfg.lr_factor, min=cfg.lr_min)
        raised = torch.clamp(lr * cfg.lr_factor, max=cfg.lr_max)
        lr.copy_(torch.where(kl > 2.0 * cfg.desired_kl, lowered,
                             torch.where(kl < 0.5 * cfg.desired_kl, raised, lr)))

    @staticmethod
    def _normalize_advantages_across_ranks(advantages: torch.Tensor) -> torch.Tensor:
        """(A - mean) / (std + 1e-8) with the mean and the (unbiased) std of all ranks' samples."""
        a64 = advantages.to(torch.float64)
        n = torch.tensor(float(a64.numel()), dtype=torch.float64, device=advantages.device)
        packed = distributed.all_reduce_sum_(torch.stack([a64.sum(), (a64 * a64).sum(), n]))
        total, total_sq, count = packed[0], packed[1], packed[2]
        mean = total / count
        var = ((total_sq - count * mean * mean) / (count - 1.0)).clamp_min(0.0)
        return ((advantages - mean.to(advantages.dtype)) / (var.sqrt().to(advantages.dtype) + 1e-8))

    # -- persistence
    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "obs_normalizer": self.obs_normalizer.state_dict(),
            "value_normalizer": self.value_normalizer.state_dict(),
            "optimizer": self._optimizer_state(),
        }

    def _optimizer_state(self) -> dict:
        """Adam's state with the rate as a float (a snapshot; the live tensor keeps moving)."""
        state = self.optimizer.state_dict()
        for group in state["param_groups"]:  # fresh dicts: the live groups keep the tensor
            group["lr"] = float(group["lr"])
        return state

    def load_state_dict(self, d: dict) -> None:
        self.actor.load_state_dict(d["actor"])
        self.critic.load_state_dict(d["critic"])
        self.obs_normalizer.load_state_dict(d["obs_normalizer"])
        self.value_normalizer.load_state_dict(d["value_normalizer"])
        # Adam takes its group flags from the file: files written on a CPU before the rate became
        # a tensor say fused=None, and the unfused Adam then reads a tensor rate to the host for
        # every parameter. This optimizer's own flags win (set before loading, so that the step
        # counters also land where the fused Adam keeps them).
        saved = d["optimizer"]
        saved = {**saved, "param_groups": [{**g, "fused": True, "foreach": None} for g in saved["param_groups"]]}
        self.optimizer.load_state_dict(saved)
        # the loaded groups hold copies of the saved rate (a tensor, or a float in older files):
        # point them back at the one device tensor the schedule moves
        self.set_learning_rate(float(self.optimizer.param_groups[0]["lr"]))
