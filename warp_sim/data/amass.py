"""AMASS-style SMPL(-H) npz clips -> humanoid qpos.

Input keys: ``poses`` (N, 156 SMPL-H, 72 SMPL or >= 66) axis-angle in the SMPL joint order
(``SMPL_BONE_ORDER_NAMES`` below; ZhengyiLuo/PHC scripts/data_process/process_amass_raw.py), ``trans`` (N, 3) world translation (Z up), ``mocap_framerate`` (AMASS) or
``mocap_frame_rate`` (SMPL-X releases). ``betas``, ``gender`` and ``dmpls`` are ignored: the
humanoid is the neutral body (PHC zeroes betas too). With 156 or 66..71 values per frame the
two SMPL hand joints are zero (SMPL-H stores finger joints there, PHC drops them); with 72 the
SMPL hand rotations are used.

Frames. SMPL's canonical body frame is Y up, facing +Z, left +X; AMASS's root rotation G_0
takes it to the Z-up world. Our humanoid's rest frame is Z up, facing +X, left +Y, i.e. the
SMPL frame rotated by U = quat(0.5, 0.5, 0.5, 0.5) (xyzw, 120 degrees about (1,1,1): x->y,
y->z, z->x). PHC's upright fix (``upright_start``; ZhengyiLuo/PHC
scripts/data_process/convert_amass_data.py) re-expresses every global rotation as
W_j = G_j U^-1. For a local rotation L_j = G_parent^-1 G_j this gives
W_parent^-1 W_j = U L_j U^-1: the axis of every local axis-angle vector is rotated by U and the
angle kept. The root's world rotation is G_0 U^-1.

Root position: the SMPL pelvis joint sits at trans + J_0 (J_0 = rest pelvis joint of the
neutral body, in the model frame; the root rotation pivots about it).
"""

from __future__ import annotations

import os

import numpy as np

from . import rotations as rot
from .library import NPZ_READ_ERRORS
from .retarget import qpos_from_rotations

SMPL_BONE_ORDER = [
    "Pelvis", "L_Hip", "R_Hip", "Torso", "L_Knee", "R_Knee", "Spine", "L_Ankle", "R_Ankle", "Chest",
    "L_Toe", "R_Toe", "Neck", "L_Thorax", "R_Thorax", "Head", "L_Shoulder", "R_Shoulder", "L_Elbow",
    "R_Elbow", "L_Wrist", "R_Wrist", "L_Hand", "R_Hand",
]
SMPL_PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21]
# sim body i takes SMPL joint SMPL_TO_SIM[i] (PHC's SMPL -> MuJoCo order map, ZhengyiLuo/PHC
# scripts/data_process/convert_amass_data.py)
SMPL_TO_SIM = [0, 1, 4, 7, 10, 2, 5, 8, 11, 3, 6, 9, 12, 15, 13, 16, 18, 20, 22, 14, 17, 19, 21, 23]
UPRIGHT_QUAT = np.array([0.5, 0.5, 0.5, 0.5])  # xyzw
# Neutral SMPL rest pelvis joint (model frame, m). Approximate values of the neutral model's
# J_regressor applied to its template; only the horizontal part matters here because clips
# are put on the ground afterwards.
SMPL_NEUTRAL_PELVIS = np.array([-0.0018, -0.2233, 0.0282])


class AMASSError(ValueError):
    pass


MIN_FPS, MAX_FPS = 1.0, 1000.0  # accepted source frame rates


def _framerate(data, path: str) -> float:
    for key in ("mocap_framerate", "mocap_frame_rate"):
        if key in data:
            values = np.asarray(data[key]).reshape(-1)
            if values.size != 1 or values.dtype.kind not in "iuf":
                raise AMASSError(f"{path}: field {key} must be one number (a frame rate), got "
                                 f"{values.size} value(s) of dtype {values.dtype}")
            fr = float(values[0])
            # outside this range resampling would allocate absurd frame counts (1e-9 fps: 1e10)
            if not (np.isfinite(fr) and MIN_FPS <= fr <= MAX_FPS):
                raise AMASSError(f"{path}: field {key} must be a frame rate between {MIN_FPS:g} and "
                                 f"{MAX_FPS:g} fps, got {fr:g}")
            return fr
    raise AMASSError(f"{path}: no mocap_framerate / mocap_frame_rate field (keys: {sorted(data.keys())})")


def smpl_pose_to_sim_rotations(pose_aa: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T, 24, 3) SMPL-order axis-angle -> root world quat (T, 4) and sim local quats (T, 23, 4)
    in the humanoid's upright frame."""
    q = rot.axis_angle_to_quat(pose_aa[:, SMPL_TO_SIM])  # (T, 24, 4) sim order
    u = np.broadcast_to(UPRIGHT_QUAT, q.shape)
    u_inv = rot.quat_conj(u)
    root = rot.quat_mul(q[:, 0], u_inv[:, 0])  # G_0 U^-1
    local = rot.quat_mul(rot.quat_mul(u[:, 1:], q[:, 1:]), u_inv[:, 1:])  # U L U^-1
    return root, local


def sim_rotations_to_smpl_pose(root_quat: np.ndarray, local_quat: np.ndarray) -> np.ndarray:
    """Inverse of :func:`smpl_pose_to_sim_rotations`: -> (T, 24, 3) SMPL-order axis-angle."""
    T = root_quat.shape[0]
    u = UPRIGHT_QUAT
    g0 = rot.quat_mul(root_quat, np.broadcast_to(u, (T, 4)))
    loc = rot.quat_mul(rot.quat_mul(rot.quat_conj(np.broadcast_to(u, local_quat.shape)), local_quat),
                       np.broadcast_to(u, local_quat.shape))
    sim = np.concatenate([g0[:, None], loc], axis=1)
    out = np.empty((T, 24, 3))
    out[:, SMPL_TO_SIM] = rot.quat_to_axis_angle(sim)
    return out


def _resample(root_pos, root_quat, local_quat, fps_in, fps_out):
    ratio = fps_in / fps_out
    if abs(ratio - round(ratio)) < 1e-6 and round(ratio) >= 1:
        s = int(round(ratio))  # integer stride, as PHC (exact for 60 / 120 Hz)
        return root_pos[::s], root_quat[::s], local_quat[::s]
    T = root_pos.shape[0]
    n_out = int(np.floor((T - 1) / fps_in * fps_out + 1e-6)) + 1
    f = np.arange(n_out) * fps_in / fps_out
    i0 = np.minimum(np.floor(f).astype(int), T - 1)
    i1 = np.minimum(i0 + 1, T - 1)
    w = f - i0
    pos = root_pos[i0] * (1 - w[:, None]) + root_pos[i1] * w[:, None]
    rq = rot.quat_slerp(root_quat[i0], root_quat[i1], w)
    lq = rot.quat_slerp(local_quat[i0], local_quat[i1], np.repeat(w[:, None], local_quat.shape[1], 1))
    return pos, rq, lq


def read_amass(path: str | os.PathLike, fps: float = 30.0) -> tuple[np.ndarray, float]:
    """Read one AMASS npz -> (qpos (T, 76) float64 at ``fps``, source frame rate).

    No ground fix or heading change here (see ``retarget.ground_qpos`` / ``canonicalize_qpos``).
    """
    path = str(path)
    try:
        data = np.load(path, allow_pickle=False)
        if not isinstance(data, np.lib.npyio.NpzFile):  # an .npy under an .npz name
            raise ValueError("not an npz archive (a single .npy array?)")
        with data:
            for key in ("poses", "trans"):
                if key not in data:
                    raise AMASSError(f"{path}: missing field {key!r} (keys: {sorted(data.keys())})")
            raw = {key: data[key] for key in ("poses", "trans")}
            for key, array in raw.items():  # complex would drop its imaginary part; strings fail in asarray
                if array.dtype.kind not in "iuf":
                    raise AMASSError(f"{path}: field {key} must hold real numbers, got dtype {array.dtype}")
            poses = np.asarray(raw["poses"], dtype=np.float64)
            trans = np.asarray(raw["trans"], dtype=np.float64)
            fr = _framerate(data, path)
    except AMASSError:
        raise
    except (ValueError, *NPZ_READ_ERRORS) as e:  # an empty, truncated or otherwise damaged archive
        raise AMASSError(f"{path}: cannot read npz: {type(e).__name__}: {e}") from None
    if poses.ndim != 2 or poses.shape[1] < 66:
        raise AMASSError(f"{path}: field poses must be (N, >= 66), got {poses.shape}")
    if trans.shape != (poses.shape[0], 3):
        raise AMASSError(f"{path}: field trans must be ({poses.shape[0]}, 3), got {trans.shape}")
    if poses.shape[0] == 0:
        raise AMASSError(f"{path}: zero frames")
    if not (np.isfinite(poses).all() and np.isfinite(trans).all()):
        raise AMASSError(f"{path}: non-finite values in poses/trans")
    T = poses.shape[0]
    pose_aa = np.zeros((T, 24, 3))
    if poses.shape[1] == 72:
        pose_aa[:] = poses.reshape(T, 24, 3)
    else:
        pose_aa[:, :22] = poses[:, :66].reshape(T, 22, 3)
    root_quat, local_quat = smpl_pose_to_sim_rotations(pose_aa)
    root_pos = trans + SMPL_NEUTRAL_PELVIS
    root_pos, root_quat, local_quat = _resample(root_pos, root_quat, local_quat, fr, fps)
    return qpos_from_rotations(root_pos, root_quat, local_quat), fr
