"""`make demo`: the main job on the embedded data, on the CPU.

1. build a motion library from the shipped Bandai Namco clips (data/bandai-namco, CC BY-NC 4.0,
   Bandai Namco Research Inc.): BVH -> retarget -> clean -> cache;
2. simulate 4 humanoids on the ground (physics 120 Hz, control 30 Hz, self-collision on), each
   tracking one clip from its first frame with the shipped imitation policy
   (checkpoints/imitator/policy.safetensors; --ckpt takes any policy file eval.imitation takes:
   a PPO actor, a PHC+ export, a PULSE model) in the evaluation protocol: deterministic actions,
   success = the mean body distance to the reference never exceeds 0.5 m;
   without a checkpoint (``--ckpt none``), the PD controllers replay the reference joint angles
   open loop and the humanoids fall;
3. print per-world success and tracking errors, and write a USD stage and an MP4 (simulated
   humanoid next to the reference ghost);
4. with a PULSE model (checkpoints/pulse/pulse.safetensors when present; --pulse), random motion
   from its learned prior (eval.generate): 2 humanoids from the first clip's start pose for
   --pulse-seconds, no reference; their time standing and root path printed, generate.usdc and
   generate.mp4 written.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
DEFAULT_CKPT = ROOT / "checkpoints" / "imitator" / "policy.safetensors"
DEFAULT_PULSE = ROOT / "checkpoints" / "pulse" / "pulse.safetensors"
CREDIT = ("Motion data: Bandai Namco Research Motion Dataset, (c) Bandai Namco Research Inc., CC BY-NC 4.0 "
          "(https://creativecommons.org/licenses/by-nc/4.0/), unmodified BVH, retargeted here.")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default=str(ROOT / "data" / "bandai-namco"))
    p.add_argument("--out", default=str(ROOT / "out"))
    p.add_argument("--ckpt", default=None,
                   help=f"policy file (default {DEFAULT_CKPT.relative_to(ROOT)} when present), or 'none' for open-loop PD")
    p.add_argument("--worlds", type=int, default=4)
    p.add_argument("--fallen", type=int, default=0,
                   help="extra worlds that start fallen (the env's fall pool) and must get up: recovered when "
                        "the mean body distance to the held reference pose is <= 0.5 m within 5 s")
    p.add_argument("--pulse", default=None,
                   help=f"PULSE model for random motion (default {DEFAULT_PULSE.relative_to(ROOT)} when present), "
                        "or 'none'")
    p.add_argument("--pulse-seconds", type=float, default=10.0)
    p.add_argument("--device", default="cpu")
    args = p.parse_args(argv)
    if args.worlds < 1 or args.fallen < 0 or not args.pulse_seconds > 0:
        print("error: need --worlds >= 1, --fallen >= 0 and --pulse-seconds > 0", file=sys.stderr)
        return 2
    from train.cli import check_device

    try:
        check_device(args.device)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.pulse is None:
        args.pulse = str(DEFAULT_PULSE) if DEFAULT_PULSE.is_file() else "none"
    if args.pulse.lower() != "none" and not pathlib.Path(args.pulse).is_file():
        print(f"error: no PULSE model at {args.pulse} (pass --pulse none to skip the random motion)", file=sys.stderr)
        return 2
    pulse_model = None
    if args.pulse.lower() != "none":  # a wrong file is named now, not after the three other stages
        from train.pulse import load_pulse

        try:
            pulse_model = load_pulse(args.pulse, args.device)
        except ValueError as e:
            print(f"error: {e} (pass --pulse none to skip the random motion)", file=sys.stderr)
            return 2

    import numpy as np
    import torch

    from eval.metrics import ImitationMetrics, per_clip_errors
    from warp_sim.data.__main__ import main as build_main
    from warp_sim.data.library import MotionLibrary
    from warp_sim.envs import ImitationConfig, ImitationEnv, eval_config
    from warp_sim.export import Rollout, write_usd, write_video

    if args.ckpt is not None and args.ckpt.lower() != "none" and not pathlib.Path(args.ckpt).is_file():
        # before minutes of motion-library building, not after
        print(f"error: no policy at {args.ckpt} (pass --ckpt none for open-loop PD)", file=sys.stderr)
        return 2
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    motions = out / "demo_motions.npz"
    stages = 3 if args.pulse.lower() == "none" else 4
    print(f"[1/{stages}] motion library from {args.data}", flush=True)
    rc = build_main(["build", "--src", args.data, "--out", str(motions), "--report", str(out / "demo_report.json"),
                     "--test-fraction", "0"])
    if rc != 0:
        return rc
    lib = MotionLibrary.load(motions, device=args.device)
    names = lib.clip_names
    # the longest clips, one per world
    order = np.argsort(-lib.data.clip_len, kind="stable")
    clip_ids = [int(order[i % len(order)]) for i in range(args.worlds)]

    policy = None
    if args.ckpt is None:
        if DEFAULT_CKPT.is_file():
            args.ckpt = str(DEFAULT_CKPT)
        else:
            print(f"note: no shipped policy at {DEFAULT_CKPT.relative_to(ROOT)}; replaying the reference open loop")
            args.ckpt = "none"
    if args.ckpt.lower() != "none":
        if not pathlib.Path(args.ckpt).is_file():
            print(f"error: no policy at {args.ckpt} (pass --ckpt none for open-loop PD)", file=sys.stderr)
            return 2
        from eval.imitation import load_any_policy  # any policy file: PPO actor, PHC+ export, PULSE

        try:
            policy = load_any_policy(args.ckpt, args.device)
        except (FileNotFoundError, ValueError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        policy_cfg = ImitationConfig.from_dict(policy.env_config)  # as trained: recovery_config keeps its zero_out_far
        env_cfg = eval_config(policy_cfg)
    else:
        env_cfg = eval_config(ImitationConfig(action_mode="direct", clip_actions=False))
    W = len(clip_ids)
    if policy is None:
        mode = "open-loop PD (no policy)"
    elif pathlib.Path(args.ckpt).resolve() == DEFAULT_CKPT.resolve():
        mode = "the shipped imitation policy"
    else:
        mode = f"the policy {args.ckpt}"
    print(f"[2/{stages}] {W} worlds tracking their clips with {mode} (physics 120 Hz, control 30 Hz, "
          f"self-collision {'on' if env_cfg.self_collision else 'off'})", flush=True)
    env = ImitationEnv(lib, W, device=args.device, config=env_cfg)
    if policy is not None and policy.obs_dim != env.obs_dim:
        print(f"error: {args.ckpt}: policy takes {policy.obs_dim} observations, the env gives {env.obs_dim}",
              file=sys.stderr)
        return 2
    ids = torch.tensor(clip_ids, device=env.device)
    steps_per_world = (lib.data.clip_len[clip_ids] - 1).astype(np.int64)
    steps = int(steps_per_world.max())
    metrics = ImitationMetrics(W, torch.as_tensor(steps_per_world), env.device)
    fallen = None
    if args.fallen and policy is None:
        print("note: --fallen needs a policy; open-loop PD has nothing to get up with")
    elif args.fallen:
        fallen = FallenWorlds(policy, lib, args.fallen, policy_cfg, args.device, steps)
        print(f"      + {args.fallen} world(s) starting fallen, {fallen.limit_s:.2f} s to get up", flush=True)
    sim_pos, sim_quat, ref_pos, ref_quat = [], [], [], []
    t0 = time.perf_counter()
    with torch.inference_mode():
        obs = env.start_clips(ids)
        metrics.begin(env.current_body_pos, env.current_ref_body_pos)
        for _ in range(steps):
            if policy is not None:
                actions = policy(obs)
            else:  # the reference joint angles of the next frame as PD targets
                actions = wp_to_torch_dof_pos(env)
            obs, _, _, info = env.step(actions)
            metrics.update(info["body_pos"], info["ref_body_pos"], info.get("diverged"))
            pose = [info["body_pos"], env.sim.body_quat, info["ref_body_pos"], env.current_ref_body_quat]
            if fallen is not None:  # its worlds follow the tracking ones in the stage
                pose = [torch.cat([a, b]) for a, b in zip(pose, fallen.step())]
            for frames, x in zip((sim_pos, sim_quat, ref_pos, ref_quat), pose):
                frames.append(x.cpu().clone())
    wall = time.perf_counter() - t0
    per_clip = {k: v.cpu() for k, v in metrics.per_clip().items()}
    errs = per_clip_errors(per_clip)
    summary = {
        "policy": str(args.ckpt) if policy is not None else None, "worlds": W, "control_steps": steps,
        "wall_s": round(wall, 2), "device": str(env.sim.device),
        "env_control_steps_per_s": round(W * steps / wall, 1),
        "per_world": [
            {"clip": names[c], "frames": int(lib.data.clip_len[c]),
             "success": not bool(per_clip["failed"][w]),
             "fail_step": int(per_clip["fail_step"][w]) if bool(per_clip["failed"][w]) else None,
             "e_g_mpjpe_mm": round(errs["e_g_mpjpe"][w], 1), "e_mpjpe_mm": round(errs["e_mpjpe"][w], 1)}
            for w, c in enumerate(clip_ids)],
    }
    summary["success_rate"] = sum(r["success"] for r in summary["per_world"]) / W
    if fallen is not None:
        summary["fallen_starts"] = fallen.result()
    print(json.dumps(summary, indent=1))

    print(f"[3/{stages}] export", flush=True)
    rollout = Rollout(body_pos=torch.stack(sim_pos).numpy(), body_quat=torch.stack(sim_quat).numpy(),
                      fps=1.0 / env_cfg.control_dt, ref_body_pos=torch.stack(ref_pos).numpy(),
                      ref_body_quat=torch.stack(ref_quat).numpy(), model_name=env.model.name)
    usd_path = write_usd(out / "demo.usdc", env.model, rollout, worlds=list(range(W + (args.fallen if fallen else 0))))
    n = write_video(out / "demo.mp4", env.model, rollout, world=0)
    print(f"USD stage: {usd_path}")
    print(f"video ({n} frames, world 0: {names[clip_ids[0]]}): {out / 'demo.mp4'}")
    if stages == 4:
        rc = random_motion(args.pulse, pulse_model, motions, clip_ids[0], names[clip_ids[0]], args.pulse_seconds,
                           args.device, out)
        if rc != 0:
            return rc
    print(CREDIT)
    return 0


PULSE_WORLDS = 2


def random_motion(model_path, model, motions, clip: int, clip_name: str, seconds: float, device,
                  out: pathlib.Path) -> int:
    """Stage 4: PULSE_WORLDS humanoids from frame 0 of ``clip``, each acting on z drawn from the
    prior of ``model`` (train.pulse.load_pulse of ``model_path``) every control step
    (eval.generate, seed 0); prints their statistics and writes generate.usdc, generate.mp4 and
    generate.json under ``out``."""
    from eval.generate import export_run, generate
    from warp_sim.io_atomic import atomic_write_text

    print(f"[4/4] random motion from the PULSE prior of {model_path}: {PULSE_WORLDS} humanoids from the start "
          f"pose of {clip_name}, {seconds:g} s, no reference", flush=True)
    try:
        run = generate(model, str(motions), seconds, 0, PULSE_WORLDS, start="standing", clip=clip, device=device,
                       model_name=str(model_path))
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    stats, usd, video = export_run(run, out)
    summary = {"model": str(model_path), "clip": clip_name, "seconds": seconds, "seed": 0,
               "per_world": [{k: (round(v, 2) if isinstance(v, float) else v) for k, v in r.items()}
                             for r in stats["per_world"]],
               "diversity_root_m": stats["diversity_root_m"]}
    atomic_write_text(out / "generate.json", json.dumps(summary, indent=1) + "\n")
    for w, r in enumerate(stats["per_world"]):
        if r["diverged_step"] is not None:
            print(f"      world {w}: the simulator flagged it diverged at step {r['diverged_step']}")
        print(f"      world {w}: up {r['seconds_up']:.1f} of {seconds:g} s, root path {r['path_length_m']:.2f} m, "
              f"displacement {r['displacement_m']:.2f} m")
    print(f"USD stage: {usd}")
    if video is not None:
        print(f"video (world 0): {video}")
    return 0


RECOVERY_SECONDS = 5.0  # the recovery metric's limit (eval.recovery, the PHC paper's "within 5 s")


class FallenWorlds:
    """Worlds that start in a pooled fallen pose with the reference held at a random clip time
    (eval.recovery's fallen mode), driven by the same policy; recovery tracked for 5 s, then
    they go on for the video. The window is 5 s or the demo's length if shorter (limit_s)."""

    def __init__(self, policy, library, n: int, env_cfg, device, demo_steps: int):
        from eval.recovery import RecoveryTracker, recovery_config
        from warp_sim.envs import ImitationEnv

        self.policy, self.dt = policy, env_cfg.control_dt
        max_steps = max(1, min(int(round(RECOVERY_SECONDS / self.dt)), int(demo_steps)))
        self.limit_s = max_steps * self.dt
        cfg = recovery_config(env_cfg, "fallen", max_steps, (1.0, 5.0))
        self.env = ImitationEnv(library, n, device=device, config=dataclasses.replace(cfg, fall_pool_size=max(8, n)),
                                seed=0)
        self.tracker = RecoveryTracker(n, max_steps, env_cfg.eval_distance, self.dt, self.env.device)
        self.obs = self.env.reset()
        self.tracker.begin(self.env.current_body_pos, self.env.current_ref_body_pos)

    def step(self):
        """One control step; (body_pos, body_quat, ref_body_pos, ref_body_quat) of its worlds."""
        self.obs, _, _, info = self.env.step(self.policy(self.obs))
        self.tracker.update(info["body_pos"], info["ref_body_pos"], info.get("diverged"))  # counts 5 s only
        return info["body_pos"], self.env.sim.body_quat, info["ref_body_pos"], self.env.current_ref_body_quat

    def result(self) -> list[dict]:
        steps = self.tracker.recover_step.cpu().tolist()
        return [{"recovered": k >= 0, "time_s": round(k * self.dt, 2) if k >= 0 else None,
                 "limit_s": round(self.limit_s, 2)} for k in steps]


def wp_to_torch_dof_pos(env):
    """Reference hinge angles of the next control step (the open-loop PD targets)."""
    import warp as wp

    return wp.to_torch(env._ref_next.clip["dof_pos"])


if __name__ == "__main__":
    sys.exit(main())
