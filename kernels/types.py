"""Device-side structs: the model (read only) and the batched state of num_worlds worlds.

Field meanings are those of ``warp_sim.model.Model`` (host side); here they are device arrays,
with per-actuator data folded onto dofs where the step needs it. Batched arrays are indexed
[world, item], except the solver scratch, which is [item, world]. Everything is allocated
once by ``warp_sim.Simulator``.
"""

import warp as wp

from kernels.layout import device_struct_annotations

wp.set_module_options({"enable_backward": False})  # forward simulation only: halves compile time


def _model_arrays_struct():
    # Generated from kernels.layout.MODEL_FIELDS so that the table is the one declaration.
    cls = type("ModelArrays", (), {
        "__annotations__": device_struct_annotations(),
        "__module__": __name__,
        "__doc__": "Read-only model on the device: the sizes, every MODEL_FIELDS row with a device "
                   "dtype (indexed [item]) and the DERIVED_DEVICE_FIELDS; see kernels/layout.py.",
    })
    return wp.struct(cls)


ModelArrays = _model_arrays_struct()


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
