"""Periodic evaluation during training: every clip once, from its first frame, with the
deterministic policy, in an env built with the evaluation config (no heading turn, the 0.5 m
mean rule, no auto reset). It reads only the env protocol (``start_clips``, ``step``,
``info["terminated"]``), so it serves the PPO imitator, the PHC+ stages (hard-negative mining
takes its per-clip failures) and the PULSE student alike."""

from __future__ import annotations

import torch


class ClipEvaluator:
    """``env``: an env in the evaluation config with one world per clip (num_worlds = clips).
    ``clip_steps``: (clips,) control steps that cover each clip (N - 1 for N frames at 30 Hz)."""

    def __init__(self, env, clip_steps):
        self.env = env
        self.clip_steps = torch.as_tensor(clip_steps, dtype=torch.long, device=env.device)
        if self.clip_steps.shape != (env.num_worlds,):
            raise ValueError(f"ClipEvaluator: {self.clip_steps.shape[0]} clip lengths for {env.num_worlds} worlds")
        self.max_steps = int(self.clip_steps.max())

    @torch.no_grad()
    def __call__(self, policy) -> dict:
        """Returns ``succ`` (fraction of clips never failing before their end), ``failed``
        ((clips,) bool on the device) and ``mean_episode_fraction`` (share of each clip tracked
        before the first failure, averaged)."""
        env = self.env
        ids = torch.arange(env.num_worlds, device=env.device)
        obs = env.start_clips(ids)
        failed = torch.zeros(env.num_worlds, dtype=torch.bool, device=env.device)
        first_fail = self.clip_steps.clone()
        for k in range(1, self.max_steps + 1):
            obs, _, _, info = env.step(policy(obs))
            newly = info["terminated"] & ~failed & (k <= self.clip_steps)
            first_fail = torch.where(newly, torch.full_like(first_fail, k), first_fail)
            failed |= newly
        frac = (first_fail.float() / self.clip_steps.clamp(min=1).float()).mean()
        succ = 1.0 - failed.float().mean()
        return {"succ": float(succ), "failed": failed, "mean_episode_fraction": float(frac)}
