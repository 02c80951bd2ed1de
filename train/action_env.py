"""An env whose actions another action space maps to the wrapped env's: the base of the
composer's env (train/composer.py: primitive weights) and of the downstream tasks' env
(train/pulse_tasks.py: PULSE latents)."""

from __future__ import annotations

import torch


class MappedActionEnv:
    """``step(a)`` runs the wrapped env on ``self.env_actions(obs, a)`` for the obs ``a`` was
    chosen on (a subclass defines env_actions, and sets act_dim to its own action size).
    Everything else (obs, rewards, resets, motions, clip weights, AMP observations) is the
    wrapped env's."""

    def __init__(self, env, act_dim: int):
        self.env = env
        self.num_worlds, self.obs_dim, self.act_dim = env.num_worlds, env.obs_dim, act_dim
        self._obs = None

    def __getattr__(self, name):  # only reached for names this wrapper does not define
        if name == "env" or name.startswith("_"):
            raise AttributeError(name)
        return getattr(self.env, name)

    def env_actions(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def reset(self):
        self._obs = self.env.reset()
        return self._obs

    def start_clips(self, clip_ids):
        self._obs = self.env.start_clips(clip_ids)
        return self._obs

    def step(self, actions: torch.Tensor):
        if self._obs is None:
            raise RuntimeError(f"{type(self).__name__}: call reset() (or start_clips) before step()")
        obs, reward, done, info = self.env.step(self.env_actions(self._obs, actions))
        self._obs = obs
        return obs, reward, done, info

    def state_dict(self) -> dict:
        # with the observation the next action is chosen on (the wrapped env may not keep one)
        return {"env": self.env.state_dict(), "obs": None if self._obs is None else self._obs.clone()}

    def load_state_dict(self, state: dict) -> None:
        self.env.load_state_dict(state["env"])
        self._obs = None if state["obs"] is None else state["obs"].clone()
