"""Forward kinematics, body velocities and motion subspaces for one world (``@wp.func``), and
the kernel that runs them over all worlds.

Joint chaining follows MuJoCo exactly: inside a body, each joint's axis and anchor are taken in
the body frame as rotated by the joints before it; a free joint sets the body pose directly.
"""

import warp as wp

from kernels.layout import JOINT_BALL, JOINT_FREE, JOINT_HINGE, JOINT_SLIDE
from kernels.spatial import motion_cross, point_velocity
from kernels.types import ModelArrays, StateArrays

wp.set_module_options({"enable_backward": False})  # forward simulation only: halves compile time



@wp.func
def qpos_quat(qpos: wp.array2d(dtype=float), w: int, adr: int) -> wp.quat:
    """The normalized quaternion stored at qpos[w, adr:adr + 4] (reads only qpos)."""
    return wp.normalize(wp.quat(qpos[w, adr], qpos[w, adr + 1], qpos[w, adr + 2], qpos[w, adr + 3]))


@wp.func
def dof_is_translation(m: ModelArrays, dof: int) -> int:
    """1 if dof is a slide dof or a free joint's translation (reads the model only)."""
    j = m.dof_jnt[dof]
    t = m.jnt_type[j]
    if t == JOINT_SLIDE:
        return 1
    if t == JOINT_FREE and dof - m.jnt_dof_adr[j] < 3:
        return 1
    return 0


@wp.func
def fk_world(m: ModelArrays, s: StateArrays, w: int):
    """Body poses, COMs and the dof motion subspaces (about the root origin) of world w.
    Reads s.qpos; writes s.body_pos, s.body_quat, s.body_com (public) and s.dof_motion (scratch).
    """
    for b in range(m.nbody):
        parent = m.body_parent[b]
        pos = m.body_offset_pos[b]
        rot = m.body_offset_quat[b]
        if parent >= 0:
            ppos = s.body_pos[w, parent]
            prot = s.body_quat[w, parent]
            pos = ppos + wp.quat_rotate(prot, pos)
            rot = prot * rot
        j0 = m.body_jnt_adr[b]
        for j in range(j0, j0 + m.body_jnt_num[b]):
            t = m.jnt_type[j]
            qa = m.jnt_qpos_adr[j]
            da = m.jnt_dof_adr[j]
            if t == JOINT_FREE:
                pos = wp.vec3(s.qpos[w, qa], s.qpos[w, qa + 1], s.qpos[w, qa + 2])
                rot = qpos_quat(s.qpos, w, qa + 3)
                # translations along world axes; rotations about the body's own axes through
                # its origin. Rotational dofs hold (axis, anchor) until the reference is known.
                s.dof_motion[da + 0, w] = wp.spatial_vector(wp.vec3(0.0), wp.vec3(1.0, 0.0, 0.0))
                s.dof_motion[da + 1, w] = wp.spatial_vector(wp.vec3(0.0), wp.vec3(0.0, 1.0, 0.0))
                s.dof_motion[da + 2, w] = wp.spatial_vector(wp.vec3(0.0), wp.vec3(0.0, 0.0, 1.0))
                s.dof_motion[da + 3, w] = wp.spatial_vector(wp.quat_rotate(rot, wp.vec3(1.0, 0.0, 0.0)), pos)
                s.dof_motion[da + 4, w] = wp.spatial_vector(wp.quat_rotate(rot, wp.vec3(0.0, 1.0, 0.0)), pos)
                s.dof_motion[da + 5, w] = wp.spatial_vector(wp.quat_rotate(rot, wp.vec3(0.0, 0.0, 1.0)), pos)
            else:
                axis_world = wp.quat_rotate(rot, m.jnt_axis[j])
                anchor = pos + wp.quat_rotate(rot, m.jnt_pos[j])
                if t == JOINT_HINGE:
                    rot = rot * wp.quat_from_axis_angle(m.jnt_axis[j], s.qpos[w, qa])
                    pos = anchor - wp.quat_rotate(rot, m.jnt_pos[j])
                    s.dof_motion[da, w] = wp.spatial_vector(axis_world, anchor)
                elif t == JOINT_SLIDE:
                    pos = pos + axis_world * s.qpos[w, qa]
                    s.dof_motion[da, w] = wp.spatial_vector(wp.vec3(0.0), axis_world)
                else:  # ball: dofs about the axes of the frame after its rotation
                    rot = rot * qpos_quat(s.qpos, w, qa)
                    pos = anchor - wp.quat_rotate(rot, m.jnt_pos[j])
                    s.dof_motion[da + 0, w] = wp.spatial_vector(wp.quat_rotate(rot, wp.vec3(1.0, 0.0, 0.0)), anchor)
                    s.dof_motion[da + 1, w] = wp.spatial_vector(wp.quat_rotate(rot, wp.vec3(0.0, 1.0, 0.0)), anchor)
                    s.dof_motion[da + 2, w] = wp.spatial_vector(wp.quat_rotate(rot, wp.vec3(0.0, 0.0, 1.0)), anchor)
        s.body_pos[w, b] = pos
        s.body_quat[w, b] = rot
        s.body_com[w, b] = pos + wp.quat_rotate(rot, m.body_ipos[b])

    # rotational motion subspace about the reference point o: S = (a, (anchor - o) x a)
    origin = s.body_pos[w, 0]
    for d in range(m.nv):
        if dof_is_translation(m, d) == 0:
            sm = s.dof_motion[d, w]
            a = wp.spatial_top(sm)
            r = wp.spatial_bottom(sm) - origin
            s.dof_motion[d, w] = wp.spatial_vector(a, wp.cross(r, a))


@wp.func
def velocity_world(m: ModelArrays, s: StateArrays, w: int):
    """Body spatial velocities, the velocity-product accelerations c of every dof, and the
    world-frame body velocities. Needs fk_world first.
    Reads s.qvel, s.body_pos, s.dof_motion; writes s.body_lin_vel, s.body_ang_vel (public), s.body_vel, s.dof_bias_acc (scratch).
    """
    origin = s.body_pos[w, 0]
    for b in range(m.nbody):
        parent = m.body_parent[b]
        v = wp.spatial_vector()
        if parent >= 0:
            v = s.body_vel[parent, w]
        j0 = m.body_jnt_adr[b]
        for j in range(j0, j0 + m.body_jnt_num[b]):
            da = m.jnt_dof_adr[j]
            t = m.jnt_type[j]
            if t == JOINT_FREE:
                # translation group first, then the rotation group on top of it
                v_before = v
                for k in range(3):
                    sq = s.dof_motion[da + k, w] * s.qvel[w, da + k]
                    s.dof_bias_acc[da + k, w] = motion_cross(v_before, sq)
                    v = v + sq
                v_before = v
                for k in range(3, 6):
                    sq = s.dof_motion[da + k, w] * s.qvel[w, da + k]
                    s.dof_bias_acc[da + k, w] = motion_cross(v_before, sq)
                    v = v + sq
            else:
                n = 1
                if t == JOINT_BALL:
                    n = 3
                v_before = v
                for k in range(n):
                    sq = s.dof_motion[da + k, w] * s.qvel[w, da + k]
                    s.dof_bias_acc[da + k, w] = motion_cross(v_before, sq)
                    v = v + sq
        s.body_vel[b, w] = v
        s.body_ang_vel[w, b] = wp.spatial_top(v)
        s.body_lin_vel[w, b] = point_velocity(v, s.body_pos[w, b] - origin)


@wp.kernel
def kinematics_kernel(m: ModelArrays, s: StateArrays):
    """Positions and velocities of every body of every world (no dynamics)."""
    w = wp.tid()
    fk_world(m, s, w)
    velocity_world(m, s, w)


@wp.kernel
def fk_batch_kernel(
    m: ModelArrays,
    s: StateArrays,
):
    """Body poses only, for motion-library preprocessing (``warp_sim.forward_kinematics``)."""
    w = wp.tid()
    fk_world(m, s, w)
