"""Rotation utilities on torch tensors (quaternions xyzw, any leading batch shape): the torch
counterpart of ``warp_sim.data.rotations`` (numpy, offline), with the same names and
conventions, for code that runs on simulator views (the env glue, ``train/``, the demo).

Per-step hot paths belong in Warp kernels; these are for setup, resets and tests.
"""

from __future__ import annotations

import torch

_EPS = 1e-12


def quat_normalize(q: torch.Tensor) -> torch.Tensor:
    return q / q.norm(dim=-1, keepdim=True).clamp_min(_EPS)


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a*b (apply b first, then a)."""
    ax, ay, az, aw = a.unbind(-1)
    bx, by, bz, bw = b.unbind(-1)
    return torch.stack([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ], dim=-1)


def quat_conj(q: torch.Tensor) -> torch.Tensor:
    return torch.cat([-q[..., :3], q[..., 3:]], dim=-1)


def quat_rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4)."""
    xyz, w = q[..., :3], q[..., 3:4]
    t = 2.0 * torch.cross(xyz, v, dim=-1)
    return v + w * t + torch.cross(xyz, t, dim=-1)


def quat_rotate_inverse(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate vectors v (..., 3) by the inverse of unit quaternions q: world -> q's frame."""
    xyz, w = q[..., :3], q[..., 3:4]
    t = 2.0 * torch.cross(xyz, v, dim=-1)
    return v - w * t + torch.cross(xyz, t, dim=-1)


def axis_angle_to_quat(rotvec: torch.Tensor) -> torch.Tensor:
    """Rotation vectors (axis * angle, rad) -> quaternions xyzw."""
    angle = rotvec.norm(dim=-1, keepdim=True)
    half = 0.5 * angle
    small = angle < 1e-8
    # sin(a/2)/a with its Taylor series near 0
    k = torch.where(small, 0.5 - angle ** 2 / 48.0, torch.sin(half) / torch.where(small, torch.ones_like(angle), angle))
    return torch.cat([rotvec * k, torch.cos(half)], dim=-1)


def quat_to_axis_angle(q: torch.Tensor) -> torch.Tensor:
    """Quaternions xyzw -> rotation vectors with angle in [0, pi]."""
    q = quat_normalize(q)
    q = torch.where(q[..., 3:4] < 0, -q, q)
    s = q[..., :3].norm(dim=-1, keepdim=True)
    angle = 2.0 * torch.atan2(s, q[..., 3:4])
    small = s < 1e-8
    k = torch.where(small, torch.full_like(s, 2.0), angle / torch.where(small, torch.ones_like(s), s))
    return q[..., :3] * k


def heading_angle(q: torch.Tensor) -> torch.Tensor:
    """Yaw of the rotated x axis, atan2(y, x), rad."""
    x_axis = quat_rotate(q, torch.tensor([1.0, 0.0, 0.0], dtype=q.dtype, device=q.device).expand(q.shape[:-1] + (3,)))
    return torch.atan2(x_axis[..., 1], x_axis[..., 0])


def yaw_to_quat(yaw: torch.Tensor) -> torch.Tensor:
    """Rotations by yaw (rad) about +z, xyzw."""
    half = 0.5 * yaw
    z = torch.zeros_like(yaw)
    return torch.stack([z, z, torch.sin(half), torch.cos(half)], dim=-1)
