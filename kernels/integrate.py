"""Semi-implicit Euler integration with unit quaternions, and the divergence guard."""

import warp as wp

from kernels.layout import JOINT_BALL, JOINT_FREE
from kernels.spatial import quat_exp_step
from kernels.types import ModelArrays, StateArrays

wp.set_module_options({"enable_backward": False})  # forward simulation only: halves compile time


@wp.func
def integrate_world(m: ModelArrays, s: StateArrays, w: int, dt: float):
    """qvel += dt * qacc, then qpos += dt * qvel (quaternions through the exponential map).
    Reads s.qacc; writes s.qvel, s.qpos.
    """
    for d in range(m.nv):
        s.qvel[w, d] = s.qvel[w, d] + dt * s.qacc[w, d]
    for j in range(m.njnt):
        t = m.jnt_type[j]
        qa = m.jnt_qpos_adr[j]
        da = m.jnt_dof_adr[j]
        if t == JOINT_FREE:
            for k in range(3):
                s.qpos[w, qa + k] = s.qpos[w, qa + k] + dt * s.qvel[w, da + k]
            q = wp.quat(s.qpos[w, qa + 3], s.qpos[w, qa + 4], s.qpos[w, qa + 5], s.qpos[w, qa + 6])
            omega = wp.vec3(s.qvel[w, da + 3], s.qvel[w, da + 4], s.qvel[w, da + 5])
            q = quat_exp_step(wp.normalize(q), omega, dt)
            for k in range(4):
                s.qpos[w, qa + 3 + k] = q[k]
        elif t == JOINT_BALL:
            q = wp.quat(s.qpos[w, qa], s.qpos[w, qa + 1], s.qpos[w, qa + 2], s.qpos[w, qa + 3])
            omega = wp.vec3(s.qvel[w, da], s.qvel[w, da + 1], s.qvel[w, da + 2])
            q = quat_exp_step(wp.normalize(q), omega, dt)
            for k in range(4):
                s.qpos[w, qa + k] = q[k]
        else:
            s.qpos[w, qa] = s.qpos[w, qa] + dt * s.qvel[w, da]


@wp.func
def check_world(m: ModelArrays, s: StateArrays, w: int, max_speed: float) -> int:
    """1 if any qpos/qvel is non-finite or any |qvel| exceeds max_speed.
    Reads s.qpos, s.qvel; writes nothing.
    """
    bad = int(0)
    for i in range(m.nq):
        if not wp.isfinite(s.qpos[w, i]):
            bad = 1
    for d in range(m.nv):
        v = s.qvel[w, d]
        if not wp.isfinite(v):
            bad = 1
        elif wp.abs(v) > max_speed:
            bad = 1
    return bad


@wp.func
def park_world(m: ModelArrays, s: StateArrays, w: int):
    """Put a diverged world at the model's default state so that no NaN leaves it; it stays
    flagged (and frozen) until ``Simulator.reset`` restarts it.
    Reads the model's qpos0; writes s.qpos, s.qvel, s.qacc, s.qfrc_actuator.
    """
    for i in range(m.nq):
        s.qpos[w, i] = m.qpos0[i]
    for d in range(m.nv):
        s.qvel[w, d] = 0.0
        s.qacc[w, d] = 0.0
        s.qfrc_actuator[w, d] = 0.0
