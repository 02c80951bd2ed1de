"""Imitation metrics of the PHC / PULSE evaluation protocol (ZhengyiLuo/PHC phc/learning/im_amp.py, SMPLSim smpl_eval.py), streamed on device.

Indexing. An N-frame clip is tracked for ``S = N - 1`` control steps. Frame 0 is the start
state (the simulator is put on the reference there, so its error is zero by construction);
after control step ``k`` (k = 1 .. S) the simulated bodies ``p_k`` are compared with reference
frame ``k``. Per clip:

- success: the clip fails at the first step k in 2 .. S where the mean over the 20 eval bodies
  (all but L/R_Toe and L/R_Hand) of ``||p_k - p_ref_k||`` exceeds ``fail_distance`` (0.5 m):
  as the env's evaluation rule and the public code's reset (``progress_buf > 1``), the first
  step is never judged by distance; ``fail_step`` = that k, -1 if it never happens; a step
  (the first included) where the simulator flags the world as diverged fails it too. Errors
  keep accumulating after a failure (the "all clips" line of the protocol includes failed clips
  in full).
- E_g-mpjpe, E_mpjpe, PA-MPJPE: one sample per step k = 1 .. S (S samples), each the mean over
  all 24 bodies of the world-frame error, the error after subtracting the pelvis (body 0) from
  both, and the error after a similarity Procrustes fit of the simulated bodies to the reference.
  PA-MPJPE is off by default (``pa_mpjpe=True`` turns it on): it needs a batched 3x3 SVD per step,
  and torch's SVD synchronises a CUDA device with the host.
- E_vel: velocities ``v_j = p_{j+1} - p_j`` for j = 1 .. S-1 (S - 1 samples); sample = mean
  over bodies of ``||v_j - v_ref_j||``.
- E_acc: accelerations ``a_j = p_{j-1} - 2 p_j + p_{j+1}`` for j = 2 .. S-1 (S - 2 samples);
  sample = mean over bodies of ``||a_j - a_ref_j||``.
- Both over the scored steps only, as the public code differentiates the positions it collects
  after each step (PHC im_amp.py ``_post_step_eval`` -> SMPLSim ``compute_metrics_lite``): frame 0,
  the start state, enters neither.

Per-clip sums (metres) and sample counts are kept, so summaries are frame-weighted over clips:
``summarize`` gives mm (E_vel mm/frame, E_acc mm/frame^2) over successful clips (the reported
line) and over all clips. Everything is torch on the caller's device; ``update`` does no host
synchronisation (the step index is a Python int; the eval-body mean is a weighted sum, not a
boolean select) unless PA-MPJPE is on.

    m = ImitationMetrics(W, clip_len - 1, device)
    m.begin(body_pos_sim0, body_pos_ref0)           # frame 0, (W, 24, 3)
    for k in range(int(max_steps)):
        ...; m.update(body_pos_sim, body_pos_ref)   # after each control step
    summary = summarize(m.per_clip())
"""

from __future__ import annotations

import math
from typing import Iterable

import torch

from warp_sim.envs.config import EVAL_EXCLUDE  # noqa: E402  (bodies outside the success rule)
from warp_sim.humanoid import BODY_NAMES  # noqa: E402  (simulation order)

FAIL_DISTANCE = 0.5  # m, mean over the eval bodies (UHC / PHC evaluation rule)

# keys of per_clip(): error name -> (sum key, count key)
ERRORS = {
    "e_g_mpjpe": ("g_mpjpe_sum", "pos_count"),
    "e_mpjpe": ("mpjpe_sum", "pos_count"),
    "e_pa_mpjpe": ("pa_mpjpe_sum", "pos_count"),
    "e_vel": ("vel_sum", "vel_count"),
    "e_acc": ("acc_sum", "acc_count"),
}


def default_eval_body_mask(device=None) -> torch.Tensor:
    """(24,) bool, True for the 20 bodies of the success rule."""
    return torch.tensor([n not in EVAL_EXCLUDE for n in BODY_NAMES], dtype=torch.bool, device=device)


def procrustes_error(pred: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """(W, B) per-body error after the similarity transform (scale, rotation, translation) that best
    maps ``pred`` (W, B, 3) onto ``ref`` in the least-squares sense (Umeyama; no reflection)."""
    mu_p = pred.mean(dim=1, keepdim=True)
    mu_r = ref.mean(dim=1, keepdim=True)
    x = pred - mu_p
    y = ref - mu_r
    h = x.transpose(1, 2) @ y  # (W, 3, 3) cross-covariance
    u, s, vh = torch.linalg.svd(h)
    # flip the last axis where the best orthogonal map would be a reflection
    d = torch.sign(torch.linalg.det(vh.transpose(1, 2) @ u.transpose(1, 2)))
    d = torch.where(d == 0, torch.ones_like(d), d)
    diag = torch.ones_like(s)
    diag[:, 2] = d
    rot = vh.transpose(1, 2) @ torch.diag_embed(diag) @ u.transpose(1, 2)  # x_i -> rot @ x_i
    var_x = (x * x).sum(dim=(1, 2)).clamp(min=1e-12)
    scale = (s * diag).sum(dim=1) / var_x
    aligned = scale[:, None, None] * (x @ rot.transpose(1, 2)) + mu_r
    return torch.linalg.norm(aligned - ref, dim=-1)


class ImitationMetrics:
    """Streaming per-world accumulator; see the module docstring for which frames enter what.

    ``num_steps_per_world`` (W,) long: control steps to score per world, ``N - 1`` for an N-frame
    clip. Updates beyond a world's own count are ignored for that world.
    """

    def __init__(self, num_worlds: int, num_steps_per_world, device=None, eval_body_mask=None,
                 fail_distance: float = FAIL_DISTANCE, pa_mpjpe: bool = False):
        self.num_worlds = int(num_worlds)
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        steps = torch.as_tensor(num_steps_per_world, dtype=torch.long, device=self.device).reshape(-1)
        if steps.shape[0] != self.num_worlds:
            raise ValueError(f"ImitationMetrics: num_steps_per_world has {steps.shape[0]} entries, "
                             f"expected num_worlds = {self.num_worlds}")
        self.num_steps = steps.clamp(min=0)
        mask = default_eval_body_mask() if eval_body_mask is None else torch.as_tensor(eval_body_mask)
        self.eval_body_mask = mask.to(device=self.device, dtype=torch.bool)
        # weights instead of boolean indexing: a masked select would sync with the host on CUDA
        mask_cpu = mask.detach().cpu().bool()
        if not bool(mask_cpu.any()):
            raise ValueError("ImitationMetrics: eval_body_mask selects no body")
        self._eval_weight = (mask_cpu.float() / float(mask_cpu.sum())).to(self.device)
        self.fail_distance = float(fail_distance)
        self.pa_mpjpe = bool(pa_mpjpe)
        self._reset()

    def _reset(self) -> None:
        self.step = 0  # control steps seen so far (host int: no sync)
        W, dev = self.num_worlds, self.device
        f64 = dict(dtype=torch.float64, device=dev)
        self.failed = torch.zeros(W, dtype=torch.bool, device=dev)
        self.fail_step = torch.full((W,), -1, dtype=torch.long, device=dev)
        self.sums = {k: torch.zeros(W, **f64) for k in
                     ("g_mpjpe_sum", "mpjpe_sum", "pa_mpjpe_sum", "vel_sum", "acc_sum")}
        self.counts = {k: torch.zeros(W, dtype=torch.long, device=dev) for k in
                       ("pos_count", "vel_count", "acc_count")}
        # the last two frames of both trajectories (own copies: env buffers are overwritten)
        self._prev_sim = self._prev_ref = None  # p_{k-1}
        self._prev2_sim = self._prev2_ref = None  # p_{k-2}

    def _check(self, name, t):
        if t.dim() != 3 or t.shape[0] != self.num_worlds or t.shape[2] != 3:
            raise ValueError(f"ImitationMetrics.{name}: expected ({self.num_worlds}, nbody, 3), got {tuple(t.shape)}")
        if t.shape[1] != self.eval_body_mask.shape[0]:
            raise ValueError(f"ImitationMetrics.{name}: {t.shape[1]} bodies but the eval-body mask has "
                             f"{self.eval_body_mask.shape[0]}")

    def begin(self, body_pos_sim0: torch.Tensor, body_pos_ref0: torch.Tensor) -> None:
        """Frame 0 (the reference-initialised start state); resets the accumulator."""
        self._check("begin", body_pos_sim0)
        self._check("begin", body_pos_ref0)
        self._reset()
        self._prev_sim = body_pos_sim0.detach().to(self.device, torch.float32).clone()
        self._prev_ref = body_pos_ref0.detach().to(self.device, torch.float32).clone()

    def update(self, body_pos_sim: torch.Tensor, body_pos_ref: torch.Tensor,
               diverged: torch.Tensor | None = None) -> None:
        """Positions after control step ``self.step + 1``, compared with that reference frame.
        ``diverged`` (W,) bool: worlds the simulator flagged in this step (the env's
        ``info["diverged"]``) fail there, whatever their distance: a diverged world is reset to
        the default pose and parked, which can sit within 0.5 m of an in-place clip."""
        if self._prev_sim is None:
            raise RuntimeError("ImitationMetrics.update: call begin() with frame 0 first")
        self._check("update", body_pos_sim)
        self._check("update", body_pos_ref)
        p = body_pos_sim.detach().to(self.device, torch.float32)
        q = body_pos_ref.detach().to(self.device, torch.float32)
        self.step += 1
        k = self.step
        active = k <= self.num_steps  # (W,) this step lies inside the world's clip
        act_f = active.to(torch.float64)

        dist = torch.linalg.norm(p - q, dim=-1)  # (W, B)
        # success rule on the eval bodies only; the first exceeding step is kept
        mean_eval = dist @ self._eval_weight
        exceeded = mean_eval > self.fail_distance
        if k < 2:  # the env's and the public code's rule: not judged after the first step
            exceeded = torch.zeros_like(exceeded)
        if diverged is not None:
            exceeded = exceeded | diverged.to(self.device, torch.bool)
        newly = active & ~self.failed & exceeded
        self.fail_step = torch.where(newly, torch.full_like(self.fail_step, k), self.fail_step)
        self.failed = self.failed | newly

        self.sums["g_mpjpe_sum"] += act_f * dist.mean(dim=1).double()
        local = torch.linalg.norm((p - p[:, :1]) - (q - q[:, :1]), dim=-1)
        self.sums["mpjpe_sum"] += act_f * local.mean(dim=1).double()
        if self.pa_mpjpe:
            self.sums["pa_mpjpe_sum"] += act_f * procrustes_error(p, q).mean(dim=1).double()
        self.counts["pos_count"] += active.long()

        # v_{k-1} = p_k - p_{k-1}, from step 2 on (p_{k-1} a scored step, not frame 0)
        if k >= 2:
            vel_err = torch.linalg.norm((p - self._prev_sim) - (q - self._prev_ref), dim=-1)
            self.sums["vel_sum"] += act_f * vel_err.mean(dim=1).double()
            self.counts["vel_count"] += active.long()

        # a_{k-1} = p_{k-2} - 2 p_{k-1} + p_k, from step 3 on
        if k >= 3:
            acc_sim = self._prev2_sim - 2.0 * self._prev_sim + p
            acc_ref = self._prev2_ref - 2.0 * self._prev_ref + q
            acc_err = torch.linalg.norm(acc_sim - acc_ref, dim=-1)
            self.sums["acc_sum"] += act_f * acc_err.mean(dim=1).double()
            self.counts["acc_count"] += active.long()

        self._prev2_sim, self._prev2_ref = self._prev_sim, self._prev_ref
        self._prev_sim, self._prev_ref = p.clone(), q.clone()

    def per_clip(self) -> dict[str, torch.Tensor]:
        """Per-world columns: ``failed`` bool, ``fail_step`` long (-1: none), ``num_steps``, the error
        sums (m, float64) and sample counts (long), all (W,) on the device."""
        out = {"failed": self.failed.clone(), "fail_step": self.fail_step.clone(),
               "num_steps": self.num_steps.clone()}
        out.update({k: v.clone() for k, v in self.sums.items()})
        out.update({k: v.clone() for k, v in self.counts.items()})
        if not self.pa_mpjpe:
            out.pop("pa_mpjpe_sum")
        return out


def concat_per_clip(parts: Iterable[dict], take: Iterable[int] | None = None) -> dict[str, torch.Tensor]:
    """Join per_clip() dicts of several batches (on the CPU); ``take[i]`` keeps the first rows of
    batch i (drops padding worlds)."""
    parts = list(parts)
    take = [None] * len(parts) if take is None else list(take)
    keys = parts[0].keys()
    return {k: torch.cat([p[k].detach().cpu()[:n] for p, n in zip(parts, take)]) for k in keys}


def _mm(total: float, count: int):
    return None if count == 0 else 1000.0 * total / count


def per_clip_errors(per_clip: dict) -> dict[str, list]:
    """Per-clip means in mm (None where a clip has no sample), as Python lists."""
    cols = {k: v.detach().cpu() for k, v in per_clip.items()}
    out = {}
    for name, (s, c) in ERRORS.items():
        if s in cols:
            out[name] = [_mm(float(a), int(b)) for a, b in zip(cols[s].tolist(), cols[c].tolist())]
    return out


def summarize(per_clip) -> dict:
    """Summary of per-clip columns (a per_clip() dict or a list of them, one per batch).

    ``succ``: fraction of clips that did not fail; ``e_*``: frame-weighted means (mm) over the
    successful clips (the reported line; None if there is none); ``all_e_*``: the same over all
    clips; ``num_clips``, ``num_failed``, ``num_frames`` / ``all_num_frames`` (position samples).
    """
    if isinstance(per_clip, (list, tuple)):
        per_clip = concat_per_clip(per_clip)
    cols = {k: v.detach().cpu() for k, v in per_clip.items()}
    failed = cols["failed"].bool()
    n = int(failed.numel())
    ok = ~failed
    out = {"succ": (float(ok.sum()) / n) if n else math.nan, "num_clips": n, "num_failed": int(failed.sum())}
    for name, (s, c) in ERRORS.items():
        if s not in cols:
            continue
        out[name] = _mm(float(cols[s][ok].sum()), int(cols[c][ok].sum()))
        out["all_" + name] = _mm(float(cols[s].sum()), int(cols[c].sum()))
    out["num_frames"] = int(cols["pos_count"][ok].sum())
    out["all_num_frames"] = int(cols["pos_count"].sum())
    return out
