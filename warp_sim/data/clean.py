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
* Clips shorter than ``min_frames`` are rejected (PHC drops clips under 10 frames).
"""

from __future__ import annotations

import dataclasses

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
    min_frames: int = 10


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


def lowest_point_z(model, body_pos: np.ndarray, body_quat: np.ndarray) -> np.ndarray:
    """Lowest world z of the humanoid's geometry per frame, (T,)."""
    return geom_lowest_z(model, body_pos, body_quat).min(axis=1)


@dataclasses.dataclass
class ClipIssue:
    kind: str  # "discontinuity" | "penetration" | "floating" | "too_short"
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
    return issues
