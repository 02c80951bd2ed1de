"""Motion-library builder CLI.

    python -m warp_sim.data build --src ../shared/data/bandai-namco [--src ../shared/data/cmu] \\
        --out motions.npz [--report report.json] [--test-fraction 0.1] [--test-list names.txt]

Every ``*.bvh`` (retargeted with the built-in joint map matching its joint names, or ``--rig``)
and every AMASS-style ``*.npz`` (``*shape.npz`` skipped) under each source folder becomes a
30 Hz humanoid clip, is checked by the cleaning rules, split train/test by a stable hash of its
name (or, with ``--split-by amass``, by AMASS sub-dataset as PHC and PULSE split it: test
Transitions_mocap and SSM_synced, valid HumanEva, MPI_HDM05, SFU and MPI_mosh, the 13 others
train; a clip of a sub-dataset in none of them is left out and named in the report), and written
into one cache file. Progress goes to stderr, the summary to stdout.

    python -m warp_sim.data subset --in motions.npz --out one.npz --clip NAME_SUFFIX [--clip NAME_SUFFIX ...]

writes the clips whose names end with the given suffixes into a new cache (e.g. the single
walking clip of a quick training run).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time

import numpy as np


def _find_sources(src_dirs: list[str]) -> list[tuple[str, str]]:
    """(clip name, path) for every motion file; names are '<folder>/<relative path>' sans extension."""
    out = []
    for src in src_dirs:
        src = os.path.normpath(src)
        if not os.path.isdir(src):
            raise SystemExit(f"error: --src {src}: not a folder")
        base = os.path.basename(src)
        for root, dirs, files in os.walk(src):
            dirs.sort()
            for f in sorted(files):
                low = f.lower()
                if not (low.endswith(".bvh") or (low.endswith(".npz") and not low.endswith("shape.npz"))):
                    continue
                path = os.path.join(root, f)
                rel = os.path.relpath(path, src)
                out.append((base + "/" + os.path.splitext(rel)[0].replace(os.sep, "/"), path))
    return out


def _progress(i: int, n: int, name: str, status: str) -> None:
    width = 30
    done = int(width * i / max(n, 1))
    sys.stderr.write(f"[{'#' * done}{'.' * (width - done)}] {i:4d}/{n} {name}: {status}\n")
    sys.stderr.flush()


def build(args: argparse.Namespace) -> int:
    import warp_sim
    from warp_sim.data import amass, clean, library, retarget
    from warp_sim.data.bvh import BVHError

    t0 = time.time()
    model = warp_sim.smpl_humanoid()
    rig = retarget.load_rig_map(args.rig) if args.rig else None
    cfg = clean.CleanConfig().with_overrides(args.clean)  # checked in main
    sources = _find_sources(args.src)
    if args.max_clips:
        sources = sources[:args.max_clips]
    if not sources:
        raise SystemExit("error: no .bvh or .npz motion files under " + ", ".join(args.src))
    test_list = None
    if args.test_list:
        with open(args.test_list, "r", encoding="utf-8-sig") as fh:
            entries = [(i, ln.strip()) for i, ln in enumerate(fh, start=1) if ln.strip() and not ln.startswith("#")]
        # a name that matches no clip (a typo, another --src root) would silently leave that clip in training
        known = {n for n, _ in sources}
        unknown = [(i, n) for i, n in entries if n not in known]
        if unknown:
            shown = "; ".join(f"line {i}: {n!r}" for i, n in unknown[:5]) + (" ..." if len(unknown) > 5 else "")
            raise SystemExit(f"error: {args.test_list}: {len(unknown)} name(s) match no clip under "
                             f"{', '.join(args.src)} ({shown}); clip names look like {sorted(known)[0]!r}")
        test_list = [n for _, n in entries]
    accepted, rejected = [], []
    clips_found = len(sources)
    if args.split_by == "amass":
        splits, kept = [], []
        for name, path in sources:
            subset, code = library.amass_subset_split(name)
            if code is None:
                detail = (f"sub-dataset {subset} is in no split of the AMASS protocol" if subset else
                          "in no AMASS sub-dataset folder (the folders of its path: "
                          + ", ".join(name.split("/")[:-1]) + ")")
                rejected.append({"name": name, "source": path, "reasons": [{"kind": "split", "detail": detail,
                                                                             "frames": []}]})
                continue
            kept.append((name, path))
            splits.append(code)
        if not kept:
            raise SystemExit(f"error: --split-by amass: no clip under {', '.join(args.src)} lies in a folder named "
                             f"after an AMASS sub-dataset (e.g. {library.AMASS_SPLITS['train'][0]}/ or "
                             f"{library.AMASS_SPLITS['test'][0]}/)")
        sources = kept
    else:
        splits = library.split_clips([n for n, _ in sources], args.test_fraction, test_list)

    for i, ((name, path), split) in enumerate(zip(sources, splits), start=1):
        try:
            if path.lower().endswith(".bvh"):
                motion, clip_rig = retarget.read_rig_bvh(path, rig)
                res = retarget.retarget_bvh(motion, model, clip_rig, fps=args.fps, device=args.device, name=name)
                qpos, err_mean, err_max, kind = res.qpos.astype(np.float64), res.error_mean, res.error_max, clip_rig.name
                mpjpe = res.scaled_mpjpe
                qpos, body_pos, body_quat = retarget.ground_qpos(model, qpos, device=args.device)
            else:
                qpos, _ = amass.read_amass(path, fps=args.fps)
                qpos, _ = retarget.canonicalize_qpos(qpos)
                qpos, body_pos, body_quat = retarget.ground_qpos(model, qpos, device=args.device)
                err_mean = err_max = mpjpe = float("nan")
                kind = "amass"
        except Exception as e:  # noqa: BLE001 - one bad clip (damaged zip, MemoryError, ...) never aborts the build
            expected = isinstance(e, (BVHError, amass.AMASSError, ValueError, KeyError))
            rejected.append({"name": name, "source": path, "reasons": [
                {"kind": "read_error", "detail": str(e) if expected else f"{type(e).__name__}: {e}",
                 "frames": []}]})
            _progress(i, len(sources), name, "read error: " + rejected[-1]["reasons"][0]["detail"])
            continue
        toes_levelled = 0
        if args.level_toes:
            # against the flat, still feet (the current ground where a clip has too few), then
            # grounded again: the first frames' lowest point is no longer a toe tip below the stance
            stance, _ = clean.planted_foot_height(model, body_pos, body_quat, args.fps)
            qpos, body_pos, body_quat, toes_levelled = retarget.level_toes(
                model, qpos, body_pos, body_quat, ground=stance or 0.0, device=args.device)
            if toes_levelled:
                qpos, body_pos, body_quat = retarget.ground_qpos(model, qpos, device=args.device)
        ground_shift = 0.0
        if args.ground == "planted":
            qpos, body_pos, body_quat, ground_shift = retarget.ground_planted_feet(
                model, qpos, body_pos, body_quat, args.fps, args.ground_max_sink)
        try:
            issues = clean.check_clip(model, qpos, body_pos, body_quat, args.fps, cfg)
        except Exception as e:  # noqa: BLE001
            rejected.append({"name": name, "source": path, "reasons": [
                {"kind": "check_error", "detail": f"{type(e).__name__}: {e}", "frames": []}]})
            _progress(i, len(sources), name, "check error: " + rejected[-1]["reasons"][0]["detail"])
            continue
        truncated = None
        retargeted = res if path.lower().endswith(".bvh") else None
        cut = clean.truncation_frame(issues, cfg.min_frames)
        if cut is not None:  # keep the good motion before a floating or unsupported span, as PHC does
            rest = clean.check_clip(model, qpos[:cut], body_pos[:cut], body_quat[:cut], args.fps, cfg)
            if not rest:
                truncated = {"frames_kept": cut, "frames_dropped": int(qpos.shape[0]) - cut,
                             "reasons": [x.to_json() for x in issues]}
                qpos, issues = qpos[:cut], []
                if retargeted is not None:  # the errors of the frames kept, not of the whole take
                    err_mean, err_max, mpjpe = retargeted.errors_until(cut)
        if issues:
            rejected.append({"name": name, "source": path, "frames": int(qpos.shape[0]),
                             "reasons": [x.to_json() for x in issues]})
            _progress(i, len(sources), name, "rejected: " + "; ".join(x.detail for x in issues))
            continue
        accepted.append({"name": name, "qpos": qpos, "fps": args.fps, "split": int(split), "source": path,
                         "error": err_mean, "error_max": err_max, "kind": kind,
                         "mpjpe": mpjpe, "truncated": truncated, "ground_shift": ground_shift,
                         "toes_levelled": toes_levelled})
        _progress(i, len(sources), name, f"ok, {qpos.shape[0]} frames"
                  + (f" (cut before frame {truncated['frames_kept']}: "
                     f"{truncated['reasons'][0]['kind']})" if truncated else "")
                  + (f", retarget error {err_mean * 100:.1f} cm" if np.isfinite(err_mean) else ""))

    if not accepted:
        if args.report:  # the reasons are what the user needs now
            from warp_sim.io_atomic import atomic_write_text

            atomic_write_text(args.report, json.dumps({"summary": {"clips_found": clips_found, "clips_accepted": 0,
                                                                   "clips_rejected": len(rejected)},
                                                       "rejected": rejected, "accepted": []}, indent=1) + "\n")
        for r in rejected:
            print(f"  {r['name']}: " + "; ".join(x["detail"] for x in r["reasons"]), file=sys.stderr)
        raise SystemExit(f"error: every clip was rejected ({len(rejected)}, reasons above"
                         + (f" and in {args.report}" if args.report else "") + "); nothing to write")
    data = library.build_motion_data(model, accepted, device=args.device)
    size = data.save(args.out)

    frames = np.array([c["qpos"].shape[0] for c in accepted])
    seconds = frames / args.fps
    errs = np.array([c["error"] for c in accepted])
    errs_max = np.array([c["error_max"] for c in accepted])
    mpjpes = np.array([c["mpjpe"] for c in accepted])
    fin = np.isfinite(errs)
    counts = {k: int(sum(c["split"] == code for c in accepted)) for k, code in library.SPLIT_CODES.items()}
    split_names = {code: k for k, code in library.SPLIT_CODES.items()}
    reason_counts: dict[str, int] = {}
    for r in rejected:
        for k in {x["kind"] for x in r["reasons"]}:
            reason_counts[k] = reason_counts.get(k, 0) + 1
    summary = {
        "clips_found": clips_found, "clips_accepted": len(accepted), "clips_rejected": len(rejected),
        "clips_truncated": sum(c["truncated"] is not None for c in accepted),
        "rejected_by_kind": reason_counts,
        "hours": float(seconds.sum() / 3600.0), "frames": int(frames.sum()), "fps": args.fps,
        "split": {"by": args.split_by, **counts,
                  **{f"{k}_hours": float(seconds[[c["split"] == code for c in accepted]].sum() / 3600.0)
                     for k, code in library.SPLIT_CODES.items()}},
        "retarget_error_m": {
            "mean": float(np.average(errs[fin], weights=frames[fin])) if fin.any() else None,
            "max": float(errs_max[fin].max()) if fin.any() else None,
            "scaled_mpjpe_mean": float(np.average(mpjpes[fin], weights=frames[fin])) if fin.any() else None,
            "definition": "humanoid FK joint positions vs source pose rebuilt with humanoid bone "
                          "lengths (see warp_sim/data/retarget.py); scaled_mpjpe: pelvis-relative "
                          "joints vs source scaled by the leg ratio, proportion differences included"},
        "ground": {"mode": args.ground, "max_sink_m": args.ground_max_sink if args.ground == "planted" else None,
                   "clips_lowered": int(sum(c["ground_shift"] > 0.0 for c in accepted)),
                   "clips_raised": int(sum(c["ground_shift"] < 0.0 for c in accepted)),
                   "shift_median_m": float(np.median([c["ground_shift"] for c in accepted])),
                   "shift_max_m": float(max(c["ground_shift"] for c in accepted))},
        "toes": {"levelled": bool(args.level_toes),
                 "clips_changed": int(sum(c["toes_levelled"] > 0 for c in accepted)),
                 "toe_frames_changed": int(sum(c["toes_levelled"] for c in accepted))},
        "cache": {"path": args.out, "bytes": int(size), "mib": size / 2 ** 20},
        "wall_time_s": time.time() - t0,
        # inf (a rule switched off) as the string "inf": strict JSON has no infinity
        "clean_config": {k: ("inf" if isinstance(v, float) and math.isinf(v) else v)
                         for k, v in dataclasses.asdict(cfg).items()},
    }
    if args.report:
        report = {"summary": summary,
                  "rejected": rejected,
                  "accepted": [{"name": c["name"], "source": c["source"], "frames": int(c["qpos"].shape[0]),
                                "split": split_names[c["split"]], "rig": c["kind"],
                                "retarget_error_mean_m": c["error"] if np.isfinite(c["error"]) else None,
                                "retarget_error_max_m": c["error_max"] if np.isfinite(c["error_max"]) else None,
                                "scaled_mpjpe_m": c["mpjpe"] if np.isfinite(c["mpjpe"]) else None,
                                "ground_shift_m": c["ground_shift"], "toe_frames_levelled": c["toes_levelled"],
                                **({"truncated": c["truncated"]} if c["truncated"] else {})}
                               for c in accepted]}
        from warp_sim.io_atomic import atomic_write_text

        atomic_write_text(args.report, json.dumps(report, indent=1) + "\n")

    print(f"clips: {len(accepted)} accepted of {clips_found} ({summary['frames']} frames, "
          f"{summary['hours']:.3f} h at {args.fps:g} Hz)")
    print(f"rejected: {len(rejected)}" + (f" {reason_counts}" if rejected else ""))
    for c in accepted:
        if c["truncated"]:
            t = c["truncated"]
            print(f"  truncated {c['name']}: kept {t['frames_kept']} frames, dropped {t['frames_dropped']}: "
                  + "; ".join(x["detail"] for x in t["reasons"]))
    for r in rejected:
        print(f"  {r['name']}: " + "; ".join(x["detail"] for x in r["reasons"]))
    print(f"split ({args.split_by}): train {summary['split']['train']}, test {summary['split']['test']}"
          + (f", valid {summary['split']['valid']}" if summary['split']['valid'] else ""))
    e = summary["retarget_error_m"]
    if e["mean"] is not None:
        print(f"retarget error: mean {e['mean'] * 100:.2f} cm, max {e['max'] * 100:.2f} cm "
              f"(scaled-source MPJPE incl. proportion differences: {e['scaled_mpjpe_mean'] * 100:.1f} cm)")
    if args.level_toes:
        print(f"toes levelled (retarget.level_toes): {summary['toes']['toe_frames_changed']} toe-frames of "
              f"{summary['toes']['clips_changed']} clips")
    if args.ground == "planted":
        g = summary["ground"]
        print(f"ground (planted feet, at most {args.ground_max_sink * 100:g} cm of sinking): {g['clips_lowered']} "
              f"clips lowered, {g['clips_raised']} raised; shift median {g['shift_median_m'] * 100:.1f} cm, "
              f"max {g['shift_max_m'] * 100:.1f} cm")
    print(f"cache: {args.out} {size / 2 ** 20:.2f} MiB")
    print(f"wall time: {summary['wall_time_s']:.1f} s")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m warp_sim.data", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build", help="retarget, clean and cache motion clips")
    b.add_argument("--src", action="append", required=True, help="folder of .bvh / AMASS .npz files (repeatable)")
    b.add_argument("--out", required=True, help="cache file to write (.npz)")
    b.add_argument("--report", help="JSON report of accepted and rejected clips (.json)")
    b.add_argument("--test-fraction", type=float, default=None, help="default 0.1 (with --split-by hash)")
    b.add_argument("--test-list", help="file of clip names (one per line) that form the test split")
    b.add_argument("--split-by", choices=("hash", "amass"), default="hash",
                   help="hash: --test-fraction of the clips by a stable hash of the name (or --test-list); "
                        "amass: by AMASS sub-dataset folder, as PHC / PULSE (facts.md 10.3)")
    b.add_argument("--rig", help="JSON/YAML joint map for BVH files of another skeleton")
    b.add_argument("--fps", type=float, default=30.0)
    b.add_argument("--device", default="cpu", help="Warp device for FK (cpu, cuda:0)")
    b.add_argument("--ground", choices=("first-frames", "planted"), default="first-frames",
                   help="first-frames: the lowest point of the first 30 frames at z = 0 (the public code's "
                        "height fix); planted: then lowered until the flat, still feet stand at z = 0, by "
                        "at most --ground-max-sink (retarget.ground_planted_feet)")
    b.add_argument("--ground-max-sink", type=float, default=0.04, metavar="M",
                   help="planted: no frame's lowest point goes deeper than this (m); below the cleaning's "
                        "penetration_depth")
    b.add_argument("--level-toes", action="store_true",
                   help="pitch up the toes that reach below the flat stance until they rest on it "
                        "(retarget.level_toes), before grounding")
    b.add_argument("--max-clips", type=int, default=0, help="only the first N files (for quick runs)")
    b.add_argument("--clean", nargs="+", action="extend", default=[], metavar="FIELD=VALUE",
                   help="cleaning thresholds to override (warp_sim.data.clean.CleanConfig), e.g. "
                        "max_unsupported_time=2.0; inf switches a rule off")
    s = sub.add_parser("subset", help="copy some clips of a cache into a new cache")
    s.add_argument("--in", dest="src_cache", required=True, help="cache file to read (.npz)")
    s.add_argument("--out", required=True, help="cache file to write (.npz)")
    s.add_argument("--clip", action="append", default=[], help="clip name suffix (repeatable)")
    s.add_argument("--clips-of", metavar="CACHE", help="also keep every clip whose exact name this other "
                                                        "cache holds (e.g. the same clips from another build)")
    args = p.parse_args(argv)
    # check where the results go before minutes of retargeting, not at the final write
    from warp_sim.io_atomic import check_output_path

    try:
        check_output_path(args.out, (".npz",), "motion cache")
        if getattr(args, "report", None):
            check_output_path(args.report, (".json",), "build report")
    except (ValueError, FileNotFoundError) as e:
        p.error(str(e))
    if args.cmd == "build":
        if args.split_by == "amass" and (args.test_list or args.test_fraction is not None):
            p.error("--split-by amass chooses the test split by sub-dataset: drop --test-list / --test-fraction")
        if args.test_fraction is None:
            args.test_fraction = 0.1
        if not 0.0 <= args.test_fraction <= 1.0:
            p.error("--test-fraction must be in [0, 1]")
        from warp_sim.data.clean import CleanConfig

        try:
            cfg = CleanConfig().with_overrides(args.clean)
        except ValueError as e:
            p.error(str(e))
        if args.ground == "planted" and not 0.0 <= args.ground_max_sink < cfg.penetration_depth:
            # deeper, the cleaning would reject the clips that grounding lowered that far
            p.error(f"--ground-max-sink {args.ground_max_sink}: must be >= 0 and below the cleaning's "
                    f"penetration_depth ({cfg.penetration_depth} m)")
        return build(args)
    if args.cmd == "subset":
        if not args.clip and not args.clips_of:
            p.error("subset: name the clips to keep with --clip and/or --clips-of")
        return subset(args)
    return 2


def subset(args: argparse.Namespace) -> int:
    from warp_sim.data.library import MotionData

    data = MotionData.load(args.src_cache)
    keep = np.array([any(n.endswith(c) for c in args.clip) for n in data.clip_names], dtype=bool)
    missing = [c for c in args.clip if not any(n.endswith(c) for n in data.clip_names)]
    if missing:
        print(f"error: {args.src_cache}: no clip named ...{missing[0]}", file=sys.stderr)
        return 2
    if args.clips_of:
        other = set(MotionData.load(args.clips_of).clip_names)
        keep |= np.array([n in other for n in data.clip_names], dtype=bool)
        absent = sorted(other - set(data.clip_names))
        if absent:  # a clip the other build kept and this one rejected: said, not hidden
            print(f"note: {len(absent)} clip(s) of {args.clips_of} are not in {args.src_cache}: "
                  + ", ".join(absent[:5]) + (" ..." if len(absent) > 5 else ""))
    part = data.subset(keep)
    size = part.save(args.out)
    print(f"{args.out}: {part.num_clips} clips, {part.num_frames} frames, {size / 2**20:.2f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
