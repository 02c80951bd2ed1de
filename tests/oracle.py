"""MuJoCo as the oracle: build our Model straight from a compiled mjModel (so that kernel tests
do not depend on our MJCF loader) and compare states."""

from __future__ import annotations

import pathlib

import mujoco
import numpy as np

from warp_sim.model import ACT_MOTOR, ACT_POSITION, JOINT_BALL, JOINT_FREE, Model


TESTS = pathlib.Path(__file__).resolve().parent
ASSETS = TESTS / "assets"
HUMANOID_XML = TESTS.parent / "warp_sim" / "assets" / "smpl_humanoid.xml"


def load_ours(path) -> Model:
    from warp_sim.mjcf import load_mjcf

    return load_mjcf(path)


def oracle_models(path, disable_contacts=True):
    """(mujoco.MjModel, our Model) built from one MJCF file: the one-line oracle fixture."""
    mj = mujoco.MjModel.from_xml_path(str(path))
    if disable_contacts:
        mj.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    return mj, load_ours(path)


def wxyz_to_xyzw(q):
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def xyzw_to_wxyz(q):
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def qpos_mj_to_ours(mj: mujoco.MjModel, qpos_mj):
    """MuJoCo qpos (wxyz quaternions) -> ours (xyzw)."""
    q = np.array(qpos_mj, dtype=np.float64, copy=True)
    for j in range(mj.njnt):
        a = mj.jnt_qposadr[j]
        if mj.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
            q[..., a + 3:a + 7] = wxyz_to_xyzw(q[..., a + 3:a + 7])
        elif mj.jnt_type[j] == mujoco.mjtJoint.mjJNT_BALL:
            q[..., a:a + 4] = wxyz_to_xyzw(q[..., a:a + 4])
    return q


def qpos_ours_to_mj(mj: mujoco.MjModel, qpos):
    q = np.array(qpos, dtype=np.float64, copy=True)
    for j in range(mj.njnt):
        a = mj.jnt_qposadr[j]
        if mj.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
            q[..., a + 3:a + 7] = xyzw_to_wxyz(q[..., a + 3:a + 7])
        elif mj.jnt_type[j] == mujoco.mjtJoint.mjJNT_BALL:
            q[..., a:a + 4] = xyzw_to_wxyz(q[..., a:a + 4])
    return q


def model_from_mujoco(mj: mujoco.MjModel, name: str = "mujoco") -> Model:
    nb = mj.nbody - 1
    names = lambda objtype, n: [mujoco.mj_id2name(mj, objtype, i) or f"_{i}" for i in range(n)]  # noqa: E731
    body_jnt_adr = np.where(mj.body_jntnum[1:] > 0, mj.body_jntadr[1:], mj.njnt).astype(np.int32)
    nu = mj.nu
    act_type = np.zeros(nu, np.int32)
    for a in range(nu):
        # position actuators: gain = kp, bias = (0, -kp, -kv)
        act_type[a] = ACT_POSITION if mj.actuator_biastype[a] == mujoco.mjtBias.mjBIAS_AFFINE else ACT_MOTOR
    return Model(
        name=name, source=name,
        timestep=float(mj.opt.timestep), gravity=np.array(mj.opt.gravity, np.float64),
        body_name=names(mujoco.mjtObj.mjOBJ_BODY, mj.nbody)[1:],
        body_parent=(mj.body_parentid[1:] - 1).astype(np.int32),
        body_offset_pos=mj.body_pos[1:].copy(), body_offset_quat=wxyz_to_xyzw(mj.body_quat[1:]),
        body_mass=mj.body_mass[1:].copy(), body_ipos=mj.body_ipos[1:].copy(),
        body_iquat=wxyz_to_xyzw(mj.body_iquat[1:]), body_inertia=mj.body_inertia[1:].copy(),
        body_jnt_adr=body_jnt_adr, body_jnt_num=mj.body_jntnum[1:].astype(np.int32),
        body_dof_adr=np.where(mj.body_dofnum[1:] > 0, mj.body_dofadr[1:], 0).astype(np.int32),
        body_dof_num=mj.body_dofnum[1:].astype(np.int32),
        jnt_name=names(mujoco.mjtObj.mjOBJ_JOINT, mj.njnt),
        jnt_type=mj.jnt_type.astype(np.int32), jnt_body=(mj.jnt_bodyid - 1).astype(np.int32),
        jnt_qpos_adr=mj.jnt_qposadr.astype(np.int32), jnt_dof_adr=mj.jnt_dofadr.astype(np.int32),
        jnt_pos=mj.jnt_pos.copy(), jnt_axis=mj.jnt_axis.copy(),
        jnt_limited=mj.jnt_limited.astype(bool), jnt_range=mj.jnt_range.copy(),
        jnt_stiffness=mj.jnt_stiffness.copy(),
        jnt_springref=np.array([mj.qpos_spring[mj.jnt_qposadr[j]] for j in range(mj.njnt)]),
        dof_jnt=mj.dof_jntid.astype(np.int32), dof_body=(mj.dof_bodyid - 1).astype(np.int32),
        dof_damping=mj.dof_damping.copy(), dof_armature=mj.dof_armature.copy(),
        qpos0=qpos_mj_to_ours(mj, mj.qpos0),
        geom_name=names(mujoco.mjtObj.mjOBJ_GEOM, mj.ngeom),
        geom_type=mj.geom_type.astype(np.int32), geom_body=(mj.geom_bodyid - 1).astype(np.int32),
        geom_pos=mj.geom_pos.copy(), geom_quat=wxyz_to_xyzw(mj.geom_quat),
        geom_size=mj.geom_size.copy(), geom_friction=mj.geom_friction.copy(),
        geom_contype=mj.geom_contype.astype(np.int32), geom_conaffinity=mj.geom_conaffinity.astype(np.int32),
        geom_rgba=mj.geom_rgba.copy(),
        actuator_name=names(mujoco.mjtObj.mjOBJ_ACTUATOR, nu), actuator_type=act_type,
        actuator_dof=np.array([mj.jnt_dofadr[mj.actuator_trnid[a, 0]] for a in range(nu)], np.int32),
        actuator_gear=mj.actuator_gear[:, 0].copy(),
        actuator_ctrllimited=mj.actuator_ctrllimited.astype(bool), actuator_ctrlrange=mj.actuator_ctrlrange.copy(),
        actuator_forcelimited=mj.actuator_forcelimited.astype(bool), actuator_forcerange=mj.actuator_forcerange.copy(),
        actuator_kp=mj.actuator_gainprm[:, 0].copy(),
        actuator_kv=np.where(act_type == ACT_POSITION, -mj.actuator_biasprm[:, 2], 0.0),
    )


def random_state(mj: mujoco.MjModel, rng: np.random.Generator, angle_scale=0.6, vel_scale=1.0,
                 root_height=2.0):
    """A random MuJoCo qpos/qvel away from contacts: hinges within +-angle_scale rad, random
    ball/free orientations, root lifted to root_height."""
    qpos = mj.qpos0.copy()
    for j in range(mj.njnt):
        a = mj.jnt_qposadr[j]
        t = mj.jnt_type[j]
        if t == JOINT_FREE:
            qpos[a:a + 3] = [rng.uniform(-1, 1), rng.uniform(-1, 1), root_height]
            q = rng.normal(size=4)
            qpos[a + 3:a + 7] = q / np.linalg.norm(q)
        elif t == JOINT_BALL:
            q = np.array([1.0, 0, 0, 0]) + angle_scale * rng.normal(size=4) * [0, 1, 1, 1]
            qpos[a:a + 4] = q / np.linalg.norm(q)
        else:
            qpos[a] = rng.uniform(-angle_scale, angle_scale)
    qvel = vel_scale * rng.normal(size=mj.nv)
    return qpos, qvel
