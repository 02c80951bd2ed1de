"""`make demo`: the main job on the embedded data, on the CPU.

1. build a motion library from the shipped Bandai Namco clips (data/bandai-namco, CC BY-NC 4.0,
   Bandai Namco Research Inc.): BVH -> retarget -> clean -> cache;
2. simulate the humanoid in 4 worlds on the ground, its PD controllers tracking the reference
   joint angles of two clips. There is no learned policy yet: open-loop PD tracking has no
   balance feedback, so the humanoids drift and fall within a few seconds (the imitation
   policy of PHC+ is what keeps them up; the summary reports when they fall);
3. print a summary and write a USD stage and an MP4 (simulated humanoid vs reference ghost).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default=str(ROOT / "data" / "bandai-namco"))
    p.add_argument("--out", default=str(ROOT / "out"))
    p.add_argument("--seconds", type=float, default=4.0)
    p.add_argument("--device", default="cpu")
    args = p.parse_args(argv)

    import torch

    import warp_sim
    from warp_sim.data.__main__ import main as build_main
    from warp_sim.data.library import MotionLibrary
    from warp_sim.export import Rollout, write_usd, write_video
    from warp_sim.rotations_torch import quat_rotate_inverse

    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    motions = out / "demo_motions.npz"
    print(f"[1/3] motion library from {args.data}", flush=True)
    rc = build_main(["build", "--src", args.data, "--out", str(motions), "--report", str(out / "demo_report.json"),
                     "--test-fraction", "0"])
    if rc != 0:
        return rc
    lib = MotionLibrary.load(motions, device=args.device)
    names = lib.data.clip_names
    wanted = ["bow_normal", "walk-turn-left"]
    clip_ids = []
    for key in wanted:
        hits = [i for i, n in enumerate(names) if key in n]
        if not hits:
            print(f"error: no clip matching {key!r} in {motions}", file=sys.stderr)
            return 2
        clip_ids += [hits[0], hits[0]]
    W = len(clip_ids)

    print(f"[2/3] simulating {W} worlds for {args.seconds:.1f} s (physics 120 Hz, control 30 Hz, contacts on)",
          flush=True)
    model = warp_sim.smpl_humanoid()
    sim = warp_sim.Simulator(model, W, device=args.device, dt=1.0 / 120.0, substeps=4)
    ids = torch.tensor(clip_ids, device=sim.qpos.device)
    control_dt = sim.dt * sim.substeps
    # the second world of each clip starts 0.5 s into it, so the four worlds differ
    t = torch.tensor([0.0, 0.5] * (W // 2), device=sim.qpos.device)
    t0_clip = t.cpu().tolist()
    ref = lib.get_state(ids, t)
    qpos = torch.cat([ref.root_pos, ref.root_quat, ref.dof_pos], dim=1)
    qvel = torch.cat([ref.root_lin_vel, quat_rotate_inverse(ref.root_quat, ref.root_ang_vel), ref.dof_vel], dim=1)
    sim.reset(torch.arange(W), qpos, qvel)
    steps = int(round(args.seconds / control_dt))
    sim_pos, sim_quat, ref_pos, ref_quat = [], [], [], []
    errors, max_pen = [], torch.zeros(W)
    fell_at = [None] * W
    t0 = time.perf_counter()
    for k in range(steps):
        ref = lib.get_state(ids, t + control_dt)  # the pose of the next control step
        sim.ctrl.copy_(ref.dof_pos)
        sim.step()
        t = t + control_dt
        ref = lib.get_state(ids, t)
        err = (sim.body_pos - ref.body_pos).norm(dim=-1).mean(dim=-1)
        errors.append(err.cpu())
        depth = torch.where(sim.contact_mode > 0, sim.contact_depth, torch.zeros_like(sim.contact_depth))
        max_pen = torch.maximum(max_pen, depth.max(dim=1).values.cpu())
        for w in range(W):
            if fell_at[w] is None and sim.qpos[w, 2].item() < 0.6:
                fell_at[w] = round((k + 1) * control_dt, 2)
        sim_pos.append(sim.body_pos.cpu().clone())
        sim_quat.append(sim.body_quat.cpu().clone())
        ref_pos.append(ref.body_pos.cpu().clone())
        ref_quat.append(ref.body_quat.cpu().clone())
    wall = time.perf_counter() - t0
    errors = torch.stack(errors)
    summary = {
        "worlds": W, "control_steps": steps, "physics_steps_per_world": steps * sim.substeps,
        "wall_s": round(wall, 3), "world_steps_per_s": round(W * steps * sim.substeps / wall, 1),
        "device": str(sim.device), "diverged_worlds": int(sim.diverged.sum()),
        "per_world": [
            {"clip": names[c], "start_s": float(t0_clip[w]), "mean_body_error_mm": round(1000 * errors[:, w].mean().item(), 1),
             "final_root_height_m": round(sim.qpos[w, 2].item(), 3),
             "fell_at_s": fell_at[w],  # root below 0.6 m; None: stayed up
             "max_penetration_mm": round(1000 * max_pen[w].item(), 2)}
            for w, c in enumerate(clip_ids)],
    }
    print(json.dumps(summary, indent=1))

    print("[3/3] export", flush=True)
    rollout = Rollout(body_pos=torch.stack(sim_pos).numpy(), body_quat=torch.stack(sim_quat).numpy(),
                      fps=1.0 / control_dt, ref_body_pos=torch.stack(ref_pos).numpy(),
                      ref_body_quat=torch.stack(ref_quat).numpy(), model_name=model.name)
    usd_path = write_usd(out / "demo.usdc", model, rollout, worlds=list(range(W)))
    n = write_video(out / "demo.mp4", model, rollout, world=2)
    print(f"USD stage: {usd_path}")
    print(f"video ({n} frames, world 2: {names[clip_ids[2]]}): {out / 'demo.mp4'}")
    print("Motion data: Bandai Namco Research Motion Dataset, (c) Bandai Namco Research Inc., CC BY-NC 4.0 "
          "(https://creativecommons.org/licenses/by-nc/4.0/), unmodified BVH, retargeted here.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
