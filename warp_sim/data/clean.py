"""Rejecting corrupted clips (PULSE supplementary B.1): discontinuities, ground penetration,
floating. Works on humanoid body poses from the simulator's FK and the model's geoms.

Rules (every threshold is a field of :class:`CleanConfig`):

* **Discontinuity**: any frame where the root speed, the root acceleration (second difference),
  a body's linear speed or acceleration, or a body's angular speed (geodesic angle between
  consecutive world orientations / dt; wrists, hands and toes have a looser bound) exceeds
  its bound.
* **Penetration**: the lowest point of the humanoid's geometry (exact for spheres, capsules
  and boxes) is deeper than ``penetration_depth`` below z = 0 on any frame.
* **Floating**: a frame is airborne when the lowest geometry point is above ``contact_height``.
  An airborne span no longer than ``max_flight_time`` is always accepted (running, small hops).
  A longer span is a *jump* when it lasts at most ``max_jump_time`` and the root height over
  the span fits a ballistic parabola z(t) = z0 + v t - g t^2 / 2 (g = 9.81, z0 and v fitted by
  least squares) with RMS residual at most ``ballistic_rms``; any other long airborne span is
  floating and rejects the clip.
* **Unsupported**: the clip leans on something the scene does not have (a chair, a table, a
  rail: what PHC's hand-made AMASS occlusion list removes). On frames with ground contact (a
  geometry point within ``contact_height``) and a vertical load of at least ``min_support_load``
  of the weight, the zero-moment point of the bodies' centres of mass (multi-body cart-table
  model: body masses, accelerations of the COMs smoothed over ``zmp_smooth_frames``, the bodies'
  own rotational inertia left out) must lie in the convex hull of the contact points; a span
  longer than ``max_unsupported_time`` with it more than ``support_margin`` outside rejects the
  clip. Dynamic motion leaves the hull for short spans (in 45 of the 155 clips built from
  ../shared/data, median 0.07 s, longest 0.67 s: a kick on one foot); sitting on an unseen chair
  leaves it for as long as the sitting lasts.
* Clips shorter than ``min_frames`` are rejected (PHC drops clips under 10 frames).

A clip whose only issues are floating or unsupported spans keeps its frames before the first
one (``truncation_frame``; PHC truncates "sitting" and "airborne" clips the same way) when at
least ``min_frames`` remain and they pass every rule; any other issue rejects it.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from warp_sim.model import GEOM_BOX, GEOM_CAPSULE, GEOM_SPHERE

from . import rotations as rot


@dataclasses.dataclass
class CleanConfig:
    max_root_speed: float = 12.0  # m/s
    max_root_acc: float = 150.0  # m/s^2, second difference of the root position
    max_body_speed: float = 25.0  # m/s
    max_body_acc: float = 800.0  # m/s^2
    max_body_ang_speed: float = 60.0  # rad/s, every body but the distal ones
    # Wrists, hands and toes are light and their capture is the noisiest (CMU wrists reach
    # 50-60 rad/s at 30 Hz in clean walks); they get a looser bound.
    max_distal_ang_speed: float = 100.0  # rad/s
    distal_bodies: tuple[str, ...] = ("L_Wrist", "R_Wrist", "L_Hand", "R_Hand", "L_Toe", "R_Toe")
    penetration_depth: float = 0.05  # m below the ground
    contact_height: float = 0.08  # m: lowest point above this = airborne
    max_flight_time: float = 0.35  # s: airborne spans up to this are always fine
    max_jump_time: float = 1.2  # s: longest ballistic span accepted as a jump
    ballistic_rms: float = 0.06  # m: root-height residual of the ballistic fit
    gravity: float = 9.81
    support_margin: float = 0.15  # m: zero-moment point this far outside the contact hull = unsupported
    max_unsupported_time: float = 1.0  # s: longest unsupported span accepted
    zmp_smooth_frames: int = 5  # centred moving average (odd) of the COM positions before their second difference
    min_support_load: float = 0.5  # fraction of the weight: below it (take-off, landing) the ZMP is undefined
    min_frames: int = 10

    def with_overrides(self, items: list[str]) -> "CleanConfig":
        """A copy with FIELD=VALUE items applied (the build's --clean); an unknown field or a value
        that is not a number names the item. A rule is switched off by a bound of inf."""
        fields = {f.name: f for f in dataclasses.fields(self)}
        changes = {}
        for item in items:
            field, sep, value = item.partition("=")
            if not sep or field not in fields:
                raise ValueError(f"--clean {item!r}: expected FIELD=VALUE with FIELD one of {', '.join(fields)}")
            if field == "distal_bodies":
                changes[field] = tuple(v for v in value.split(",") if v)
                continue
            integer = fields[field].type in (int, "int")
            try:
                number = int(value) if integer else float(value)
            except ValueError:
                raise ValueError(f"--clean {item!r}: field {field!r} takes {'an integer' if integer else 'a number'}") \
                    from None
            # a NaN bound would switch its rule off silently (every comparison false); inf does it on purpose
            low = 1 if field in ("min_frames", "zmp_smooth_frames") else 0
            if math.isnan(number) or number < low or (field == "gravity" and number == 0):
                raise ValueError(f"--clean {item!r}: field {field!r} must be "
                                 + (f"an integer >= {low}" if integer else "a number >= 0 (inf: no bound)"
                                    if field != "gravity" else "a number > 0"))
            changes[field] = number
        return dataclasses.replace(self, **changes)


def geom_lowest_z(model, body_pos: np.ndarray, body_quat: np.ndarray) -> np.ndarray:
    """Lowest world z of every body geom, (T, nbody_geoms); planes/world geoms skipped.

    body_pos (T, nbody, 3), body_quat (T, nbody, 4) xyzw from the simulator's FK.
    """
    gb = np.asarray(model.geom_body)
    sel = np.flatnonzero(gb >= 0)
    T = body_pos.shape[0]
    out = np.empty((T, sel.size))
    for n, g in enumerate(sel):
        b = gb[g]
        q_b = body_quat[:, b]
        center = body_pos[:, b] + rot.quat_rotate(q_b, np.broadcast_to(model.geom_pos[g], (T, 3)))
        q_g = rot.quat_mul(q_b, np.broadcast_to(model.geom_quat[g], (T, 4)))
        m = rot.quat_to_matrix(q_g)  # columns = geom axes in world
        size = model.geom_size[g]
        t = int(model.geom_type[g])
        if t == GEOM_SPHERE:
            out[:, n] = center[:, 2] - size[0]
        elif t == GEOM_CAPSULE:
            out[:, n] = center[:, 2] - np.abs(m[:, 2, 2]) * size[1] - size[0]
        elif t == GEOM_BOX:
            out[:, n] = center[:, 2] - np.abs(m[:, 2, :]) @ size[:3]
        else:
            out[:, n] = center[:, 2]
    return out


def geom_support_points(model, body_pos: np.ndarray, body_quat: np.ndarray) -> np.ndarray:
    """Candidate ground-contact points of the body geoms, (T, P, 3): a sphere's bottom, the
    bottoms of a capsule's two end spheres, a box's eight corners (the points where each can
    first touch a plane: exact for a level plane, the lowest of them being geom_lowest_z)."""
    gb = np.asarray(model.geom_body)
    T = body_pos.shape[0]
    down = np.array([0.0, 0.0, 1.0])
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    points = []
    for g in np.flatnonzero(gb >= 0):
        b = gb[g]
        q_b = body_quat[:, b]
        center = body_pos[:, b] + rot.quat_rotate(q_b, np.broadcast_to(model.geom_pos[g], (T, 3)))
        m = rot.quat_to_matrix(rot.quat_mul(q_b, np.broadcast_to(model.geom_quat[g], (T, 4))))
        size = model.geom_size[g]
        t = int(model.geom_type[g])
        if t == GEOM_SPHERE:
            points.append(center[:, None] - size[0] * down)
        elif t == GEOM_CAPSULE:
            ends = center[:, None] + np.array([-1.0, 1.0])[None, :, None] * size[1] * m[:, None, :, 2]
            points.append(ends - size[0] * down)
        elif t == GEOM_BOX:
            points.append(center[:, None] + np.einsum("tij,kj->tki", m, corners * size[:3]))
        else:
            points.append(center[:, None])
    return np.concatenate(points, axis=1)


def zero_moment_point(model, body_pos: np.ndarray, body_quat: np.ndarray, dt: float, smooth_frames: int = 5,
                      gravity: float = 9.81) -> tuple[np.ndarray, np.ndarray]:
    """(ZMP on the ground (T, 2), vertical load / weight (T,)) of the bodies' centres of mass:
    p = sum m_i ((z_i'' + g) x_i - x_i'' z_i) / sum m_i (z_i'' + g), the rotational inertia of
    each body left out. The accelerations are second differences of the COM positions averaged
    over a centred window of smooth_frames (rounded up to odd; mocap noise grows with the second
    difference), computed only where the window and the difference are complete; the frames
    nearer the ends take the nearest such value (exact for constant acceleration, where padding
    the positions would invent one)."""
    mass = np.asarray(model.body_mass, dtype=np.float64)
    com = body_pos + rot.quat_rotate(body_quat, np.broadcast_to(model.body_ipos, body_pos.shape))  # (T, B, 3)
    T = com.shape[0]
    half = max(0, int(smooth_frames) // 2)
    if T < 2 * half + 3:  # too short for the window: unsmoothed
        half = 0
    acc = np.zeros_like(com)
    if T >= 3:
        w = 2 * half + 1
        csum = np.concatenate([np.zeros((1,) + com.shape[1:]), np.cumsum(com, axis=0)])
        smooth = (csum[w:] - csum[:-w]) / w  # frames half .. T-1-half
        inner = (smooth[2:] - 2 * smooth[1:-1] + smooth[:-2]) / dt ** 2  # frames half+1 .. T-2-half
        first, last = half + 1, T - 2 - half
        acc[first:last + 1] = inner
        acc[:first] = inner[0]
        acc[last + 1:] = inner[-1]
    vertical = mass * (acc[..., 2] + gravity)  # (T, B) vertical force each body needs
    load = vertical.sum(axis=1)
    moment = np.einsum("tb,tbk->tk", vertical, com[..., :2]) - np.einsum("b,tbk,tb->tk", mass, acc[..., :2],
                                                                        com[..., 2])
    with np.errstate(divide="ignore", invalid="ignore"):
        zmp = moment / load[:, None]
    return zmp, load / (mass.sum() * gravity)


def distance_outside_hull(p: np.ndarray, points: np.ndarray, valid: np.ndarray, chunk: int = 256) -> np.ndarray:
    """Distance of p (T, 2) outside the convex hull of its frame's valid points (T, P, 2), (T, P)
    bool; 0 inside, nan for a frame with no valid point. Exact and vectorised over frames: p is
    inside when the points seen from p leave no angular gap wider than pi; outside, the distance
    to the hull is the least distance to a segment between two of the points (its edges are
    among them, every other segment lies inside it)."""
    T, P = valid.shape
    out = np.full(T, np.nan)
    keep = valid.any(axis=0)  # points that never touch the ground in this clip play no part
    points, valid = points[:, keep], valid[:, keep]
    i, j = np.triu_indices(points.shape[1])  # i == j: the point itself (a single contact)
    for s in range(0, T, chunk):
        rel = points[s:s + chunk] - p[s:s + chunk, None]  # (t, P, 2) the points seen from p
        ok = valid[s:s + chunk]
        n = ok.sum(axis=1)
        ang = np.sort(np.where(ok, np.arctan2(rel[..., 1], rel[..., 0]), 4 * np.pi), axis=1)  # invalid: last
        gaps = np.diff(ang, axis=1)
        gaps[np.arange(gaps.shape[1])[None] >= (n[:, None] - 1)] = 0.0  # past the last valid angle
        rows = np.arange(len(n))
        wrap = 2 * np.pi + ang[:, 0] - ang[rows, np.maximum(n - 1, 0)]
        inside = (n >= 3) & (np.maximum(gaps.max(axis=1, initial=0.0), wrap) <= np.pi)
        a, b = rel[:, i], rel[:, j]
        ab = b - a
        length2 = (ab * ab).sum(axis=-1)
        t = np.clip(-(a * ab).sum(axis=-1) / np.where(length2 > 0, length2, 1.0), 0.0, 1.0)
        seg = np.linalg.norm(a + t[..., None] * ab, axis=-1)
        seg[~(ok[:, i] & ok[:, j])] = np.inf
        d = np.where(inside, 0.0, seg.min(axis=1, initial=np.inf))
        d[n == 0] = np.nan
        out[s:s + chunk] = d
    return out


def lowest_point_z(model, body_pos: np.ndarray, body_quat: np.ndarray) -> np.ndarray:
    """Lowest world z of the humanoid's geometry per frame, (T,)."""
    return geom_lowest_z(model, body_pos, body_quat).min(axis=1)


FEET = (("L_Ankle", "L_Toe"), ("R_Ankle", "R_Toe"))


def planted_foot_height(model, body_pos: np.ndarray, body_quat: np.ndarray, fps: float,
                        flat_tolerance: float = 0.005, speed_limit: float = 0.15,
                        min_frames: int = 10) -> tuple[float | None, int]:
    """Height of the ground that the clip's planted feet stand on: the median lowest z of a
    foot (its ankle and toe geoms) over the frames where that foot is flat (the two geoms' lowest
    points within ``flat_tolerance`` m) and still (the ankle's horizontal speed below
    ``speed_limit`` m/s). (height, frames), height None with fewer than ``min_frames`` such
    foot-frames. 0 for a clip whose flat stance is on the ground; the grounding of
    ``retarget.ground_qpos`` can leave it above 0, when a toe-off frame reaches lower (docs/training.md)."""
    names = list(model.body_name)
    gb = np.asarray(model.geom_body)
    low = geom_lowest_z(model, body_pos, body_quat)  # columns: the geoms with a body, in order
    body_of_column = gb[gb >= 0]
    T = body_pos.shape[0]
    heights = []
    for ankle, toe in FEET:
        a, t = names.index(ankle), names.index(toe)
        low_a = low[:, body_of_column == a].min(axis=1)
        low_t = low[:, body_of_column == t].min(axis=1)
        speed = np.zeros(T)
        speed[1:] = np.linalg.norm(np.diff(body_pos[:, a, :2], axis=0), axis=1) * fps
        planted = (np.abs(low_a - low_t) < flat_tolerance) & (speed < speed_limit)
        heights.append(np.minimum(low_a, low_t)[planted])
    heights = np.concatenate(heights)
    if heights.size < min_frames:
        return None, int(heights.size)
    return float(np.median(heights)), int(heights.size)


@dataclasses.dataclass
class ClipIssue:
    kind: str  # "discontinuity" | "penetration" | "floating" | "unsupported" | "too_short"
    detail: str
    frames: list[int]

    def to_json(self) -> dict:
        return {"kind": self.kind, "detail": self.detail, "frames": self.frames}


def _spans(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of runs of True."""
    m = np.concatenate([[False], mask.astype(bool), [False]])
    d = np.diff(m.astype(np.int8))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()))


def _frames(mask: np.ndarray, limit: int = 50) -> list[int]:
    return np.flatnonzero(mask)[:limit].astype(int).tolist()


def ballistic_residual(z: np.ndarray, dt: float, g: float) -> float:
    """RMS residual of z(t) = z0 + v t - g t^2/2 fitted to z (z0, v free)."""
    t = np.arange(z.shape[0]) * dt
    y = z + 0.5 * g * t ** 2
    a = np.stack([np.ones_like(t), t], axis=1)
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    return float(np.sqrt(np.mean((a @ coef - y) ** 2)))


# Issues after which the clip's earlier frames are still good motion: PHC truncates clips its
# occlusion list flags "sitting" or "airborne" at the flagged frame (facts.md 10.3) and drops
# clips with any other issue.
TRUNCATABLE_KINDS = ("unsupported", "floating")


def truncation_frame(issues: list[ClipIssue], min_frames: int) -> int | None:
    """The frame to cut the clip at (keeping frames before it) when every issue is of a
    truncatable kind and at least min_frames frames come before the earliest one; else None."""
    if not issues or any(i.kind not in TRUNCATABLE_KINDS or not i.frames for i in issues):
        return None
    cut = min(i.frames[0] for i in issues)
    return cut if cut >= min_frames else None


def check_clip(model, qpos: np.ndarray, body_pos: np.ndarray, body_quat: np.ndarray, fps: float,
               cfg: CleanConfig | None = None) -> list[ClipIssue]:
    """All issues of one clip (empty list = clean). Arrays as from the simulator's FK."""
    cfg = cfg or CleanConfig()
    T = qpos.shape[0]
    issues: list[ClipIssue] = []
    if T < cfg.min_frames:
        return [ClipIssue("too_short", f"{T} frames < {cfg.min_frames}", [])]
    dt = 1.0 / fps

    # --- discontinuities -------------------------------------------------------------------
    root = qpos[:, :3].astype(np.float64)
    v_root = np.linalg.norm(np.diff(root, axis=0), axis=-1) / dt  # (T-1,)
    a_root = np.linalg.norm(root[2:] - 2 * root[1:-1] + root[:-2], axis=-1) / dt ** 2  # (T-2,)
    v_body = np.linalg.norm(np.diff(body_pos, axis=0), axis=-1).max(axis=1) / dt
    a_body = np.linalg.norm(body_pos[2:] - 2 * body_pos[1:-1] + body_pos[:-2], axis=-1).max(axis=1) / dt ** 2
    dq = rot.quat_mul(rot.quat_conj(body_quat[:-1]), body_quat[1:])
    w_all = rot.quat_angle(dq) / dt  # (T-1, nbody)
    distal = np.array([n in cfg.distal_bodies for n in model.body_name])
    w_body = w_all[:, ~distal].max(axis=1) if (~distal).any() else np.zeros(T - 1)
    w_distal = w_all[:, distal].max(axis=1) if distal.any() else np.zeros(T - 1)
    checks = [
        ("root speed", v_root, cfg.max_root_speed, "m/s", 1),
        ("root acceleration", a_root, cfg.max_root_acc, "m/s^2", 1),
        ("body speed", v_body, cfg.max_body_speed, "m/s", 1),
        ("body acceleration", a_body, cfg.max_body_acc, "m/s^2", 1),
        ("body angular speed", w_body, cfg.max_body_ang_speed, "rad/s", 1),
        ("wrist/hand/toe angular speed", w_distal, cfg.max_distal_ang_speed, "rad/s", 1),
    ]
    for label, val, bound, unit, shift in checks:
        bad = val > bound
        if bad.any():
            issues.append(ClipIssue("discontinuity",
                                    f"{label} {val.max():.1f} {unit} > {bound:g}",
                                    [f + shift for f in _frames(bad)]))

    # --- penetration -----------------------------------------------------------------------
    low = lowest_point_z(model, body_pos, body_quat)
    sunk = low < -cfg.penetration_depth
    if sunk.any():
        issues.append(ClipIssue("penetration",
                                f"geometry {(-low.min()) * 100:.1f} cm below ground > "
                                f"{cfg.penetration_depth * 100:g} cm", _frames(sunk)))

    # --- floating --------------------------------------------------------------------------
    for s, e in _spans(low > cfg.contact_height):
        dur = (e - s) * dt
        if dur <= cfg.max_flight_time:
            continue
        if dur <= cfg.max_jump_time:
            res = ballistic_residual(root[s:e, 2], dt, cfg.gravity)
            if res <= cfg.ballistic_rms:
                continue
            why = f"not ballistic (root height residual {res:.3f} m > {cfg.ballistic_rms:g})"
        else:
            why = f"longer than a jump ({cfg.max_jump_time:g} s)"
        issues.append(ClipIssue("floating", f"airborne {dur:.2f} s at frames {s}-{e - 1}, {why}",
                                list(range(s, e))[:50]))

    # --- unsupported: the zero-moment point outside the contact hull -------------------------
    points = geom_support_points(model, body_pos, body_quat)
    zmp, load = zero_moment_point(model, body_pos, body_quat, dt, cfg.zmp_smooth_frames, cfg.gravity)
    outside = distance_outside_hull(np.nan_to_num(zmp), points[..., :2], points[..., 2] <= cfg.contact_height)
    unsupported = (load >= cfg.min_support_load) & (np.nan_to_num(outside) > cfg.support_margin)
    for s, e in _spans(unsupported):
        dur = (e - s) * dt
        if dur > cfg.max_unsupported_time:
            issues.append(ClipIssue("unsupported",
                                    f"zero-moment point up to {np.nanmax(outside[s:e]) * 100:.0f} cm outside the "
                                    f"ground contacts for {dur:.2f} s at frames {s}-{e - 1} (> "
                                    f"{cfg.max_unsupported_time:g} s beyond {cfg.support_margin * 100:g} cm): "
                                    "leaning on something the scene lacks", list(range(s, e))[:50]))
    return issues
