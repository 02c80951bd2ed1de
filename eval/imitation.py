"""Imitation evaluation of a trained policy (the PHC / PULSE protocol of ZhengyiLuo/PHC phc/learning/im_amp.py and SMPLSim smpl_eval.py).

    python -m eval.imitation --ckpt CKPT --motions motions.npz [--split train|test|valid|all]
                             [--device cpu|cuda:0] [--out metrics.json] [--worlds N]
    python -m eval.imitation --ckpt CKPT --motions motions.npz --recovery fallen|far|both
                             [--episodes 256] [--recovery-time 5] [--recovery-distance 0.5]
                             [--far-distance 1 5] [--seed 0] [--out recovery.json]

CKPT is a training checkpoint, an exported policy or an exported PHC+ policy
(train.policy.load_teacher reads all three), or a PULSE export or distillation checkpoint
(train.pulse.load_pulse; it imitates with z = mu_e).

Every clip of the split runs once from frame 0 (reference state), with the deterministic
policy, in the evaluation config (no heading randomisation, no fail-state starts, no auto reset).
Clips are sorted by length (descending) and run in batches of up to N worlds, one clip per
world; the last batch is padded with copies of its shortest clip, whose results are dropped.
Metrics are those of ``eval.metrics`` (frame 0 is the start state, steps 1 .. N-1 are scored).
The JSON holds ``summary`` (successful clips; ``all_*`` over all clips), ``per_clip`` rows,
``failed_clips``, and the run's inputs and wall time; a table is printed.

With ``--recovery`` the fail-state recovery metric of ``eval.recovery`` runs instead: N episodes
from random fallen states and/or far from the reference (a random clip and time of the split,
the reference held), success = back within the distance of the reference within the time
limit, and the mean time to recover; the JSON holds ``recovery`` {mode: result}.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from typing import get_args

import numpy as np
import torch

from eval.metrics import ImitationMetrics, concat_per_clip, per_clip_errors, summarize
from train.config import StepLayout


# --- the three things this CLI takes from other packages (tests replace them) -----------------

def load_any_policy(path: str, device: str):
    """Any policy file a trainer writes, frozen: a PPO actor (export or checkpoint), a PHC+
    export, a PULSE model (export, distillation or pulse_scratch checkpoint); obs -> actions."""
    from train.policy import load_teacher
    from train.pulse import is_pulse_file, load_pulse

    if is_pulse_file(path):  # PULSE imitates with z = mu_e (facts.md section 8)
        return load_pulse(path, device)
    return load_teacher(path, device)


def _load_library(path: str, device: str, split: str | None):
    from warp_sim.data.library import MotionData, MotionLibrary, split_code

    if split is not None:
        if not (MotionData.load(path).clip_split == split_code(split)).any():
            raise SystemExit(f"{path}: no clips in the {split!r} split (use --split all or another split)")
    return MotionLibrary.load(path, device, split=split)


def _make_env(library, num_worlds: int, device: str, config, step_layout: str = "fused"):
    from warp_sim.envs import ImitationEnv

    return ImitationEnv(library, num_worlds=num_worlds, device=device, config=config, step_layout=step_layout)


def _make_recovery_env(library, num_worlds: int, device: str, config, seed: int, step_layout: str = "fused"):
    from warp_sim.envs import ImitationEnv

    return ImitationEnv(library, num_worlds=num_worlds, device=device, config=config, seed=seed,
                        step_layout=step_layout)


def _policy_env_config(env_config: dict):
    from warp_sim.envs.config import ImitationConfig

    return ImitationConfig.from_dict(dict(env_config or {}))


def _eval_config(env_config: dict):
    from warp_sim.envs.config import ImitationConfig, eval_config

    return eval_config(ImitationConfig.from_dict(dict(env_config or {})))


# --- evaluation --------------------------------------------------------------------------------

def clip_steps(clip_len: np.ndarray, clip_fps: np.ndarray | None, control_dt: float) -> np.ndarray:
    """Control steps that cover each clip: N - 1 at 30 fps and 30 Hz; (N - 1) / fps / dt otherwise
    (warp_sim.data.library.clip_control_steps, which the trainers' clip evaluators use too)."""
    from warp_sim.data.library import clip_control_steps

    return clip_control_steps(clip_len, clip_fps, control_dt)


def evaluate(policy, library, make_env, num_worlds: int, device, fail_distance: float = 0.5,
             control_dt: float = 1.0 / 30.0, pa_mpjpe: bool = False, log=None) -> dict:
    """Run every clip of ``library`` once; returns {"summary", "per_clip", "failed_clips"}.

    ``make_env(n)`` builds an env of n worlds with ``start_clips``, ``step``,
    ``current_body_pos`` and ``current_ref_body_pos``; ``policy(obs)`` gives actions.
    """
    clip_len = np.asarray(library.data.clip_len, dtype=np.int64)
    clip_fps = getattr(library.data, "clip_fps", None)
    steps_all = clip_steps(clip_len, clip_fps, control_dt)
    names = list(library.clip_names)
    num_clips = len(clip_len)
    if num_clips == 0:
        raise ValueError("evaluate: the motion set has no clips")
    order = np.argsort(-clip_len, kind="stable")  # longest first, as PHC does
    n = int(min(num_worlds, num_clips))
    if n < 1:
        raise ValueError(f"evaluate: --worlds must be >= 1, got {num_worlds}")
    t_build = time.perf_counter()
    env = make_env(n)
    env_build_s = time.perf_counter() - t_build  # apart from the rollouts: a trainer builds it once

    parts, takes, evaluated = [], [], []
    for b in range(0, num_clips, n):
        ids = order[b:b + n]
        real = len(ids)
        # pad with the batch's shortest clip so padding never lengthens the batch
        ids = np.concatenate([ids, np.full(n - real, ids[-1], dtype=ids.dtype)])
        steps = steps_all[ids]
        ids_t = torch.as_tensor(ids, dtype=torch.long, device=device)
        with torch.inference_mode():
            obs = env.start_clips(ids_t)
            m = ImitationMetrics(n, torch.as_tensor(steps), device, fail_distance=fail_distance,
                                  pa_mpjpe=pa_mpjpe)
            m.begin(env.current_body_pos, env.current_ref_body_pos)
            for _ in range(int(steps.max())):
                obs, _reward, _done, info = env.step(policy(obs))
                m.update(info["body_pos"], info["ref_body_pos"], info.get("diverged"))
            parts.append(m.per_clip())
        takes.append(real)
        evaluated.extend(int(c) for c in ids[:real])
        if log is not None:
            log(f"batch {b // n + 1}/{math.ceil(num_clips / n)}: {real} clips, {int(steps.max())} steps")

    per_clip = concat_per_clip(parts, takes)
    summary = summarize(per_clip)
    errs = per_clip_errors(per_clip)
    rows = []
    for i, c in enumerate(evaluated):
        row = {"name": names[c], "clip_id": c, "frames": int(clip_len[c]),
               "success": not bool(per_clip["failed"][i]), "fail_step": int(per_clip["fail_step"][i])}
        row.update({k: v[i] for k, v in errs.items()})
        rows.append(row)
    return {"summary": summary, "per_clip": rows,
            "failed_clips": [r["name"] for r in rows if not r["success"]], "env_build_s": env_build_s}


# --- output ------------------------------------------------------------------------------------

def _fmt(x, spec=".2f"):
    return "-" if x is None else format(x, spec)


def format_table(summary: dict) -> str:
    cols = tuple(c for c in ("e_g_mpjpe", "e_mpjpe", "e_pa_mpjpe", "e_acc", "e_vel") if c in summary)
    head = f"{'':6}{'succ %':>8}" + "".join(f"{c:>12}" for c in cols) + f"{'clips':>8}{'frames':>9}"
    ok_clips = summary["num_clips"] - summary["num_failed"]
    succ = f"{'Succ':6}{100 * summary['succ']:8.2f}" + "".join(f"{_fmt(summary.get(c)):>12}" for c in cols) \
        + f"{ok_clips:>8}{summary['num_frames']:>9}"
    all_ = f"{'All':6}{100 * summary['succ']:8.2f}" + "".join(f"{_fmt(summary.get('all_' + c)):>12}" for c in cols) \
        + f"{summary['num_clips']:>8}{summary['all_num_frames']:>9}"
    return "\n".join([head, succ, all_, "(mm; acc mm/frame^2, vel mm/frame; Succ = successful clips only)"])


def _json_clean(x):
    # JSON has no NaN: undefined numbers become null
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _json_clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_clean(v) for v in x]
    return x


def write_json_atomic(path: str, obj) -> None:
    from warp_sim.io_atomic import atomic_write_text

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    atomic_write_text(path, json.dumps(_json_clean(obj), indent=1, allow_nan=False))


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m eval.imitation", description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", required=True, help="policy checkpoint written by a trainer")
    p.add_argument("--motions", required=True, help="motion library cache (.npz)")
    p.add_argument("--split", default="test", choices=("train", "test", "valid", "all"))
    p.add_argument("--device", default=None, help="cpu or cuda:0 (default: cuda:0 if available)")
    p.add_argument("--out", default=None, help="JSON file to write")
    p.add_argument("--worlds", type=int, default=512, help="worlds per batch (one clip per world)")
    p.add_argument("--step-layout", default="fused", choices=get_args(StepLayout),
                   help="the simulator's step layout (speed only; on the CPU the states agree bitwise)")
    p.add_argument("--pa-mpjpe", action="store_true",
                   help="also PA-MPJPE (an SVD per step; synchronises a CUDA device each step)")
    r = p.add_argument_group("fail-state recovery (eval.recovery)")
    r.add_argument("--recovery", choices=("fallen", "far", "both"), default=None,
                   help="run the recovery metric instead of the imitation metrics")
    r.add_argument("--episodes", type=int, default=256, help="recovery episodes per start kind (one world each)")
    r.add_argument("--recovery-time", type=float, default=5.0, help="time limit to recover (s)")
    r.add_argument("--recovery-distance", type=float, default=0.5,
                   help="recovered when the mean eval-body distance to the reference is within this (m)")
    r.add_argument("--far-distance", type=float, nargs=2, default=(1.0, 5.0), metavar=("MIN", "MAX"),
                   help="far starts: horizontal offset from the reference (m), uniform over the annulus")
    r.add_argument("--seed", type=int, default=0, help="the env's random starts")
    return p.parse_args(argv)


def main_recovery(args, policy, library, device: str, t0: float) -> dict:
    from eval.recovery import evaluate_recovery, format_recovery, recovery_config

    if args.episodes < 1 or args.recovery_time <= 0 or args.recovery_distance <= 0:
        raise SystemExit("--episodes, --recovery-time and --recovery-distance must be > 0")
    lo, hi = args.far_distance
    if not 0 <= lo <= hi:
        raise SystemExit(f"--far-distance: need 0 <= MIN <= MAX, got {lo} {hi}")
    base = _policy_env_config(getattr(policy, "env_config", None))
    steps = max(1, int(round(args.recovery_time / base.control_dt)))
    results, configs = {}, {}
    for mode in (("fallen", "far") if args.recovery == "both" else (args.recovery,)):
        config = recovery_config(base, mode, steps, (lo, hi))
        configs[mode] = config.to_dict()

        def make_env(n, config=config):
            env = _make_recovery_env(library, n, device, config, args.seed, step_layout=args.step_layout)
            env_obs = getattr(env, "obs_dim", None)
            if env_obs is not None and getattr(policy, "obs_dim", env_obs) != env_obs:
                raise SystemExit(f"{args.ckpt}: policy obs_dim {policy.obs_dim} != env obs_dim {env_obs}")
            return env

        results[mode] = evaluate_recovery(policy, make_env, args.episodes, args.recovery_time,
                                          args.recovery_distance, base.control_dt, device)
    wall = time.perf_counter() - t0
    out = {"recovery": results, "ckpt": args.ckpt, "motions": args.motions, "split": args.split, "device": device,
           "seed": args.seed, "far_distance": [lo, hi], "wall_time_s": wall, "env_config": configs}
    print(format_recovery(results))
    print(f"recovery on {device} in {wall:.1f} s")
    if args.out:
        write_json_atomic(args.out, out)
        print(f"wrote {args.out}")
    return out


def trained_overlap(policy, evaluated: list[str]) -> dict | None:
    """How many evaluated clips the policy was trained on ({"clips", "of", "partial"}), from the
    training record of its file; None when the file has none (exports before the record)."""
    meta = getattr(policy, "meta", None) or {}
    trained = meta.get("trained_clips")
    if trained is None:
        return None
    trained = set(trained)
    return {"clips": sum(1 for n in evaluated if n in trained), "of": len(evaluated),
            "partial": bool(meta.get("trained_clips_partial", False))}


def main(argv=None) -> dict:
    args = parse_args(argv)
    if args.worlds < 1:
        raise SystemExit(f"--worlds must be >= 1, got {args.worlds}")
    for flag, path in (("--ckpt", args.ckpt), ("--motions", args.motions)):
        if not os.path.isfile(path):
            raise SystemExit(f"{flag}: no such file {path}")
    if args.out:  # before the evaluation, not after it: its folder is made now and must take the file
        folder = os.path.dirname(os.path.abspath(args.out))
        try:
            os.makedirs(folder, exist_ok=True)
        except OSError as e:
            raise SystemExit(f"--out {args.out}: cannot make its folder ({e.strerror})") from None
        if os.path.isdir(args.out) or not os.access(folder, os.W_OK):
            raise SystemExit(f"--out {args.out}: not a writable file path")
    from train.cli import check_device

    device = check_device(args.device) if args.device else ("cuda:0" if torch.cuda.is_available() else "cpu")
    t0 = time.perf_counter()
    policy = load_any_policy(args.ckpt, device)
    library = _load_library(args.motions, device, None if args.split == "all" else args.split)
    if args.recovery:
        return main_recovery(args, policy, library, device, t0)
    config = _eval_config(getattr(policy, "env_config", None))

    def make_env(n):
        env = _make_env(library, n, device, config, step_layout=args.step_layout)
        env_obs = getattr(env, "obs_dim", None)
        if env_obs is not None and getattr(policy, "obs_dim", env_obs) != env_obs:
            raise SystemExit(f"{args.ckpt}: policy obs_dim {policy.obs_dim} != env obs_dim {env_obs}")
        return env

    t1 = time.perf_counter()
    result = evaluate(policy, library, make_env, args.worlds, device,
                      fail_distance=config.eval_distance, control_dt=config.control_dt, pa_mpjpe=args.pa_mpjpe,
                      log=lambda s: print(s, file=sys.stderr, flush=True))
    t2 = time.perf_counter()
    out = {"summary": result["summary"], "per_clip": result["per_clip"], "failed_clips": result["failed_clips"],
           "ckpt": args.ckpt, "motions": args.motions, "split": args.split, "device": device,
           "worlds": int(min(args.worlds, len(result["per_clip"]))),
           "wall_time_s": t2 - t0, "eval_time_s": t2 - t1, "env_build_s": result["env_build_s"],
           "step_layout": args.step_layout,
           "env_config": config.to_dict()}
    out["trained_on"] = trained_overlap(policy, [r["name"] for r in result["per_clip"]])
    print(format_table(result["summary"]))
    if out["trained_on"] is None:
        print("note: the policy holds no record of the clips it was trained on")
    elif out["trained_on"]["clips"]:
        seen = out["trained_on"]
        print(f"note: {'at least ' if seen['partial'] else ''}{seen['clips']} of the {seen['of']} evaluated clips "
              "were trained on by this policy" + (" (not held out)" if args.split in ("test", "valid") else ""))
    if result["failed_clips"]:
        shown = result["failed_clips"][:20]
        more = len(result["failed_clips"]) - len(shown)
        print("failed: " + ", ".join(shown) + (f" (+{more} more)" if more > 0 else ""))
    print(f"{len(result['per_clip'])} clips ({args.split}) on {device} in {t2 - t0:.1f} s "
          f"({args.step_layout} layout; the env built in {result['env_build_s']:.1f} s, the rollouts "
          f"{t2 - t1 - result['env_build_s']:.1f} s)")
    if args.out:
        write_json_atomic(args.out, out)
        print(f"wrote {args.out}")
    return out


if __name__ == "__main__":
    from train.cli import run_main

    sys.exit(run_main(main))  # a bad file or field: one line naming it, exit status 2
