"""Downstream tasks through a frozen PULSE model: the task policy acts in the latent space.

    model = load_pulse("checkpoints/pulse/pulse.safetensors", device)   # frozen
    env = LatentActionEnv(task_env, model)      # actions: (W, 32) latent residuals
    Runner(env, cfg).learn()                     # any trainer of the env protocol

As the public PULSE code's downstream tasks (facts.md 7.4): the prior and the decoder are frozen
and the encoder is not used. The task policy's action a is a residual to the prior's mean,
z = mu_p(s) + a, and the env applies D(s, z). Here s is the self observation of the obs the
action was chosen on. a is not clipped (the code clips no latent action), but the decoder's
action is, by the wrapped env as any action. The task policy sees the wrapped env's whole obs
(self and task parts); the prior and the decoder see only its self part (``obs_layout["self"]``).
Those settings of the code that belong to the trainer are not set here: a fixed action std of
e^-1 (``--ppo.action-log-std -1``), task reward only (no AMP), [2048, 1024, 512] networks.
"""

from __future__ import annotations

import torch

from train.action_env import MappedActionEnv
from train.pulse import PulseModel


class LatentActionEnv(MappedActionEnv):
    """An env whose actions are latent residuals (W, latent_dim): ``step(a)`` runs the wrapped env
    on ``model.decode(s, mu_p(s) + a)``. Everything else (obs, rewards, resets, clip weights,
    state_dict) is the wrapped env's."""

    def __init__(self, env, model: PulseModel, self_key: str = "self"):
        layout = getattr(env, "obs_layout", None) or {}
        if self_key not in layout:
            raise ValueError(f"LatentActionEnv: the env's obs_layout has no {self_key!r} part "
                             f"(it has {sorted(layout)}); the prior and the decoder read the self obs")
        self_slice = layout[self_key]
        if self_slice.stop - self_slice.start != model.self_dim:
            raise ValueError(f"LatentActionEnv: the model's self obs has {model.self_dim} features, the env's "
                             f"obs_layout[{self_key!r}] {self_slice.stop - self_slice.start}")
        if model.act_dim != env.act_dim:
            raise ValueError(f"LatentActionEnv: the model's decoder gives {model.act_dim} actions, the env takes "
                             f"{env.act_dim}")
        env_cfg = getattr(env, "config", None)
        if env_cfg is not None:
            from train.policy import action_mapping_differs

            recorded = action_mapping_differs(model.env_config, env_cfg)
            if recorded is not None:  # the decoder's actions would become other PD targets
                raise ValueError(f"LatentActionEnv: the model's decoder acts in action mode "
                                 f"{recorded['action_mode']!r} (clip_actions {recorded['clip_actions']}, "
                                 f"residual_clamp {recorded['residual_clamp']}), the env in "
                                 f"{env_cfg.action_mode!r}: build the task env with the model's action mapping")
        if model.nets.prior is None:
            raise ValueError(f"LatentActionEnv: latent {model.nets.latent_form!r} has no learned prior; the task "
                             "action is a residual to the prior's mean (a 'vae' PULSE model)")
        super().__init__(env, model.latent_dim)
        self.model, self.self_slice = model, self_slice

    def env_actions(self, obs: torch.Tensor, latent_actions: torch.Tensor) -> torch.Tensor:
        """D(s, mu_p(s) + a) for obs (W, obs_dim) and latent residuals a (W, latent_dim)."""
        if latent_actions.shape != (obs.shape[0], self.act_dim):
            raise ValueError(f"LatentActionEnv: latent actions of shape {tuple(latent_actions.shape)}, expected "
                             f"({obs.shape[0]}, {self.act_dim})")
        return self.model.decode_prior_residual(obs[:, self.self_slice], latent_actions)
