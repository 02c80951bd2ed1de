"""A tiny VecEnv for trainer tests: a point mass in the plane that must follow a target moving
on a circle. Pure torch, deterministic given torch's RNG, with the protocol's info keys and
state_dict / load_state_dict, so PPO visibly learns it in seconds on CPU.

With ``amp=True`` it also gives AMP observations: two frames (newest first) of (position,
velocity) of the mass (``info["amp_obs"]``, plus ``amp_shift`` on every feature: a scripted
difference a discriminator can learn) and of the target (``info["amp_obs_ref"]``), taken before
resets; ``clip_names`` and ``set_clip_weights`` (recorded in ``clip_weight_calls``) stand in
for a motion library's clips."""

from __future__ import annotations

import math

import torch


class FakeTrackingEnv:
    AMP_FRAMES, AMP_FRAME_DIM = 2, 4

    def __init__(self, num_worlds: int, device="cpu", max_steps: int = 48, dt: float = 0.1,
                 max_speed: float = 1.0, radius: float = 1.0, angular_speed: float = 0.6,
                 fail_distance: float = 0.6, amp: bool = False, amp_shift: float = 0.0, num_clips: int = 4):
        self.num_worlds, self.device = num_worlds, torch.device(device)
        self.amp, self.amp_shift = amp, amp_shift
        self.amp_obs_dim = self.AMP_FRAME_DIM if amp else 0  # per frame, as ImitationEnv
        self.amp_steps = self.AMP_FRAMES
        self.clip_names = [f"clip{c}" for c in range(num_clips)]
        self.clip_weights = torch.ones(num_clips, device=self.device)
        self.clip_weight_calls: list[torch.Tensor] = []
        self.vel = torch.zeros(num_worlds, 2, device=self.device)
        self.amp_hist = torch.zeros(num_worlds, self.AMP_FRAMES, self.AMP_FRAME_DIM, device=self.device)
        self.amp_ref_hist = torch.zeros_like(self.amp_hist)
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
        self.vel = (1 - m[:, None]) * self.vel
        if self.amp:  # a new episode's histories hold its start frame
            frame, ref_frame = self._amp_frames()
            keep = (1 - m)[:, None, None]
            self.amp_hist = keep * self.amp_hist + (1 - keep) * frame[:, None]
            self.amp_ref_hist = keep * self.amp_ref_hist + (1 - keep) * ref_frame[:, None]

    def _amp_frames(self):
        target_pos, target_vel = self._target()
        return (torch.cat([self.pos, self.vel], -1) + self.amp_shift, torch.cat([target_pos, target_vel], -1))

    def sample_amp_demo(self, n: int) -> torch.Tensor:
        """(n, AMP_FRAMES * AMP_FRAME_DIM): the target's own motion at random phases, newest frame
        first, frames dt apart (the fake env's motion library; torch's global RNG)."""
        angle = 2.0 * math.pi * torch.rand(n, 1, device=self.device) \
            - self.angular_speed * self.dt * torch.arange(self.AMP_FRAMES, device=self.device)
        pos = self.radius * torch.stack([torch.cos(angle), torch.sin(angle)], -1)
        vel = self.radius * self.angular_speed * torch.stack([-torch.sin(angle), torch.cos(angle)], -1)
        return torch.cat([pos, vel], -1).reshape(n, -1)

    def set_clip_weights(self, weights):
        w = torch.as_tensor(weights, dtype=torch.float32, device=self.device)
        if w.shape != (len(self.clip_names),):
            raise ValueError(f"clip weights must be ({len(self.clip_names)},), got {tuple(w.shape)}")
        self.clip_weights = w.clone()
        self.clip_weight_calls.append(w.clone())

    def _obs(self):
        target_pos, target_vel = self._target()
        self.obs_buf.copy_(torch.cat([target_pos - self.pos, target_vel], -1))
        return self.obs_buf

    def reset(self):
        self._start(torch.ones(self.num_worlds, dtype=torch.bool, device=self.device))
        return self._obs()

    def step(self, actions):
        actions = actions.clamp(-1.0, 1.0)
        self.vel = self.max_speed * actions
        self.pos = self.pos + self.dt * self.vel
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
        if self.amp:  # shift in this step's frame; the histories of the transition, before resets
            frame, ref_frame = self._amp_frames()
            self.amp_hist = torch.cat([frame[:, None], self.amp_hist[:, :-1]], 1)
            self.amp_ref_hist = torch.cat([ref_frame[:, None], self.amp_ref_hist[:, :-1]], 1)
            info["amp_obs"] = self.amp_hist.reshape(self.num_worlds, -1).clone()
            info["amp_obs_ref"] = self.amp_ref_hist.reshape(self.num_worlds, -1).clone()
        self._start(done)
        return self._obs(), reward, done, info

    def state_dict(self):
        return {"pos": self.pos.clone(), "phase": self.phase.clone(), "time": self.time.clone(),
                "steps": self.steps.clone(), "max_steps": self.max_steps, "vel": self.vel.clone(),
                "amp_hist": self.amp_hist.clone(), "amp_ref_hist": self.amp_ref_hist.clone(),
                "clip_weights": self.clip_weights.clone()}

    def load_state_dict(self, d):
        self.pos, self.phase, self.time = d["pos"].clone(), d["phase"].clone(), d["time"].clone()
        self.steps = d["steps"].clone()
        self.max_steps = int(d["max_steps"])
        self.vel, self.clip_weights = d["vel"].clone(), d["clip_weights"].clone()
        self.amp_hist, self.amp_ref_hist = d["amp_hist"].clone(), d["amp_ref_hist"].clone()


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


class Killed(Exception):
    """A run killed mid-way (the GPU machine taken back), raised by kill_after_save."""


def kill_after_save(monkeypatch, trainer_cls, iteration: int):
    """Make trainer_cls.save raise Killed right after writing the checkpoint of ``iteration``;
    returns a function that restores the real save."""
    real_save = trainer_cls.save

    def save_then_die(self):
        path = real_save(self)
        if self.iteration == iteration:
            raise Killed
        return path

    monkeypatch.setattr(trainer_cls, "save", save_then_die)
    return lambda: monkeypatch.setattr(trainer_cls, "save", real_save)


def kill_after_log(monkeypatch, module, iteration: int, torn_line: str | None = None):
    """Make ``module.append_jsonl`` (a trainer module's metrics writer) raise Killed right after
    writing the record of ``iteration``, first appending ``torn_line`` without its newline (a
    write cut short) when given; returns a function that restores the real writer."""
    real_append = module.append_jsonl

    def append_then_die(path, record):
        plain = real_append(path, record)
        if record.get("iteration") == iteration:
            if torn_line is not None:
                with open(path, "a") as f:
                    f.write(torn_line)
            raise Killed
        return plain

    monkeypatch.setattr(module, "append_jsonl", append_then_die)
    return lambda: monkeypatch.setattr(module, "append_jsonl", real_append)
