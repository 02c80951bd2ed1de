"""Random motion generation with a PULSE model (issue "PULSE", deliverable 4).

    python -m eval.generate --model pulse.safetensors --motions motions.npz --seconds 60 --seed 0 --out gen/
        [--worlds 4] [--noise-scale 1.0] [--start standing|fallen] [--clip 0] [--device cpu|cuda:0]
        [--video/--no-video] [--usd/--no-usd]

Every control step (30 Hz) each world draws z ~ N(mu_p, (noise_scale sigma_p)^2) from the
learned prior of its own self observation and applies the decoder's action (no reference
tracking: the humanoid acts freely). The ablation latents have no prior (train/pulse.py): a
"sphere" model draws z uniformly on the sphere, a "vq" model a uniform code per part; the
noise scale is not used there. The imitation env is used only for its humanoid, its start
states, its action mapping and its observation kernels; its motion library gives the start pose.

Starts: "standing" = frame 0 of clip --clip in every world (reference state init, no heading
turn); "fallen" = a pose of the env's fall pool (``build_fall_pool``: random root orientation
dropped from 1 m with a random held action), one per world.

Writes to --out: ``generate.usdc`` (every world, side by side; not with --no-usd, for a machine
without usd-core), ``generate.mp4`` (world 0, unless --no-video or the encoder is missing: a
message says so) and ``stats.json``:

- per world: ``seconds_up`` (control frames 1..T whose head height is >= HEAD_UP_HEIGHT m,
  times the control step), ``path_length_m`` (sum of the horizontal root step lengths),
  ``displacement_m`` (horizontal root distance start to end), ``joint_vel_mean`` / ``joint_vel_max``
  (mean / max |joint velocity| over hinges and steps, rad/s), ``joint_acc_mean`` (mean
  |change of joint velocity| / control step over hinges and steps 2..T, rad/s^2: the jitter the
  seed reports for a quantised latent), ``diverged_step`` (null, or the
  step at which the simulator flagged the world: its statistics stop before it,
  ``seconds_simulated``);
- across worlds: ``diversity_root_m``, the mean over world pairs of the mean over frames of the
  horizontal distance between their root positions (``null`` with fewer than two worlds that
  did not diverge).

The same --seed gives the same file (the env's seed and the latent sampler's generator).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import math
import pathlib
import sys

import numpy as np

HEAD_UP_HEIGHT = 1.0  # m: the head of the standing SMPL humanoid is at ~1.5 m, lying ~0.1-0.3 m
ROOT, HEAD = 0, 13  # body indices (warp_sim.humanoid.BODY_NAMES: "Pelvis", "Head")


# --- statistics (plain numpy; tests check them against an oracle) ------------------------------

def generation_stats(body_pos: np.ndarray, joint_vel: np.ndarray, dt: float, diverged_step=None,
                     up_height: float = HEAD_UP_HEIGHT, head: int = HEAD, root: int = ROOT) -> dict:
    """body_pos (T + 1, W, nbody, 3): frame 0 is the start state; joint_vel (T, W, ndof) of
    steps 1..T; diverged_step (W,): the first step (1..T) after which the simulator flagged the
    world, or 0 for none. A diverged world is parked by the simulator, so its statistics use
    only frames 0..diverged_step - 1 (and steps 1..diverged_step - 1), and it is left out of
    the diversity. Returns {"per_world": [...], "diversity_root_m": float | None}."""
    body_pos = np.asarray(body_pos, dtype=np.float64)
    signed_vel = np.asarray(joint_vel, dtype=np.float64)
    joint_vel = np.abs(signed_vel)
    # |qdot_k - qdot_{k-1}| / dt of steps 2..T: the jitter of switching latents (seed C.3 on VQ)
    joint_acc = np.abs(np.diff(signed_vel, axis=0)) / dt  # (T - 1, W, ndof); row k - 2 is step k
    T, W = body_pos.shape[0] - 1, body_pos.shape[1]
    diverged_step = np.zeros(W, np.int64) if diverged_step is None else np.asarray(diverged_step, np.int64)
    last = np.where(diverged_step > 0, diverged_step - 1, T)  # last good frame of each world
    head_z = body_pos[:, :, head, 2]  # (T + 1, W)
    root_xy = body_pos[:, :, root, :2]  # (T + 1, W, 2)
    steps = np.linalg.norm(np.diff(root_xy, axis=0), axis=-1)  # (T, W): step k + 1's root move
    per_world = []
    for w in range(W):
        n = int(last[w])
        per_world.append({
            "seconds_simulated": float(n * dt),
            "seconds_up": float((head_z[1:n + 1, w] >= up_height).sum() * dt),
            "path_length_m": float(steps[:n, w].sum()),
            "displacement_m": float(np.linalg.norm(root_xy[n, w] - root_xy[0, w])),
            "joint_vel_mean": float(joint_vel[:n, w].mean()) if n else 0.0,
            "joint_vel_max": float(joint_vel[:n, w].max()) if n else 0.0,
            "joint_acc_mean": float(joint_acc[:n - 1, w].mean()) if n > 1 else 0.0,
            "diverged_step": int(diverged_step[w]) or None,
        })
    diversity = None
    good = [w for w in range(W) if diverged_step[w] == 0]
    if len(good) > 1:
        pair_means = [np.linalg.norm(root_xy[:, i] - root_xy[:, j], axis=-1).mean()
                      for a, i in enumerate(good) for j in good[a + 1:]]
        diversity = float(np.mean(pair_means))
    return {"per_world": per_world, "diversity_root_m": diversity}


def _finite_or_none(x):
    """JSON has no NaN: a non-finite number (a diverged world) becomes null."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite_or_none(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_finite_or_none(v) for v in x]
    return x


# --- the rollout ---------------------------------------------------------------------------------

def generation_config(env_config: dict, start: str, worlds: int, model_name: str = "the model"):
    """The model's env config with every reset and start randomisation off (and, for a fallen
    start, every new episode from the fall pool)."""
    from warp_sim.envs.config import ImitationConfig

    try:
        cfg = ImitationConfig.from_dict(dict(env_config or {}))
    except (ValueError, TypeError) as e:
        raise ValueError(f"{model_name}: field 'env_config': {e}") from None
    if cfg.action_mode == "residual":
        # its PD targets are offsets of the reference clip's angles, which go on playing in the
        # env: a rollout would replay the start clip, not a motion of the model's own
        raise ValueError(f"{model_name} acts in action mode 'residual' (targets relative to a reference clip), so it "
                         "cannot move without one; distil it with absolute actions (train.distill_pulse --env.action-mode "
                         "phc, the default, relabels a residual teacher)")
    return dataclasses.replace(cfg, random_heading=False, use_eval_rule=False, recovery_episode_prob=0.0,
                               far_init_prob=0.0, zero_out_far=False, max_episode_steps=0,
                               fall_init_prob=1.0 if start == "fallen" else 0.0,
                               fall_pool_size=max(4, worlds) if start == "fallen" else 0)


def generate(model, motions, seconds: float, seed: int, worlds: int, noise_scale: float = 1.0,
             start: str = "standing", clip: int = 0, device: str = "cpu", model_name: str = "the model") -> dict:
    """Roll out the decoder with prior samples; returns body_pos (T + 1, W, nb, 3), body_quat,
    joint_vel (T, W, ndof), diverged_step (W,) (see generation_stats), dt, env (numpy arrays).
    Errors name the model as model_name (its file in the CLI) and the motion set by its file."""
    import torch

    from warp_sim.envs import ImitationEnv

    cfg = generation_config(model.env_config, start, worlds, model_name)
    # Termination and resets off: auto_reset=False makes step_resets a no-op, so a world that
    # "fails" (its body far from the reference) or reaches its clip's end just goes on. The env
    # still computes a reward and done flags against the reference, which are ignored here; the
    # reference only feeds the goal part of the obs, which the prior and decoder never read.
    try:
        env = ImitationEnv(motions, worlds, device=device, config=cfg, seed=seed, auto_reset=False)
    except ValueError as e:
        if not str(e).startswith("ImitationConfig"):  # the motion set's own errors name its file
            raise
        # checks of the config against the humanoid (e.g. tracked_bodies' names)
        raise ValueError(f"{model_name}: field 'env_config': {e}") from None
    if env.obs_dim != model.obs_dim or env.act_dim != model.act_dim:
        raise ValueError(f"{model_name} takes {model.obs_dim} obs / gives {model.act_dim} actions, the env has "
                         f"{env.obs_dim} / {env.act_dim}")
    self_slice = env.obs_layout["self"]
    if self_slice.stop - self_slice.start != model.self_dim:
        raise ValueError(f"{model_name}: its self obs has {model.self_dim} features, the env's {self_slice}")
    if not 0 <= clip < env.motions.num_clips:
        raise ValueError(f"{motions if isinstance(motions, (str, pathlib.Path)) else 'the motion set'}: --clip {clip} "
                         f"is out of range: it has {env.motions.num_clips} clips")
    gen = torch.Generator(device=env.device)
    gen.manual_seed(int(seed))
    steps = int(round(seconds / cfg.control_dt))
    with torch.inference_mode():
        if start == "standing":
            obs = env.start_clips(torch.full((worlds,), clip, dtype=torch.long))
        else:  # fall_init_prob = 1: every world's new episode starts from a pooled fallen pose
            obs = env.reset()
        pos, quat, jvel = [env.sim.body_pos.cpu().clone()], [env.sim.body_quat.cpu().clone()], []
        diverged_step = torch.zeros(worlds, dtype=torch.long)
        for k in range(1, steps + 1):
            actions = model.sample_action(obs[:, self_slice], gen, noise_scale)
            obs, _reward, _done, _info = env.step(actions)
            pos.append(env.sim.body_pos.cpu().clone())
            quat.append(env.sim.body_quat.cpu().clone())
            jvel.append(env.sim.qvel[:, 6:].cpu().clone())
            flagged = env.sim.diverged.cpu().bool() & (diverged_step == 0)
            diverged_step[flagged] = k
    nd = env.act_dim
    return {"body_pos": torch.stack(pos).numpy(), "body_quat": torch.stack(quat).numpy(),
            "joint_vel": torch.stack(jvel).numpy() if jvel else np.zeros((0, worlds, nd), np.float32),
            "diverged_step": diverged_step.numpy(), "dt": cfg.control_dt, "env": env}


def export_run(run: dict, out: pathlib.Path, video: bool = True, usd: bool = True):
    """generation_stats of a generate() run, its USD stage (every world; unless ``usd`` is False)
    and MP4 (world 0) under ``out``: (stats, usd path or None, video path or None when it could
    not be written)."""
    from warp_sim.export import Rollout, write_video

    env = run["env"]
    stats = generation_stats(run["body_pos"], run["joint_vel"], run["dt"], run["diverged_step"])
    rollout = Rollout(body_pos=run["body_pos"], body_quat=run["body_quat"], fps=1.0 / run["dt"],
                      model_name=env.model.name)
    usd_path = None
    if usd:
        from warp_sim.export import write_usd

        usd_path = write_usd(out / "generate.usdc", env.model, rollout, worlds=list(range(run["body_pos"].shape[1])))
    mp4 = None
    if video:
        try:
            write_video(out / "generate.mp4", env.model, rollout, world=0)
            mp4 = str(out / "generate.mp4")
        except (ImportError, OSError, RuntimeError) as e:  # no imageio / ffmpeg, or the encoder failed
            print(f"note: no video written ({type(e).__name__}: {e}); the USD stage is {usd_path}", file=sys.stderr)
    return stats, usd_path, mp4


def resolve_clip(motions, spec, flag: str = "--clip") -> tuple[int, str]:
    """(index, name) of the clip that ``spec`` names in the motion file: an index, or the first
    clip whose name contains it (e.g. "walk_normal_001"). A ValueError names the file and flag."""
    from warp_sim.data.library import MotionData

    names = MotionData.load(motions).clip_names
    spec = str(spec)
    if spec.lstrip("-").isdigit():
        if not 0 <= int(spec) < len(names):
            raise ValueError(f"{motions}: {flag} {spec} is out of range: it has {len(names)} clips")
        return int(spec), names[int(spec)]
    for i, name in enumerate(names):
        if spec in name:
            return i, name
    raise ValueError(f"{motions}: {flag} {spec!r}: no clip name contains it")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, help="PULSE export (.safetensors) or distillation checkpoint (.pt)")
    p.add_argument("--motions", required=True, help="motion cache (.npz): the start pose")
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True)
    p.add_argument("--worlds", type=int, default=4)
    p.add_argument("--noise-scale", type=float, default=1.0)
    p.add_argument("--start", choices=("standing", "fallen"), default="standing")
    p.add_argument("--clip", default="0", help="clip whose frame 0 is the standing start: an index, or a part of "
                                              "its name (the first clip that has it, e.g. walk_normal_001)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--video", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--usd", action=argparse.BooleanOptionalAction, default=True,
                   help="write generate.usdc (needs usd-core; --no-usd: stats.json and the video alone)")
    args = p.parse_args(argv)
    if args.worlds < 1 or not args.seconds > 0 or not 0 <= args.noise_scale < float("inf"):  # NaN fails too
        raise SystemExit("error: need --worlds >= 1, --seconds > 0 and --noise-scale >= 0")
    if not pathlib.Path(args.motions).is_file():
        raise SystemExit(f"error: {args.motions}: no such motion file")
    from train.cli import check_device

    try:
        check_device(args.device)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None

    if args.usd:  # before the rollout, not after a minute of it
        try:
            importlib.import_module("pxr")  # usd-core
        except ImportError:
            raise SystemExit("error: writing generate.usdc needs the usd-core package; install it, or pass "
                             "--no-usd for stats.json (and the video) alone") from None
    try:
        clip, clip_name = resolve_clip(args.motions, args.clip)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    from train.pulse import load_pulse

    try:
        model = load_pulse(args.model, args.device)
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(f"error: {e}") from e
    try:
        run = generate(model, args.motions, args.seconds, args.seed, args.worlds, args.noise_scale,
                       args.start, clip, args.device, model_name=str(args.model))
    except ValueError as e:  # each message names its file: the model's, the motion set's
        raise SystemExit(f"error: {e}") from e

    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stats, usd, video = export_run(run, out, args.video, args.usd)
    summary = {
        "model": str(args.model), "motions": str(args.motions), "seed": args.seed, "worlds": args.worlds,
        "seconds": args.seconds, "control_steps": int(run["joint_vel"].shape[0]), "control_dt": run["dt"],
        "noise_scale": args.noise_scale, "latent": str(model.meta.get("latent", "vae")), "start": args.start,
        "clip": clip if args.start == "standing" else None,
        "clip_name": clip_name if args.start == "standing" else None,
        "up_rule": f"head height >= {HEAD_UP_HEIGHT} m, counted over control frames 1..T",
        "diversity_rule": ("mean over pairs of non-diverged worlds of the mean over frames 0..T of the "
                           "horizontal root distance (m)"),
        "usd": None if usd is None else str(usd), "video": video, **stats,
    }
    from warp_sim.io_atomic import atomic_write_text

    atomic_write_text(out / "stats.json", json.dumps(_finite_or_none(summary), indent=1) + "\n")
    up = [r["seconds_up"] for r in stats["per_world"]]
    print(f"{args.worlds} worlds, {args.seconds} s: seconds up {up}, diversity {stats['diversity_root_m']} m; "
          f"wrote {out / 'stats.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
