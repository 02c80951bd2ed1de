"""Editing a Model in code: add free rigid objects (strike targets, obstacles) to any model.

Each object is a new root body with a free joint and one geom; it is simulated in the same
step and the same articulated-body solve as the humanoid (a second tree), and its state is in
the simulator's ``qpos`` / ``qvel`` / ``body_pos`` views at its own indices.
"""

from __future__ import annotations

import copy

import numpy as np

from warp_sim.inertia import geom_inertia
from warp_sim.model import GEOM_BOX, GEOM_CAPSULE, GEOM_SPHERE, JOINT_FREE, Model, append_rows

_GEOMS = {"sphere": GEOM_SPHERE, "capsule": GEOM_CAPSULE, "box": GEOM_BOX}


def solid_inertia(geom: str, size, mass: float) -> np.ndarray:
    """Principal moments (about the COM, geom axes) of a uniform solid; size as in model.py."""
    if geom not in _GEOMS:
        raise ValueError(f"unsupported object geom {geom!r}; use one of {sorted(_GEOMS)}")
    return geom_inertia(_GEOMS[geom], np.asarray(size, dtype=np.float64), mass)


def add_free_body(model: Model, name: str, geom: str, size, mass: float, pos,
                  quat=(0.0, 0.0, 0.0, 1.0), friction: float = 1.0,
                  rgba=(0.9, 0.8, 0.2, 1.0)) -> Model:
    """A copy of ``model`` with one more free rigid body (appended last, so existing body,
    joint, dof and qpos indices are unchanged)."""
    if name in model.body_name:
        raise ValueError(f"{model.source}: a body named {name!r} exists already")
    if not mass > 0:
        raise ValueError(f"object {name!r}: mass must be > 0, got {mass}")
    size3 = np.zeros(3)
    sz = np.atleast_1d(np.asarray(size, dtype=np.float64))
    size3[:len(sz)] = sz
    inertia = solid_inertia(geom, size3, mass)
    m = copy.deepcopy(model)
    b, j, d, q = m.nbody, m.njnt, m.nv, m.nq
    quat = np.asarray(quat, dtype=np.float64) / np.linalg.norm(quat)

    # every field indexed by the new body / joint / dofs / geom gets one element: the values
    # named here, the MODEL_FIELDS default for the rest
    append_rows(m, "nbody", 1, body_name=name, body_parent=-1, body_offset_pos=pos, body_offset_quat=quat,
                body_mass=mass, body_ipos=np.zeros(3), body_iquat=(0.0, 0.0, 0.0, 1.0), body_inertia=inertia,
                body_jnt_adr=j, body_jnt_num=1, body_dof_adr=d, body_dof_num=6)
    append_rows(m, "njnt", 1, jnt_name=name, jnt_type=JOINT_FREE, jnt_body=b, jnt_qpos_adr=q, jnt_dof_adr=d,
                jnt_axis=(0.0, 0.0, 1.0))
    append_rows(m, "nv", 6, dof_jnt=j, dof_body=b)
    m.qpos0 = np.concatenate([m.qpos0, np.asarray(pos, dtype=np.float64), quat])
    append_rows(m, "ngeom", 1, geom_name=name, geom_type=_GEOMS[geom], geom_body=b,
                geom_quat=(0.0, 0.0, 0.0, 1.0), geom_size=size3, geom_friction=(friction, 0.005, 0.0001),
                geom_rgba=rgba)
    m.validate()
    return m
