"""A tiny VecEnv for trainer tests: a point mass in the plane that must follow a target moving
on a circle. Pure torch, deterministic given torch's RNG, with the protocol's info keys and
state_dict / load_state_dict, so PPO visibly learns it in seconds on CPU."""

from __future__ import annotations

import math

import torch


class FakeTrackingEnv:
    def __init__(self, num_worlds: int, device="cpu", max_steps: int = 48, dt: float = 0.1,
                 max_speed: float = 1.0, radius: float = 1.0, angular_speed: float = 0.6,
                 fail_distance: float = 0.6):
        self.num_worlds, self.device = num_worlds, torch.device(device)
        self.obs_dim, self.act_dim = 4, 2
        self.obs_layout = {"error": slice(0, 2), "target_vel": slice(2, 4)}
        self.max_steps, self.dt, self.max_speed = max_steps, dt, max_speed
        self.radius, self.angular_speed, self.fail_distance = radius, angular_speed, fail_distance
        w = num_worlds
        self.pos = torch.zeros(w, 2, device=self.device)
        self.phase = torch.zeros(w, device=self.device)  # target angle at the episode start
        self.time = torch.zeros(w, device=self.device)  # s since the episode start
        self.steps = torch.zeros(w, dtype=torch.int32, device=self.device)
        self.obs_buf = torch.zeros(w, self.obs_dim, device=self.device)  # overwritten every step

    def _target(self):
        angle = self.phase + self.angular_speed * self.time
        pos = self.radius * torch.stack([torch.cos(angle), torch.sin(angle)], -1)
        vel = self.radius * self.angular_speed * torch.stack([-torch.sin(angle), torch.cos(angle)], -1)
        return pos, vel

    def _start(self, mask: torch.Tensor):
        """Start new episodes where mask, by arithmetic (no indexing that syncs)."""
        new_phase = 2.0 * math.pi * torch.rand(self.num_worlds, device=self.device)
        m = mask.float()
        self.phase = m * new_phase + (1 - m) * self.phase
        self.time = (1 - m) * self.time
        self.steps = torch.where(mask, torch.zeros_like(self.steps), self.steps)
        target_pos, _ = self._target()
        noise = 0.05 * torch.randn(self.num_worlds, 2, device=self.device)
        self.pos = m[:, None] * (target_pos + noise) + (1 - m[:, None]) * self.pos

    def _obs(self):
        target_pos, target_vel = self._target()
        self.obs_buf.copy_(torch.cat([target_pos - self.pos, target_vel], -1))
        return self.obs_buf

    def reset(self):
        self._start(torch.ones(self.num_worlds, dtype=torch.bool, device=self.device))
        return self._obs()

    def step(self, actions):
        actions = actions.clamp(-1.0, 1.0)
        self.pos = self.pos + self.dt * self.max_speed * actions
        self.time = self.time + self.dt
        self.steps = self.steps + 1
        target_pos, _ = self._target()
        error = (target_pos - self.pos).norm(dim=-1)
        reward = torch.exp(-10.0 * error**2)
        terminated = error > self.fail_distance
        truncated = (self.steps >= self.max_steps) & ~terminated
        done = terminated | truncated
        info = {
            "terminated": terminated,
            "truncated": truncated,
            "diverged": torch.zeros_like(done),
            "reward_terms": {"track": reward.clone()},
            "episode_length": torch.where(done, self.steps, torch.zeros_like(self.steps)),
            "clip_id": torch.zeros(self.num_worlds, dtype=torch.int64, device=self.device),
        }
        self._start(done)
        return self._obs(), reward, done, info

    def state_dict(self):
        return {"pos": self.pos.clone(), "phase": self.phase.clone(), "time": self.time.clone(),
                "steps": self.steps.clone(), "max_steps": self.max_steps}

    def load_state_dict(self, d):
        self.pos, self.phase, self.time = d["pos"].clone(), d["phase"].clone(), d["time"].clone()
        self.steps = d["steps"].clone()
        self.max_steps = int(d["max_steps"])


def tiny_config(out_dir, num_worlds: int = 256, lr: float = 1e-3, log_std: float = -1.0, **run_fields):
    """An ImitateConfig with small networks and batches that train on FakeTrackingEnv in seconds."""
    from train.config import ImitateConfig, NetworkConfig, PPOConfig, RunConfig

    run = dict(num_worlds=num_worlds, device="cpu", precision="fp32", checkpoint_every=0, log_every=1,
               out=str(out_dir))
    run.update(run_fields)
    return ImitateConfig(
        ppo=PPOConfig(horizon=16, minibatch_size=1024, mini_epochs=4, learning_rate=lr, action_log_std=log_std),
        network=NetworkConfig(actor_hidden=(64, 64), critic_hidden=(64, 64)),
        run=RunConfig(**run),
    )
