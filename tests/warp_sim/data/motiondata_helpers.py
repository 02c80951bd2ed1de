"""Shared helpers of the motion-data tests (importable by name: pytest puts this folder on sys.path)."""

import pathlib

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[3]
SHIPPED = REPO / "data" / "bandai-namco"
SHARED_DATA = REPO.parent / "shared" / "data"


def numpy_fk(model, qpos):
    """Independent FK of our hinge convention (R_local = Rx Ry Rz), numpy, for cross-checks."""
    from warp_sim.data import rotations as rot

    qpos = np.asarray(qpos, dtype=np.float64)
    T = qpos.shape[0]
    nb = model.nbody
    pos = np.zeros((T, nb, 3))
    quat = np.zeros((T, nb, 4))
    pos[:, 0] = qpos[:, :3]
    quat[:, 0] = rot.quat_normalize(qpos[:, 3:7])
    for b in range(1, nb):
        p = model.body_parent[b]
        a = qpos[:, 7 + 3 * (b - 1): 7 + 3 * b]
        local = rot.quat_mul(rot.quat_from_axis("x", a[:, 0]),
                             rot.quat_mul(rot.quat_from_axis("y", a[:, 1]), rot.quat_from_axis("z", a[:, 2])))
        pos[:, b] = pos[:, p] + rot.quat_rotate(quat[:, p], np.broadcast_to(model.body_offset_pos[b], (T, 3)))
        quat[:, b] = rot.quat_mul(rot.quat_mul(quat[:, p], np.broadcast_to(model.body_offset_quat[b], (T, 4))), local)
    return pos, quat
