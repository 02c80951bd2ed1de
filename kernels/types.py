"""Device-side structs: the model (read only) and the batched state of num_worlds worlds.

Field meanings are those of ``warp_sim.model.Model`` (host side); here they are device arrays,
with per-actuator data folded onto dofs where the step needs it. Batched arrays are indexed
[world, item], except the solver scratch, which is [item, world]. Everything is allocated
once by ``warp_sim.Simulator``.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})  # forward simulation only: halves compile time


@wp.struct
class ModelArrays:
    nbody: int
    njnt: int
    nq: int
    nv: int
    nu: int
    gravity: wp.vec3

    body_parent: wp.array(dtype=int)
    body_pos: wp.array(dtype=wp.vec3)
    body_quat: wp.array(dtype=wp.quat)
    body_mass: wp.array(dtype=float)
    body_ipos: wp.array(dtype=wp.vec3)
    body_iquat: wp.array(dtype=wp.quat)
    body_inertia: wp.array(dtype=wp.vec3)
    body_jnt_adr: wp.array(dtype=int)
    body_jnt_num: wp.array(dtype=int)
    body_dof_adr: wp.array(dtype=int)
    body_dof_num: wp.array(dtype=int)
    qpos0: wp.array(dtype=float)

    jnt_type: wp.array(dtype=int)
    jnt_qpos_adr: wp.array(dtype=int)
    jnt_dof_adr: wp.array(dtype=int)
    jnt_pos: wp.array(dtype=wp.vec3)
    jnt_axis: wp.array(dtype=wp.vec3)
    jnt_stiffness: wp.array(dtype=float)
    jnt_springref: wp.array(dtype=float)
    jnt_limited: wp.array(dtype=int)
    jnt_range: wp.array(dtype=wp.vec2)

    dof_jnt: wp.array(dtype=int)
    dof_damping: wp.array(dtype=float)
    dof_armature: wp.array(dtype=float)
    dof_limit_stiffness: wp.array(dtype=float)  # 0 where the joint is unlimited or limits are off
    dof_limit_damping: wp.array(dtype=float)
    dof_actuator: wp.array(dtype=int)  # the position actuator driving this dof, or -1

    actuator_type: wp.array(dtype=int)
    actuator_dof: wp.array(dtype=int)
    actuator_gear: wp.array(dtype=float)
    actuator_ctrllimited: wp.array(dtype=int)
    actuator_ctrlrange: wp.array(dtype=wp.vec2)
    actuator_forcelimited: wp.array(dtype=int)
    actuator_forcerange: wp.array(dtype=wp.vec2)
    actuator_kp: wp.array(dtype=float)
    actuator_kv: wp.array(dtype=float)


@wp.struct
class StateArrays:
    # generalized state and inputs (world, ...)
    qpos: wp.array2d(dtype=float)
    qvel: wp.array2d(dtype=float)
    qacc: wp.array2d(dtype=float)
    ctrl: wp.array2d(dtype=float)  # actuator inputs: position targets (position) or controls (motor)
    qfrc_applied: wp.array2d(dtype=float)  # user generalized forces, N m
    qfrc_actuator: wp.array2d(dtype=float)  # actuator forces applied in the last physics step

    # kinematics (world, body)
    body_pos: wp.array2d(dtype=wp.vec3)  # body frame origin, world
    body_quat: wp.array2d(dtype=wp.quat)  # body orientation, world, xyzw
    body_com: wp.array2d(dtype=wp.vec3)  # centre of mass, world
    body_lin_vel: wp.array2d(dtype=wp.vec3)  # velocity of the body frame origin, world
    body_ang_vel: wp.array2d(dtype=wp.vec3)  # angular velocity, world

    # per-dof kinematics and solver scratch, indexed [dof, world] (coalesced across a warp)
    dof_motion: wp.array2d(dtype=wp.spatial_vector)  # motion subspace S about the reference point
    dof_bias_acc: wp.array2d(dtype=wp.spatial_vector)  # velocity-product acceleration c
    dof_U: wp.array2d(dtype=wp.spatial_vector)
    dof_D: wp.array2d(dtype=float)
    dof_u: wp.array2d(dtype=float)
    dof_tau: wp.array2d(dtype=float)  # generalized force of this substep (bias excluded)
    dof_implicit: wp.array2d(dtype=float)  # dt*damping + dt^2*stiffness folded into D
    dof_saturated: wp.array2d(dtype=int)  # -1/+1: the actuator on this dof hit its torque clamp

    # per-body solver scratch, indexed [body, world]
    body_vel: wp.array2d(dtype=wp.spatial_vector)  # spatial velocity about the reference point
    body_IA: wp.array2d(dtype=wp.spatial_matrix)  # articulated inertia
    body_pA: wp.array2d(dtype=wp.spatial_vector)  # articulated bias force
    body_acc: wp.array2d(dtype=wp.spatial_vector)  # spatial acceleration (+ gravity offset)
    body_f_ext: wp.array2d(dtype=wp.spatial_vector)  # external wrench about the body COM: (torque, force), world

    # health flags (world)
    diverged: wp.array(dtype=int)
    solve_count: wp.array(dtype=int)  # (world,) articulated-body solves so far (a cost counter)
