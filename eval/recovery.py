"""Fail-state recovery metric (the PHC recovery evaluation: get up, or come back, within a time limit).

N episodes start in a fail state: a random fallen pose from the env's fall pool, or standing
in the reference state but moved ``far_distance`` (min, max) metres away from the reference
(``ImitationConfig.fall_init_prob`` / ``far_init_prob`` = 1). Each starts on a random clip at a
random time; the reference is held at that time for the whole episode (the env's recovery grace,
termination off), so the target is fixed. The deterministic policy then runs for
``time_limit`` seconds.

An episode *recovers* at the first control step k (k = 1 .. S, S = round(time_limit / dt))
where the mean over the 20 eval bodies (all but toes and hands, the success rule's bodies) of
``||p_k - p_ref_k||`` is at most ``distance`` (0.5 m, the evaluation's failure distance). An
episode that starts within the distance counts as recovered at step 0 (``already_within``
says how many). Results: ``success`` = recovered / N, ``mean_time_s`` = mean of k * dt over
the recovered episodes (None if none recovered), ``recover_step`` per episode (-1 = not
recovered).

    tracker = RecoveryTracker(N, S, distance, dt, device)
    tracker.begin(body_pos0, ref_body_pos0)
    for k in range(S): ...; tracker.update(info["body_pos"], info["ref_body_pos"])
    tracker.result()
"""

from __future__ import annotations

import dataclasses

import torch

from eval.metrics import default_eval_body_mask

MODES = ("fallen", "far")


class RecoveryTracker:
    """Streaming first-recovery step per episode, on the caller's device (no host sync per step)."""

    def __init__(self, num_episodes: int, max_steps: int, distance: float, control_dt: float, device=None,
                 eval_body_mask=None):
        if num_episodes < 1 or max_steps < 1:
            raise ValueError(f"RecoveryTracker: num_episodes and max_steps must be >= 1, got {num_episodes}, {max_steps}")
        self.num_episodes, self.max_steps = int(num_episodes), int(max_steps)
        self.distance, self.control_dt = float(distance), float(control_dt)
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        mask = default_eval_body_mask() if eval_body_mask is None else torch.as_tensor(eval_body_mask).bool()
        if not bool(mask.any()):
            raise ValueError("RecoveryTracker: eval_body_mask selects no body")
        # a weighted sum, not a boolean select (which would sync a CUDA device)
        self._weight = (mask.float() / float(mask.sum())).to(self.device)
        self.recover_step = torch.full((self.num_episodes,), -1, dtype=torch.long, device=self.device)
        # episodes the simulator flagged as diverged before they recovered: reset to the default
        # pose and parked, they never count as recovered
        self.diverged = torch.zeros(self.num_episodes, dtype=torch.bool, device=self.device)
        self.step = 0

    def mean_distance(self, body_pos: torch.Tensor, ref_body_pos: torch.Tensor) -> torch.Tensor:
        """(N,) mean over the eval bodies of ||p - p_ref|| (m)."""
        if body_pos.shape != ref_body_pos.shape or body_pos.shape[0] != self.num_episodes:
            raise ValueError(f"RecoveryTracker: positions must both be ({self.num_episodes}, nbody, 3), got "
                             f"{tuple(body_pos.shape)} and {tuple(ref_body_pos.shape)}")
        dist = torch.linalg.norm(body_pos.float() - ref_body_pos.float(), dim=-1)  # (N, nbody)
        return dist @ self._weight

    def _mark(self, body_pos, ref_body_pos, k: int, diverged=None) -> None:
        if diverged is not None:
            self.diverged = self.diverged | (diverged.to(self.device, torch.bool) & (self.recover_step < 0))
        within = (self.mean_distance(body_pos, ref_body_pos) <= self.distance) & ~self.diverged
        newly = within & (self.recover_step < 0)
        self.recover_step = torch.where(newly, torch.full_like(self.recover_step, k), self.recover_step)

    def begin(self, body_pos: torch.Tensor, ref_body_pos: torch.Tensor) -> None:
        """The start state (step 0)."""
        self._mark(body_pos, ref_body_pos, 0)

    def update(self, body_pos: torch.Tensor, ref_body_pos: torch.Tensor, diverged: torch.Tensor | None = None) -> None:
        """After each control step; steps beyond max_steps are ignored. ``diverged``: the env's
        ``info["diverged"]`` of this step."""
        self.step += 1
        if self.step <= self.max_steps:
            self._mark(body_pos, ref_body_pos, self.step, diverged)

    def result(self) -> dict:
        steps = self.recover_step.cpu()
        recovered = steps >= 0
        n_rec = int(recovered.sum())
        mean_time = float(steps[recovered].double().mean() * self.control_dt) if n_rec else None
        return {"episodes": self.num_episodes, "recovered": n_rec, "success": n_rec / self.num_episodes,
                "mean_time_s": mean_time, "already_within": int((steps == 0).sum()),
                "time_limit_s": self.max_steps * self.control_dt, "distance": self.distance,
                "recover_step": steps.tolist()}


def recovery_config(env_config, mode: str, max_steps: int, far_distance: tuple[float, float]):
    """The env config of a recovery evaluation from the policy's training env config: the
    evaluation protocol (no heading turn, no auto reset), the policy's own goal masking
    (zero_out_far), every start a fail state of ``mode``, the reference held ``max_steps``."""
    from warp_sim.envs.config import eval_config

    if mode not in MODES:
        raise ValueError(f"recovery mode must be one of {MODES}, got {mode!r}")
    lo, hi = far_distance
    cfg = dataclasses.replace(eval_config(env_config), zero_out_far=env_config.zero_out_far,
                              recovery_steps=int(max_steps), fall_init_prob=0.0, far_init_prob=0.0,
                              far_init_min_distance=float(lo), far_init_max_distance=float(hi),
                              far_init_hold_reference=True)
    if mode == "fallen":
        return dataclasses.replace(cfg, fall_init_prob=1.0)
    return dataclasses.replace(cfg, far_init_prob=1.0)


def evaluate_recovery(policy, make_env, num_episodes: int, time_limit: float, distance: float,
                      control_dt: float, device) -> dict:
    """One batch of num_episodes worlds: ``make_env(n)`` builds an env whose ``reset()`` starts
    every world in the fail state (recovery_config); ``policy(obs)`` gives actions."""
    max_steps = max(1, int(round(time_limit / control_dt)))
    env = make_env(num_episodes)
    tracker = RecoveryTracker(num_episodes, max_steps, distance, control_dt, device)
    with torch.inference_mode():
        obs = env.reset()
        tracker.begin(env.current_body_pos, env.current_ref_body_pos)
        for _ in range(max_steps):
            obs, _reward, _done, info = env.step(policy(obs))
            tracker.update(info["body_pos"], info["ref_body_pos"], info.get("diverged"))
    return tracker.result()


def format_recovery(results: dict) -> str:
    lines = [f"{'start':8}{'success %':>11}{'mean time s':>13}{'episodes':>10}{'limit s':>9}{'within m':>10}"]
    for mode, r in results.items():
        t = "-" if r["mean_time_s"] is None else f"{r['mean_time_s']:.2f}"
        lines.append(f"{mode:8}{100 * r['success']:11.2f}{t:>13}{r['episodes']:>10}{r['time_limit_s']:9.2f}"
                     f"{r['distance']:10.2f}")
    return "\n".join(lines)


if __name__ == "__main__":  # the command line is eval.imitation's; say so rather than exit quietly
    import sys

    sys.exit("eval.recovery is a library: run `python -m eval.imitation --ckpt CKPT --motions MOTIONS "
             "--recovery fallen|far|both` for the recovery metric")
