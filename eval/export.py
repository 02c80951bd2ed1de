"""Command line for export and inspection.

    python -m eval.export usd   --rollout ROLLOUT.npz --out out.usdc [--mjcf PATH] [--worlds 0 1 2] [--ascii]
    python -m eval.export video --rollout ROLLOUT.npz --out out.mp4|out.gif [--mjcf PATH] [--world 0]
    python -m eval.export plot  --log train.jsonl --out curves.png [--keys reward success]
    python -m eval.export plot  --clips results.json --out errors.png [--metric mpjpe_g_mm]

``--motion MOTIONS.npz --clip NAME`` (instead of ``--rollout``) plays a clip of the motion
library kinematically. The model is the built-in SMPL humanoid unless ``--mjcf`` names another.
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings


class CLIError(Exception):
    """A user-facing error: printed without a traceback."""


def load_model(mjcf: str | None):
    """The built-in humanoid, or the model of an MJCF file (imported lazily: the loaders live in
    modules that may be changing)."""
    try:
        if mjcf is None:
            from warp_sim import smpl_humanoid
            return smpl_humanoid()
        from warp_sim.mjcf import load_mjcf
        return load_mjcf(mjcf)
    except ImportError as err:
        what = "the built-in humanoid (warp_sim.smpl_humanoid)" if mjcf is None else \
            "the MJCF loader (warp_sim.mjcf)"
        raise CLIError(f"{what} is not available: {err}") from err


def rollout_from_motion(motion_path: str, clip: str, model):
    """A one-world Rollout that plays ``clip`` of a motion library file (the cache written by
    ``python -m warp_sim.data build``) kinematically. ``clip`` is a clip name or a substring
    that names exactly one clip."""
    from warp_sim.data.library import MotionData
    from warp_sim.export import Rollout

    try:
        data = MotionData.load(motion_path)
    except (OSError, ValueError, KeyError) as err:
        raise CLIError(f"{motion_path}: cannot read the motion library: {err}") from err
    hits = [i for i, n in enumerate(data.clip_names) if n == clip]
    if not hits:
        hits = [i for i, n in enumerate(data.clip_names) if clip in n]
    if len(hits) != 1:
        shown = ", ".join(data.clip_names[i] for i in hits[:5]) if hits else "none"
        raise CLIError(f"{motion_path}: --clip {clip!r} matches {len(hits)} clips ({shown}); name one")
    c = hits[0]
    a, n = int(data.clip_start[c]), int(data.clip_len[c])
    if data.body_pos.shape[1] != model.nbody:
        raise CLIError(f"{motion_path}: clips have {data.body_pos.shape[1]} bodies, the model has {model.nbody}")
    return Rollout(body_pos=data.body_pos[a:a + n, None].astype("float32"),
                   body_quat=data.body_quat[a:a + n, None].astype("float32"),
                   fps=float(data.clip_fps[c]), model_name=model.name)


def _load_inputs(args):
    if (args.rollout is None) == (args.motion is None):
        raise CLIError("give exactly one of --rollout ROLLOUT.npz or --motion MOTIONS.npz --clip NAME")
    if args.motion is not None and not args.clip:
        raise CLIError("--motion needs --clip NAME")
    model = load_model(args.mjcf)
    if args.rollout is not None:
        from warp_sim.export import load_rollout
        rollout = load_rollout(args.rollout)
        if rollout.model_name and rollout.model_name != model.name:
            warnings.warn(f"{args.rollout}: rollout was saved for model {rollout.model_name!r}, "
                          f"exporting with model {model.name!r}")
    else:
        rollout = rollout_from_motion(args.motion, args.clip, model)
    return model, rollout


def _cmd_usd(args) -> str:
    from warp_sim.export import write_usd
    model, rollout = _load_inputs(args)
    path = write_usd(args.out, model, rollout, worlds=args.worlds,
                     side_by_side_spacing=args.spacing, ghost=not args.no_ghost,
                     ascii=True if args.ascii else None)
    return f"wrote {path}: {rollout.num_frames} frames at {rollout.fps:g} fps, worlds {args.worlds or [0]}"


def _cmd_video(args) -> str:
    from warp_sim.export import write_video
    model, rollout = _load_inputs(args)
    n = write_video(args.out, model, rollout, world=args.world, width=args.width,
                    height=args.height, ghost=not args.no_ghost, frame_step=args.frame_step,
                    ghost_offset=args.ghost_offset)
    return f"wrote {args.out}: {n} frames"


def _cmd_plot(args) -> str:
    from warp_sim.export import plot_per_clip_errors, plot_training_curves
    if (args.log is None) == (args.clips is None):
        raise CLIError("give exactly one of --log train.jsonl or --clips results.json")
    if args.log is not None:
        keys = plot_training_curves(args.log, args.out, keys=args.keys)
        return f"wrote {args.out}: {', '.join(keys)}"
    n = plot_per_clip_errors(args.clips, args.out, metric=args.metric)
    return f"wrote {args.out}: {n} clips"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m eval.export", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)

    def inputs(sp):
        sp.add_argument("--rollout", help="rollout .npz written by warp_sim.export.save_rollout")
        sp.add_argument("--motion", help="motion library .npz (with --clip)")
        sp.add_argument("--clip", help="clip name in --motion")
        sp.add_argument("--mjcf", help="model MJCF (default: the built-in SMPL humanoid)")
        sp.add_argument("--out", required=True)
        sp.add_argument("--no-ghost", action="store_true", help="leave out the reference motion")

    u = sub.add_parser("usd", help="animated USD stage (.usdc/.usd binary, .usda text)")
    inputs(u)
    u.add_argument("--worlds", type=int, nargs="+", default=None, help="world indices (default 0)")
    u.add_argument("--spacing", type=float, default=2.0, help="m between worlds along y")
    u.add_argument("--ascii", action="store_true", help="write text USD (.usd or .usda)")
    u.set_defaults(func=_cmd_usd)

    v = sub.add_parser("video", help="headless MP4 or GIF of one world vs its reference")
    inputs(v)
    v.add_argument("--world", type=int, default=0)
    v.add_argument("--width", type=int, default=480)
    v.add_argument("--height", type=int, default=360)
    v.add_argument("--frame-step", type=int, default=1, help="keep every n-th frame")
    v.add_argument("--ghost-offset", type=float, nargs=3, default=(0.0, 0.0, 0.0),
                   metavar=("X", "Y", "Z"),
                   help="draw the reference shifted by this (m), e.g. 0 1 0 to put it beside")
    v.set_defaults(func=_cmd_video)

    pl = sub.add_parser("plot", help="training curves (JSONL) or per-clip errors (JSON)")
    pl.add_argument("--log", help="trainer JSONL log")
    pl.add_argument("--clips", help="per-clip results JSON: eval.imitation's --out file, or "
                                    "[{clip, success, <metric>}, ...]")
    pl.add_argument("--keys", nargs="+", default=None, help="metrics to plot (default: all)")
    pl.add_argument("--metric", default=None,
                    help="per-clip metric (default: e_g_mpjpe where the file has it, else mpjpe_g_mm)")
    pl.add_argument("--out", required=True, help="output .png")
    pl.set_defaults(func=_cmd_plot)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if getattr(args, "out", None):  # as eval.demo and eval.generate: the output folder is made
            os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        print(args.func(args))
    except (CLIError, ValueError, FileNotFoundError, KeyError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
