"""How high the references of a motion cache stand: the ground that their planted feet rest on.

    python -m eval.reference_height --motions motions.npz [--out heights.json] [--top 10]

Per clip: ``planted_height`` (warp_sim.data.clean.planted_foot_height: the median lowest point
of the flat, still feet; None where a clip has too few such frames), ``planted_frames``, and the
per-frame lowest point of the whole humanoid (``lowest_median``, ``lowest_min``), all in metres.
A reference whose flat stance floats above z = 0 asks a policy for a height that its feet on
the ground cannot give (docs/training.md, "A lead for the error").
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np


def reference_heights(motions_path: str) -> dict:
    import warp_sim
    from warp_sim.data.clean import lowest_point_z, planted_foot_height
    from warp_sim.data.library import MotionData

    data = MotionData.load(motions_path)
    model = warp_sim.smpl_humanoid()
    rows = []
    for i, name in enumerate(data.clip_names):
        s, n = int(data.clip_start[i]), int(data.clip_len[i])
        body_pos = np.asarray(data.body_pos[s:s + n], dtype=np.float64)
        body_quat = np.asarray(data.body_quat[s:s + n], dtype=np.float64)
        body_quat /= np.linalg.norm(body_quat, axis=-1, keepdims=True)  # stored in float16
        low = lowest_point_z(model, body_pos, body_quat)
        height, frames = planted_foot_height(model, body_pos, body_quat, float(data.clip_fps[i]))
        rows.append({"name": str(name), "frames": n, "planted_height": height, "planted_frames": frames,
                     "lowest_median": float(np.median(low)), "lowest_min": float(low.min())})
    known = [r["planted_height"] for r in rows if r["planted_height"] is not None]
    summary = {"clips": len(rows), "with_planted_feet": len(known),
               "planted_height_median": float(np.median(known)) if known else None,
               "planted_height_max": float(np.max(known)) if known else None,
               "above_1cm": int(sum(h > 0.01 for h in known)), "above_3cm": int(sum(h > 0.03 for h in known))}
    return {"motions": motions_path, "summary": summary, "per_clip": rows}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--motions", required=True, help="motion cache (.npz)")
    p.add_argument("--out", default=None, help="JSON with the summary and every clip's row")
    p.add_argument("--top", type=int, default=10, help="clips to print, highest planted feet first")
    args = p.parse_args(argv)
    if not os.path.isfile(args.motions):
        raise SystemExit(f"error: --motions {args.motions}: no such file")
    out = reference_heights(args.motions)
    s = out["summary"]
    print(f"{s['clips']} clips, {s['with_planted_feet']} with planted feet: their ground at median "
          f"{100 * (s['planted_height_median'] or 0):.1f} cm, max {100 * (s['planted_height_max'] or 0):.1f} cm; "
          f"{s['above_1cm']} clips above 1 cm, {s['above_3cm']} above 3 cm")
    ranked = sorted((r for r in out["per_clip"] if r["planted_height"] is not None),
                    key=lambda r: -r["planted_height"])
    for r in ranked[:max(0, args.top)]:
        print(f"  {100 * r['planted_height']:5.1f} cm  (lowest point: median {100 * r['lowest_median']:.1f}, "
              f"min {100 * r['lowest_min']:.1f} cm)  {r['name']}")
    if args.out:
        from warp_sim.io_atomic import atomic_write_text

        atomic_write_text(args.out, json.dumps(out, indent=1) + "\n")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
