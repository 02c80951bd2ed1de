"""The contract between an environment and every trainer in ``train/`` (modelled on rsl_rl's
VecEnv). All tensors are torch, on the env's device, shaped (num_worlds, ...).

    obs = env.reset()                                  # (W, obs_dim) float32
    obs, reward, done, info = env.step(actions)        # actions (W, act_dim), clipped to [-1, 1]

- ``reward`` (W,) float32; ``done`` (W,) bool = terminated | truncated.
- ``info["terminated"]`` (W,) bool: the episode failed (no bootstrap);
  ``info["truncated"]`` (W,) bool: time-out / clip end (bootstrap V(s) there);
  ``info["diverged"]`` (W,) bool: the simulator flagged the world (it was reset, never NaN);
  ``info["contact_overflow"]`` (W,) bool, optional: the world dropped contact candidates for
  lack of slots in the last physics step (its contacts were incomplete; the trainers log the
  fraction of world-steps, as for ``diverged``);
  ``info["reward_terms"]`` dict name -> (W,) float32 of this step's terms (before weighting);
  ``info["clip_id"]`` (W,) int64: the clip each world tracked in this step;
  ``info["episode_length"]`` (W,) int32: control steps of the episode that just ended where
  ``done`` (0 elsewhere), every step counted (the held steps of a fail-state grace too);
  ``info["body_pos"]`` / ``info["ref_body_pos"]`` (W, nbody, 3): simulated and reference body
  positions (world frame) of this step, before any reset, for evaluation;
  ``info["amp_obs"]`` (W, amp_steps * amp_obs_dim) and ``info["amp_obs_ref"]``: AMP histories of
  this step's transition, newest first, before any reset (a diverged world: its new episode's);
  ``env.amp_obs`` is the history after resets (what the next step extends); ``env.amp_obs_dim``
  is the features of one frame, ``env.amp_steps`` the frames.
- Worlds that end are reset inside ``step`` by a mask in a kernel (no host synchronisation);
  the returned ``obs`` already belong to the new episode.
- Returned tensors are views of buffers allocated once and overwritten by the next step: a
  rollout storage copies them.
- ``env.obs_layout``: dict name -> slice of the obs vector (e.g. "self", "goal").
"""

from __future__ import annotations

from typing import Any, Protocol

import torch


class VecEnv(Protocol):
    num_worlds: int
    obs_dim: int
    act_dim: int
    device: torch.device
    obs_layout: dict[str, slice]

    def reset(self) -> torch.Tensor: ...

    def step(self, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict[str, Any]]: ...
