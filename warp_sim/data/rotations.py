"""Rotation utilities for the motion-data pipeline (numpy, offline; quaternions xyzw).

Everything here works on arrays with arbitrary leading batch dimensions: a quaternion array
has shape (..., 4) in xyzw order, a rotation matrix array (..., 3, 3) acting on column vectors.
These run at the file-format / preprocessing edge; the per-step path is Warp (kernels/).
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-12


def quat_normalize(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), _EPS)


def quat_identity(shape=()) -> np.ndarray:
    q = np.zeros(tuple(shape) + (4,))
    q[..., 3] = 1.0
    return q


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a*b (apply b first, then a)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ], axis=-1)


def quat_conj(q: np.ndarray) -> np.ndarray:
    q = np.array(q, dtype=np.float64, copy=True)
    q[..., :3] *= -1.0
    return q


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4)."""
    q = np.asarray(q, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    u = q[..., :3]
    w = q[..., 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    q = quat_normalize(q)
    x, y, z, w = np.moveaxis(q, -1, 0)
    m = np.empty(q.shape[:-1] + (3, 3))
    m[..., 0, 0] = 1 - 2 * (y * y + z * z)
    m[..., 0, 1] = 2 * (x * y - z * w)
    m[..., 0, 2] = 2 * (x * z + y * w)
    m[..., 1, 0] = 2 * (x * y + z * w)
    m[..., 1, 1] = 1 - 2 * (x * x + z * z)
    m[..., 1, 2] = 2 * (y * z - x * w)
    m[..., 2, 0] = 2 * (x * z - y * w)
    m[..., 2, 1] = 2 * (y * z + x * w)
    m[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return m


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """Rotation matrices -> unit quaternions xyzw with w >= 0 (Shepperd's method, batched)."""
    m = np.asarray(m, dtype=np.float64)
    shape = m.shape[:-2]
    m = m.reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    diag = np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2], tr], axis=-1)
    k = np.argmax(diag, axis=-1)
    q = np.empty((m.shape[0], 4))
    # Branch on the largest of (trace, diagonal) for numerical stability.
    i = k == 3
    s = np.sqrt(np.maximum(1.0 + tr[i], _EPS)) * 2
    q[i] = np.stack([(m[i, 2, 1] - m[i, 1, 2]) / s, (m[i, 0, 2] - m[i, 2, 0]) / s,
                     (m[i, 1, 0] - m[i, 0, 1]) / s, 0.25 * s], axis=-1)
    i = k == 0
    s = np.sqrt(np.maximum(1.0 + m[i, 0, 0] - m[i, 1, 1] - m[i, 2, 2], _EPS)) * 2
    q[i] = np.stack([0.25 * s, (m[i, 0, 1] + m[i, 1, 0]) / s, (m[i, 0, 2] + m[i, 2, 0]) / s,
                     (m[i, 2, 1] - m[i, 1, 2]) / s], axis=-1)
    i = k == 1
    s = np.sqrt(np.maximum(1.0 + m[i, 1, 1] - m[i, 0, 0] - m[i, 2, 2], _EPS)) * 2
    q[i] = np.stack([(m[i, 0, 1] + m[i, 1, 0]) / s, 0.25 * s, (m[i, 1, 2] + m[i, 2, 1]) / s,
                     (m[i, 0, 2] - m[i, 2, 0]) / s], axis=-1)
    i = k == 2
    s = np.sqrt(np.maximum(1.0 + m[i, 2, 2] - m[i, 0, 0] - m[i, 1, 1], _EPS)) * 2
    q[i] = np.stack([(m[i, 0, 2] + m[i, 2, 0]) / s, (m[i, 1, 2] + m[i, 2, 1]) / s, 0.25 * s,
                     (m[i, 1, 0] - m[i, 0, 1]) / s], axis=-1)
    q = quat_normalize(q)
    q = np.where(q[:, 3:4] < 0, -q, q)
    return q.reshape(shape + (4,))


def axis_angle_to_quat(rotvec: np.ndarray) -> np.ndarray:
    """Rotation vectors (axis * angle, rad) -> quaternions xyzw."""
    r = np.asarray(rotvec, dtype=np.float64)
    angle = np.linalg.norm(r, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(a/2)/a with its Taylor series near 0
    small = angle < 1e-8
    k = np.where(small, 0.5 - angle ** 2 / 48.0, np.sin(half) / np.where(small, 1.0, angle))
    return np.concatenate([r * k, np.cos(half)], axis=-1)


def quat_to_axis_angle(q: np.ndarray) -> np.ndarray:
    """Quaternions xyzw -> rotation vectors with angle in [0, pi]."""
    q = quat_normalize(q)
    q = np.where(q[..., 3:4] < 0, -q, q)
    s = np.linalg.norm(q[..., :3], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., 3:4])
    small = s < 1e-8
    k = np.where(small, 2.0, angle / np.where(small, 1.0, s))
    return q[..., :3] * k


def quat_from_axis(axis: str, angle: np.ndarray) -> np.ndarray:
    """Elementary rotation about 'x', 'y' or 'z' by angle (rad), batched over angle."""
    angle = np.asarray(angle, dtype=np.float64)
    q = np.zeros(angle.shape + (4,))
    q[..., "xyz".index(axis)] = np.sin(0.5 * angle)
    q[..., 3] = np.cos(0.5 * angle)
    return q


def euler_to_quat(angles: np.ndarray, order: str) -> np.ndarray:
    """Intrinsic Euler angles -> quaternion: R = R_order[0](a0) R_order[1](a1) R_order[2](a2).

    ``angles[..., i]`` is the angle (rad) about axis ``order[i]``. This is the BVH reading
    (channels applied in listed order to column vectors) and our hinge chain (order "xyz").
    """
    angles = np.asarray(angles, dtype=np.float64)
    q = quat_from_axis(order[0], angles[..., 0])
    for i in range(1, len(order)):
        q = quat_mul(q, quat_from_axis(order[i], angles[..., i]))
    return q


def quat_slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Shortest-path slerp, batched; t broadcast against q0[..., :1]."""
    q0 = quat_normalize(q0)
    q1 = quat_normalize(q1)
    t = np.asarray(t, dtype=np.float64)
    if t.ndim < q0.ndim:
        t = t.reshape(t.shape + (1,) * (q0.ndim - t.ndim))
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_t = np.sin(theta)
    lin = sin_t < 1e-6
    w0 = np.where(lin, 1.0 - t, np.sin((1.0 - t) * theta) / np.where(lin, 1.0, sin_t))
    w1 = np.where(lin, t, np.sin(t * theta) / np.where(lin, 1.0, sin_t))
    return quat_normalize(w0 * q0 + w1 * q1)


def quat_pow(q: np.ndarray, t: float) -> np.ndarray:
    """q^t along the shortest path (fraction t of the rotation)."""
    return quat_slerp(quat_identity(np.shape(q)[:-1]), q, np.full(np.shape(q)[:-1], t))


def quat_angle(q: np.ndarray) -> np.ndarray:
    """Rotation angle in [0, pi] of unit quaternions."""
    q = quat_normalize(q)
    return 2.0 * np.arctan2(np.linalg.norm(q[..., :3], axis=-1), np.abs(q[..., 3]))


def quat_make_continuous(q: np.ndarray, axis: int = 0) -> np.ndarray:
    """Flip signs along a time axis so consecutive quaternions have a positive dot product."""
    q = np.moveaxis(np.array(q, dtype=np.float64, copy=True), axis, 0)
    for t in range(1, q.shape[0]):
        flip = np.sum(q[t] * q[t - 1], axis=-1) < 0
        q[t][flip] *= -1.0
    return np.moveaxis(q, 0, axis)


def swing_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Minimal rotation (xyzw) taking unit direction a to unit direction b, batched."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    a = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), _EPS)
    b = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), _EPS)
    c = np.cross(a, b)
    d = np.sum(a * b, axis=-1, keepdims=True)
    q = np.concatenate([c, 1.0 + d], axis=-1)
    # Opposite directions: rotate pi about any axis orthogonal to a.
    opp = (1.0 + d[..., 0]) < 1e-9
    if np.any(opp):
        ortho = np.cross(a, np.array([1.0, 0.0, 0.0]))
        small = np.linalg.norm(ortho, axis=-1) < 1e-6
        ortho = np.where(small[..., None], np.cross(a, np.array([0.0, 1.0, 0.0])), ortho)
        q = np.where(opp[..., None], np.concatenate([ortho, np.zeros_like(d)], axis=-1), q)
    return quat_normalize(q)


def heading_angle(q: np.ndarray) -> np.ndarray:
    """Yaw of the rotated x axis, atan2(y, x): PHC's heading (``calc_heading`` in ZhengyiLuo/PHC
    phc/utils/torch_utils.py)."""
    x_axis = quat_rotate(q, np.broadcast_to([1.0, 0.0, 0.0], np.shape(q)[:-1] + (3,)))
    return np.arctan2(x_axis[..., 1], x_axis[..., 0])


# --------------------------------------------------------------------------------------------
# Intrinsic XYZ Euler decomposition (the humanoid's hinge chain), continuous over time
# --------------------------------------------------------------------------------------------

def _wrap_near(angle: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """angle + 2*pi*k closest to ref."""
    return angle - 2.0 * np.pi * np.round((angle - ref) / (2.0 * np.pi))


def matrix_to_euler_xyz(m: np.ndarray, prev: np.ndarray | None = None,
                        lock_eps: float = 1e-3) -> np.ndarray:
    """Decompose R = Rx(a) Ry(b) Rz(c) into (a, b, c) for a batch (..., 3, 3).

    Without ``prev`` returns the principal solution, b in [-pi/2, pi/2]. With ``prev``
    (same batch shape, (..., 3)) picks, per element, whichever of the two exact solutions
    (a, b, c) and (a + pi, pi - b, c + pi), each unwrapped by 2*pi towards ``prev``, is
    closest to ``prev``. Near gimbal lock (|cos b| < lock_eps) only a + c is defined: a is
    kept at prev's a and b, c are solved given a.
    """
    m = np.asarray(m, dtype=np.float64)
    sb = np.clip(m[..., 0, 2], -1.0, 1.0)
    a = np.arctan2(-m[..., 1, 2], m[..., 2, 2])
    b = np.arctan2(sb, np.sqrt(m[..., 0, 0] ** 2 + m[..., 0, 1] ** 2))
    c = np.arctan2(-m[..., 0, 1], m[..., 0, 0])
    cos_b = np.sqrt(m[..., 0, 0] ** 2 + m[..., 0, 1] ** 2)
    if prev is None:
        locked = cos_b < lock_eps
        if np.any(locked):
            # a = 0, c from the remaining matrix Ry(b) Rz(c): row 1 is (sin c, cos c, 0).
            a = np.where(locked, 0.0, a)
            c = np.where(locked, np.arctan2(m[..., 1, 0], m[..., 1, 1]), c)
        return np.stack([a, b, c], axis=-1)
    prev = np.asarray(prev, dtype=np.float64)
    s1 = np.stack([_wrap_near(a, prev[..., 0]), _wrap_near(b, prev[..., 1]),
                   _wrap_near(c, prev[..., 2])], axis=-1)
    s2 = np.stack([_wrap_near(a + np.pi, prev[..., 0]), _wrap_near(np.pi - b, prev[..., 1]),
                   _wrap_near(c + np.pi, prev[..., 2])], axis=-1)
    d1 = np.sum((s1 - prev) ** 2, axis=-1)
    d2 = np.sum((s2 - prev) ** 2, axis=-1)
    out = np.where((d2 < d1)[..., None], s2, s1)
    locked = cos_b < lock_eps
    if np.any(locked):
        # Keep a, solve Rx(a)^T R = Ry(b) Rz(c): b from row 0 / row 2 col 2, c from row 1.
        a_l = prev[..., 0]
        ca, sa = np.cos(a_l), np.sin(a_l)
        # rows of Rx(a)^T R
        r1 = ca[..., None] * m[..., 1, :] + sa[..., None] * m[..., 2, :]
        r2 = -sa[..., None] * m[..., 1, :] + ca[..., None] * m[..., 2, :]
        b_l = _wrap_near(np.arctan2(m[..., 0, 2], r2[..., 2]), prev[..., 1])
        c_l = _wrap_near(np.arctan2(r1[..., 0], r1[..., 1]), prev[..., 2])
        out = np.where(locked[..., None], np.stack([a_l, b_l, c_l], axis=-1), out)
    return out


def _matrix_log(m: np.ndarray) -> np.ndarray:
    """Rotation vector of (..., 3, 3) rotations (angles below pi)."""
    return quat_to_axis_angle(matrix_to_quat(m))


def _damped_euler_step(m: np.ndarray, prev: np.ndarray, lam2: np.ndarray, iterations: int) -> np.ndarray:
    """Damped Gauss-Newton from prev towards the rotation m: each step solves
    (J^T J + lam2 I) d = J^T e, e the rotation vector of m R(theta)^T and J's columns the hinge
    axes x, Rx(a) y, Rx(a) Ry(b) z in the parent frame. lam2 = 0 converges to the exact solution
    nearest prev; lam2 > 0 holds back the direction that becomes singular at the lock."""
    theta = prev.copy()
    for _ in range(iterations):
        r = quat_to_matrix(euler_to_quat(theta, "xyz"))
        e = _matrix_log(m @ np.swapaxes(r, -1, -2))
        a, b = theta[..., 0], theta[..., 1]
        ca, sa, cb, sb = np.cos(a), np.sin(a), np.cos(b), np.sin(b)
        one, zero = np.ones_like(a), np.zeros_like(a)
        jac = np.stack([np.stack([one, zero, zero], -1),  # x
                        np.stack([zero, ca, sa], -1),  # Rx(a) y
                        np.stack([sb, -sa * cb, ca * cb], -1)], -1)  # Rx(a) Ry(b) z; columns
        jt = np.swapaxes(jac, -1, -2)
        lhs = jt @ jac + lam2[..., None, None] * np.eye(3)
        step = np.linalg.solve(lhs, (jt @ e[..., None]))[..., 0]
        # at most 0.5 rad per hinge and iteration: a near-singular step must not leap to another
        # branch of the decomposition
        big = np.max(np.abs(step), axis=-1, keepdims=True)
        theta = theta + step * np.minimum(1.0, 0.5 / np.maximum(big, 1e-12))
        if big.max() < 1e-6:  # converged (the damped fixed point)
            break
    return theta


def quat_to_euler_xyz_sequence(q: np.ndarray, lock_eps: float = 1e-3, lock_damping: float = 0.0,
                               lock_band: float = 0.3, iterations: int = 12,
                               max_lock_error: float = 0.1) -> np.ndarray:
    """(T, ..., 4) local rotations -> (T, ..., 3) hinge angles, continuous along axis 0.

    The first frame takes, of the two exact solutions (a, b, c) and (a + pi, pi - b, c + pi)
    wrapped into [-pi, pi], the one nearer zero: a knee bent 115 deg about y is (0, 2.0, 0), not
    the principal (pi, 1.14, pi), which no PD target pi * a with |a| <= 1 reaches. Every later
    frame takes the solution nearest to the frame before (see :func:`matrix_to_euler_xyz`), so
    the angles stay continuous.

    ``lock_damping`` > 0: where the middle hinge is within ``lock_band`` of the lock (|cos b| <
    lock_band), a frame is instead a damped least-squares step from the frame before, with
    damping lock_damping^2 (1 - (|cos b| / lock_band)^2), zero at the band's edge: near the lock
    an exact decomposition turns a small off-axis rotation into fast, opposite x and z rates
    (a bent knee's twist), which the damping trades for a small orientation error there; a
    damped frame more than ``max_lock_error`` rad from the rotation takes the exact solution.
    """
    m = quat_to_matrix(q)
    out = np.empty(m.shape[:-2] + (3,))
    p = matrix_to_euler_xyz(m[0], lock_eps=lock_eps)
    p1 = _wrap_near(p, 0.0)
    p2 = _wrap_near(np.stack([p[..., 0] + np.pi, np.pi - p[..., 1], p[..., 2] + np.pi], axis=-1), 0.0)
    nearer = np.sum(p2 ** 2, axis=-1) < np.sum(p1 ** 2, axis=-1)
    out[0] = np.where(nearer[..., None], p2, p1)
    for t in range(1, m.shape[0]):
        exact = matrix_to_euler_xyz(m[t], prev=out[t - 1], lock_eps=lock_eps)
        if lock_damping > 0.0:
            cos_b = np.abs(np.cos(exact[..., 1]))
            near = cos_b < lock_band
            if np.any(near):  # only the hinges near the lock (most are not)
                lam2 = lock_damping ** 2 * np.clip(1.0 - (cos_b[near] / lock_band) ** 2, 0.0, 1.0)
                mt = m[t][near]
                damped = _damped_euler_step(mt, out[t - 1][near], lam2, iterations)
                # the damped frame stays within max_lock_error of the rotation, else the exact one
                miss = np.linalg.norm(_matrix_log(mt @ np.swapaxes(quat_to_matrix(euler_to_quat(damped, "xyz")), -1, -2)), axis=-1)
                exact[near] = np.where((miss <= max_lock_error)[:, None], damped, exact[near])
        out[t] = exact
    return out


def gaussian_filter1d(x: np.ndarray, sigma: float, axis: int = 0) -> np.ndarray:
    """Gaussian smoothing along one axis with edge (nearest) padding; sigma in samples."""
    if sigma <= 0:
        return np.asarray(x, dtype=np.float64)
    radius = int(4.0 * sigma + 0.5)
    k = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    k /= k.sum()
    x = np.moveaxis(np.asarray(x, dtype=np.float64), axis, 0)
    pad = np.concatenate([np.repeat(x[:1], radius, 0), x, np.repeat(x[-1:], radius, 0)], 0)
    out = np.zeros_like(x)
    for i, w in enumerate(k):
        out += w * pad[i:i + x.shape[0]]
    return np.moveaxis(out, 0, axis)
