"""Editing a Model in code: add free rigid objects (strike targets, obstacles) to any model.

Each object is a new root body with a free joint and one geom; it is simulated in the same
step and the same articulated-body solve as the humanoid (a second tree), and its state is in
the simulator's ``qpos`` / ``qvel`` / ``body_pos`` views at its own indices.
"""

from __future__ import annotations

import copy

import numpy as np

from warp_sim.model import GEOM_BOX, GEOM_CAPSULE, GEOM_SPHERE, JOINT_FREE, Model

_GEOMS = {"sphere": GEOM_SPHERE, "capsule": GEOM_CAPSULE, "box": GEOM_BOX}


def solid_inertia(geom: str, size, mass: float) -> np.ndarray:
    """Principal moments (about the COM, geom axes) of a uniform solid; size as in model.py."""
    size = np.asarray(size, dtype=np.float64)
    if geom == "sphere":
        r = size[0]
        return np.full(3, 0.4 * mass * r * r)
    if geom == "box":
        x, y, z = size
        return mass / 3.0 * np.array([y * y + z * z, x * x + z * z, x * x + y * y])
    if geom == "capsule":
        r, h = size[0], size[1]  # radius, half length of the cylinder
        v_cyl = np.pi * r * r * 2.0 * h
        v_sph = 4.0 / 3.0 * np.pi * r ** 3
        m_cyl = mass * v_cyl / (v_cyl + v_sph)
        m_hemi = 0.5 * mass * v_sph / (v_cyl + v_sph)
        iz = 0.5 * m_cyl * r * r + 2.0 * 0.4 * m_hemi * r * r
        # each hemisphere: 83/320 m r^2 about its own COM, which sits 3r/8 beyond the cylinder end
        ix = m_cyl * (3.0 * r * r + 4.0 * h * h) / 12.0 + 2.0 * m_hemi * (83.0 / 320.0 * r * r + (h + 3.0 * r / 8.0) ** 2)
        return np.array([ix, ix, iz])
    raise ValueError(f"unsupported object geom {geom!r}; use one of {sorted(_GEOMS)}")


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

    def app(field, value):
        setattr(m, field, np.concatenate([getattr(m, field), np.asarray(value)[None]]))

    m.body_name = m.body_name + [name]
    app("body_parent", np.int32(-1))
    app("body_pos", np.asarray(pos, dtype=np.float64))
    app("body_quat", quat)
    app("body_mass", mass)
    app("body_ipos", np.zeros(3))
    app("body_iquat", np.array([0.0, 0.0, 0.0, 1.0]))
    app("body_inertia", inertia)
    app("body_jnt_adr", np.int32(j))
    app("body_jnt_num", np.int32(1))
    app("body_dof_adr", np.int32(d))
    app("body_dof_num", np.int32(6))
    m.jnt_name = m.jnt_name + [name]
    app("jnt_type", np.int32(JOINT_FREE))
    app("jnt_body", np.int32(b))
    app("jnt_qpos_adr", np.int32(q))
    app("jnt_dof_adr", np.int32(d))
    app("jnt_pos", np.zeros(3))
    app("jnt_axis", np.array([0.0, 0.0, 1.0]))
    app("jnt_limited", False)
    app("jnt_range", np.zeros(2))
    app("jnt_stiffness", 0.0)
    app("jnt_springref", 0.0)
    for _ in range(6):
        app("dof_jnt", np.int32(j))
        app("dof_body", np.int32(b))
        app("dof_damping", 0.0)
        app("dof_armature", 0.0)
    m.qpos0 = np.concatenate([m.qpos0, np.asarray(pos, dtype=np.float64), quat])
    m.geom_name = m.geom_name + [name]
    app("geom_type", np.int32(_GEOMS[geom]))
    app("geom_body", np.int32(b))
    app("geom_pos", np.zeros(3))
    app("geom_quat", np.array([0.0, 0.0, 0.0, 1.0]))
    app("geom_size", size3)
    app("geom_friction", np.array([friction, 0.005, 0.0001]))
    app("geom_contype", np.int32(1))
    app("geom_conaffinity", np.int32(1))
    app("geom_rgba", np.asarray(rgba, dtype=np.float64))
    m.validate()
    return m
