"""Forward dynamics of one world with the articulated-body algorithm (``@wp.func``).

Every dof is treated as a scalar joint; the dofs of one body are chained through massless
intermediate links, which is exact for multi-dof joints (ball, free, several hinges) and keeps
every pivot a scalar. Cost is O(nv) per world with 6x6 articulated inertias.

Generalized forces per dof (``assemble_forces``):

* explicit mode (``implicit == 0``, as MuJoCo's ``mj_forward``): passive stiffness/damping,
  actuator forces clamped to their forcerange, user forces;
* implicit mode (the physics step): joint damping, stiffness, limit springs and position (PD)
  actuators are evaluated at the end of the step, tau = -K (q + dt qdot + dt^2 qacc - r)
  - B (qdot + dt qacc), so dt*B + dt^2*K is added to the pivot D of the dof ("stable PD").
  An actuator whose implicit torque would exceed its forcerange is re-solved with the clamped
  torque applied explicitly (``kernels.step.solve_substep``).
"""

import warp as wp

from kernels.layout import ACT_MOTOR, ACT_POSITION, JOINT_BALL, JOINT_FREE, JOINT_HINGE, JOINT_SLIDE
from kernels.spatial import force_cross, rotated_inertia, spatial_inertia
from kernels.types import ModelArrays, StateArrays

wp.set_module_options({"enable_backward": False})  # forward simulation only: halves compile time


@wp.func
def clamp_range(x: float, limited: int, r: wp.vec2) -> float:
    """x clamped to r where limited != 0 (pure)."""
    if limited != 0:
        return wp.clamp(x, r[0], r[1])
    return x


@wp.func
def passive_dof_force(m: ModelArrays, s: StateArrays, w: int, d: int, dt: float, implicit: int):
    """dof_tau and dof_implicit of dof d before the actuators: applied force, damping,
    stiffness and limit springs (assemble_forces, one dof).
    Reads s.qpos, s.qvel, s.qfrc_applied; writes s.dof_tau, s.dof_implicit (scratch), s.qfrc_actuator = 0.
    """
    qd = s.qvel[w, d]
    b = m.dof_damping[d]
    tau = s.qfrc_applied[w, d] - b * qd
    dadd = float(0.0)
    if implicit != 0:
        dadd = dt * b
    j = m.dof_jnt[d]
    t = m.jnt_type[j]
    if t == JOINT_HINGE or t == JOINT_SLIDE:
        q = s.qpos[w, m.jnt_qpos_adr[j]]
        k = m.jnt_stiffness[j]
        if implicit != 0:
            tau = tau - k * (q + dt * qd - m.jnt_springref[j])
            dadd = dadd + dt * dt * k
        else:
            tau = tau - k * (q - m.jnt_springref[j])
        kl = m.dof_limit_stiffness[d]
        if kl > 0.0:
            lo = m.jnt_range[j][0]
            hi = m.jnt_range[j][1]
            bound = float(0.0)
            active = int(0)
            if q < lo:
                bound = lo
                active = 1
            if q > hi:
                bound = hi
                active = 1
            if active != 0:
                bl = m.dof_limit_damping[d]
                if implicit != 0:
                    tau = tau - kl * (q + dt * qd - bound) - bl * qd
                    dadd = dadd + dt * dt * kl + dt * bl
                else:
                    tau = tau - kl * (q - bound) - bl * qd
    s.dof_tau[d, w] = tau
    s.dof_implicit[d, w] = dadd
    s.qfrc_actuator[w, d] = 0.0


@wp.func
def add_actuator_force(m: ModelArrays, s: StateArrays, w: int, a: int, dt: float, implicit: int):
    """Actuator a's force added to its dof's dof_tau (and, implicit PD, dof_implicit), after
    passive_dof_force of that dof (assemble_forces, one actuator).
    Reads s.qpos, s.qvel, s.ctrl, s.dof_saturated; adds into s.dof_tau, s.dof_implicit, s.qfrc_actuator (explicit mode).
    """
    d = m.actuator_dof[a]
    g = m.actuator_gear[a]
    ctrl = clamp_range(s.ctrl[w, a], m.actuator_ctrllimited[a], m.actuator_ctrlrange[a])
    q = s.qpos[w, m.jnt_qpos_adr[m.dof_jnt[d]]]
    qd = s.qvel[w, d]
    force = float(0.0)
    if m.actuator_type[a] == ACT_MOTOR:
        force = clamp_range(ctrl, m.actuator_forcelimited[a], m.actuator_forcerange[a])
        s.dof_tau[d, w] = s.dof_tau[d, w] + g * force
        s.qfrc_actuator[w, d] = s.qfrc_actuator[w, d] + g * force
    else:
        kp = m.actuator_kp[a]
        kv = m.actuator_kv[a]
        sat = s.dof_saturated[d, w]
        if implicit != 0 and sat == 0:
            force = kp * (ctrl - g * (q + dt * qd)) - kv * g * qd
            s.dof_tau[d, w] = s.dof_tau[d, w] + g * force
            s.dof_implicit[d, w] = s.dof_implicit[d, w] + g * g * (dt * dt * kp + dt * kv)
        else:
            if implicit != 0:
                r = m.actuator_forcerange[a]
                force = r[0]
                if sat > 0:
                    force = r[1]
            else:
                force = kp * (ctrl - g * q) - kv * g * qd
                force = clamp_range(force, m.actuator_forcelimited[a], m.actuator_forcerange[a])
            s.dof_tau[d, w] = s.dof_tau[d, w] + g * force
            if implicit == 0:  # implicit mode records after the solve
                s.qfrc_actuator[w, d] = s.qfrc_actuator[w, d] + g * force


@wp.func
def assemble_forces(m: ModelArrays, s: StateArrays, w: int, dt: float, implicit: int):
    """dof_tau and dof_implicit of world w for the current state.
    Reads s.qpos, s.qvel, s.ctrl, s.qfrc_applied, s.dof_saturated; writes s.dof_tau, s.dof_implicit (scratch), s.qfrc_actuator (explicit mode).
    """
    for d in range(m.nv):
        passive_dof_force(m, s, w, d, dt, implicit)
    for a in range(m.nu):
        add_actuator_force(m, s, w, a, dt, implicit)


@wp.func
def body_inertia_and_bias(m: ModelArrays, s: StateArrays, w: int, b: int, origin: wp.vec3):
    """body_inertias_and_bias of body b (origin: the root body's position)."""
    com = s.body_com[w, b] - origin
    inertia_com = rotated_inertia(s.body_quat[w, b] * m.body_iquat[b], m.body_inertia[b])
    inertia = spatial_inertia(m.body_mass[b], com, inertia_com)
    v = s.body_vel[b, w]
    f = s.body_f_ext[w, b]
    f_force = wp.spatial_bottom(f)
    f_origin = wp.spatial_vector(wp.spatial_top(f) + wp.cross(com, f_force), f_force)
    s.body_IA[b, w] = inertia
    s.body_pA[b, w] = force_cross(v, inertia * v) - f_origin


@wp.func
def body_inertias_and_bias(m: ModelArrays, s: StateArrays, w: int):
    """Spatial inertia and bias force v x* I v - f_ext of every body about the reference point.
    Reads s.body_pos, s.body_quat, s.body_com, s.body_vel, s.body_f_ext; writes s.body_IA, s.body_pA (scratch).
    """
    origin = s.body_pos[w, 0]
    for b in range(m.nbody):
        body_inertia_and_bias(m, s, w, b, origin)


@wp.func
def aba_body_backward(m: ModelArrays, s: StateArrays, w: int, b: int, ia: wp.spatial_matrix,
                      pa: wp.spatial_vector):
    """The backward pass of aba_solve through body b's dofs, tip to base: from its articulated
    inertia and bias with its children's shares (ia, pa) to the shares it passes to its parent.
    Writes s.dof_U, s.dof_D, s.dof_u of its dofs (scratch)."""
    d0 = m.body_dof_adr[b]
    for d in range(d0 + m.body_dof_num[b] - 1, d0 - 1, -1):
        sm = s.dof_motion[d, w]
        u_vec = ia * sm
        dd = wp.dot(sm, u_vec) + m.dof_armature[d] + s.dof_implicit[d, w]
        u = s.dof_tau[d, w] - wp.dot(sm, pa)
        s.dof_U[d, w] = u_vec
        s.dof_D[d, w] = dd
        s.dof_u[d, w] = u
        ia = ia - wp.outer(u_vec, u_vec) / dd
        pa = pa + ia * s.dof_bias_acc[d, w] + u_vec * (u / dd)
    return ia, pa


@wp.func
def aba_body_forward(m: ModelArrays, s: StateArrays, w: int, b: int, a: wp.spatial_vector) -> wp.spatial_vector:
    """The forward pass of aba_solve through body b's dofs: from its parent's acceleration a to
    its own. Writes s.qacc of its dofs."""
    d0 = m.body_dof_adr[b]
    for d in range(d0, d0 + m.body_dof_num[b]):
        a = a + s.dof_bias_acc[d, w]
        qdd = (s.dof_u[d, w] - wp.dot(s.dof_U[d, w], a)) / s.dof_D[d, w]
        s.qacc[w, d] = qdd
        a = a + s.dof_motion[d, w] * qdd
    return a


@wp.func
def aba_solve(m: ModelArrays, s: StateArrays, w: int):
    """qacc of world w from dof_tau / dof_implicit. Needs kinematics, velocities and
    body_inertias_and_bias. Overwrites the articulated inertias (call the bias step again
    before a second solve).
    Reads s.dof_motion, s.dof_bias_acc, s.dof_tau, s.dof_implicit, s.body_IA, s.body_pA; writes s.qacc (public), s.dof_U, s.dof_D, s.dof_u, s.body_acc (scratch).
    """
    # backward pass: articulated inertias, tip to root. Bodies are in depth-first order, so a
    # body's parent is very often the next body processed (b - 1): its share is then carried
    # in registers instead of being added to the parent's inertia in memory.
    carry_ia = wp.spatial_matrix()
    carry_pa = wp.spatial_vector()
    carry_to = int(-1)
    for b in range(m.nbody - 1, -1, -1):
        ia = s.body_IA[b, w]
        pa = s.body_pA[b, w]
        if carry_to == b:
            ia = ia + carry_ia
            pa = pa + carry_pa
        ia, pa = aba_body_backward(m, s, w, b, ia, pa)
        parent = m.body_parent[b]
        carry_to = -1
        if parent == b - 1:
            carry_ia = ia
            carry_pa = pa
            carry_to = parent
        elif parent >= 0:
            s.body_IA[parent, w] = s.body_IA[parent, w] + ia
            s.body_pA[parent, w] = s.body_pA[parent, w] + pa

    # forward pass: accelerations, root to tip; gravity enters as a base acceleration -g
    a_base = wp.spatial_vector(wp.vec3(0.0), -m.gravity)
    a_prev = a_base
    for b in range(m.nbody):
        parent = m.body_parent[b]
        a = a_base
        if parent >= 0:
            if parent == b - 1:
                a = a_prev  # the previous body's acceleration is still in registers
            else:
                a = s.body_acc[parent, w]
        a = aba_body_forward(m, s, w, b, a)
        s.body_acc[b, w] = a
        a_prev = a


@wp.func
def body_accelerations_from_qacc(m: ModelArrays, s: StateArrays, w: int):
    """Body spatial accelerations (with the -g base offset, as aba_solve leaves them) of the
    qacc in s.qacc for the current kinematics: the forward pass of aba_solve with known qacc.
    The contact model predicts the step's friction from them (the previous step's qacc).
    Reads s.qacc, s.dof_motion, s.dof_bias_acc; writes s.body_acc (scratch).
    """
    a_base = wp.spatial_vector(wp.vec3(0.0), -m.gravity)
    for b in range(m.nbody):
        parent = m.body_parent[b]
        a = a_base
        if parent >= 0:
            a = s.body_acc[parent, w]
        d0 = m.body_dof_adr[b]
        for d in range(d0, d0 + m.body_dof_num[b]):
            a = a + s.dof_bias_acc[d, w] + s.dof_motion[d, w] * s.qacc[w, d]
        s.body_acc[b, w] = a


@wp.func
def mark_saturated_actuator(m: ModelArrays, s: StateArrays, w: int, a: int, dt: float) -> int:
    """mark_saturated_actuators of actuator a: 1 if it was newly flagged."""
    newly = int(0)
    if m.actuator_type[a] == ACT_POSITION and m.actuator_forcelimited[a] != 0:
        d = m.actuator_dof[a]
        if s.dof_saturated[d, w] == 0:
            g = m.actuator_gear[a]
            ctrl = clamp_range(s.ctrl[w, a], m.actuator_ctrllimited[a], m.actuator_ctrlrange[a])
            q = s.qpos[w, m.jnt_qpos_adr[m.dof_jnt[d]]]
            qd_next = s.qvel[w, d] + dt * s.qacc[w, d]
            force = m.actuator_kp[a] * (ctrl - g * (q + dt * qd_next)) - m.actuator_kv[a] * g * qd_next
            r = m.actuator_forcerange[a]
            if force > r[1]:
                s.dof_saturated[d, w] = 1
                newly = 1
            elif force < r[0]:
                s.dof_saturated[d, w] = -1
                newly = 1
    return newly


@wp.func
def mark_saturated_actuators(m: ModelArrays, s: StateArrays, w: int, dt: float) -> int:
    """After an implicit solve: flag position actuators whose end-of-step torque exceeds the
    forcerange; returns how many were newly flagged.
    Reads s.qpos, s.qvel, s.qacc, s.ctrl; writes s.dof_saturated (scratch); returns the number of changed flags.
    """
    newly = int(0)
    for a in range(m.nu):
        newly = newly + mark_saturated_actuator(m, s, w, a, dt)
    return newly


@wp.func
def record_implicit_actuator_forces(m: ModelArrays, s: StateArrays, w: int, dt: float):
    """qfrc_actuator = the torque the implicit PD actually applied over the step.
    Reads s.qpos, s.qvel, s.qacc, s.ctrl, s.dof_saturated; writes s.qfrc_actuator (public).
    """
    for a in range(m.nu):
        if m.actuator_type[a] == ACT_POSITION:
            d = m.actuator_dof[a]
            g = m.actuator_gear[a]
            sat = s.dof_saturated[d, w]
            force = float(0.0)
            if sat == 0:
                ctrl = clamp_range(s.ctrl[w, a], m.actuator_ctrllimited[a], m.actuator_ctrlrange[a])
                q = s.qpos[w, m.jnt_qpos_adr[m.dof_jnt[d]]]
                qd_next = s.qvel[w, d] + dt * s.qacc[w, d]
                force = m.actuator_kp[a] * (ctrl - g * (q + dt * qd_next)) - m.actuator_kv[a] * g * qd_next
            elif sat > 0:
                force = m.actuator_forcerange[a][1]
            else:
                force = m.actuator_forcerange[a][0]
            s.qfrc_actuator[w, d] = s.qfrc_actuator[w, d] + g * force
