"""The project's SMPL-topology humanoid and its named joint groups."""

from __future__ import annotations

import functools
import pathlib

import numpy as np

from warp_sim.model import Model

ASSET = pathlib.Path(__file__).parent / "assets" / "smpl_humanoid.xml"

# Simulation (depth-first) order of the 24 bodies, as in PHC's SMPL_MUJOCO_NAMES.
BODY_NAMES = [
    "Pelvis", "L_Hip", "L_Knee", "L_Ankle", "L_Toe", "R_Hip", "R_Knee", "R_Ankle", "R_Toe",
    "Torso", "Spine", "Chest", "Neck", "Head", "L_Thorax", "L_Shoulder", "L_Elbow", "L_Wrist",
    "L_Hand", "R_Thorax", "R_Shoulder", "R_Elbow", "R_Wrist", "R_Hand",
]
PARENTS = [-1, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 12, 11, 14, 15, 16, 17, 11, 19, 20, 21, 22]
STANDING_ROOT_HEIGHT = 0.95  # m: feet flat on z = 0 at the rest pose


@functools.lru_cache(maxsize=1)
def _load() -> Model:
    from warp_sim.mjcf import load_mjcf

    return load_mjcf(ASSET)


def smpl_humanoid() -> Model:
    """A fresh copy of the humanoid model (callers may edit it)."""
    import copy

    model = copy.deepcopy(_load())
    if model.body_name != BODY_NAMES:
        raise RuntimeError(f"{ASSET}: body order {model.body_name} differs from BODY_NAMES")
    return model


def standing_qpos(model: Model | None = None) -> np.ndarray:
    """Rest pose (T-pose) standing on z = 0, facing +X."""
    model = model or _load()
    q = model.qpos0.astype(np.float64).copy()
    q[2] = STANDING_ROOT_HEIGHT
    return q
