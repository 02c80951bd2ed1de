"""Device-side structs: the model (read only) and the batched state of num_worlds worlds.

Both structs are generated from tables, so that each field is declared once with its layout:
``ModelArrays`` from ``kernels.layout.MODEL_FIELDS``, ``StateArrays`` from
:data:`PUBLIC_STATE_FIELDS` (indexed ``[world, item]``, exposed as torch views) and
:data:`SCRATCH_FIELDS` (solver scratch, indexed ``[item, world]``). Everything is allocated
once by ``warp_sim.Simulator`` (``warp_sim.simulator.state_arrays`` loops over the tables).
"""

import os

import warp as wp

from kernels.layout import device_struct_annotations

wp.set_module_options({"enable_backward": False})  # forward simulation only: halves compile time


def step_module_options() -> dict:
    """Warp module options of the step modules (kernels/step.py, kernels/step_staged.py).

    ``WARP_SIM_MAX_UNROLL=N`` (read at import) sets Warp's limit on unrolled loop trip counts
    (Warp's own default is 16) for the kernels that run the physics step and every function
    they call. Unrolling fewer loops shrinks the sm_90 step kernel's local-memory frame (944
    bytes at 16, 552 at 2: docs/perf-notes.md); whether that is faster is for the GPU bench to
    say. The arithmetic is the same either way (on the CPU the states are bitwise equal)."""
    options = {"enable_backward": False}  # forward simulation only: halves compile time
    value = os.environ.get("WARP_SIM_MAX_UNROLL", "").strip()
    if value:
        if not value.isdigit() or int(value) < 1:
            raise ValueError(f"WARP_SIM_MAX_UNROLL must be a whole number >= 1, got {value!r}")
        options["max_unroll"] = int(value)
    return options


def step_kernel_options() -> dict:
    """Per-kernel CUDA options of the kernels the Simulator launches with its ``block_dim`` (the
    step kernels of kernels/step.py and kernels/step_staged.py).

    ``WARP_SIM_SPILL_TO_SHARED=B`` (read at import) declares launch bounds of ``B`` threads per
    block and lets the compiler (CUDA 13 or later; Warp 1.19 ships 13.4) put register spills in
    shared memory instead of local memory. In the sm_90 cubin of the fused step kernel at block
    64 that gives 168 registers, 880 local bytes and 27.9 KB of shared memory per block, against
    255 / 944 / 1.3 KB by default (docs/perf-notes.md): six blocks per SM instead of four, and
    the spills on chip. A Simulator built with it refuses a larger ``block_dim``. No effect on
    the CPU, where the arithmetic is the same."""
    value = os.environ.get("WARP_SIM_SPILL_TO_SHARED", "").strip()
    if not value:
        return {}
    if not value.isdigit() or not 1 <= int(value) <= 1024:
        raise ValueError(f"WARP_SIM_SPILL_TO_SHARED must be a block size from 1 to 1024, got {value!r}")
    return {"launch_bounds": int(value), "enable_cuda_smem_spilling": True}


STEP_KERNEL_OPTIONS = step_kernel_options()
# the most threads per block a step kernel may be launched with (None: CUDA's 1024)
STEP_MAX_BLOCK_DIM = STEP_KERNEL_OPTIONS.get("launch_bounds")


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


# --- the batched state of num_worlds worlds ------------------------------------------------------
# (name, item size, dtype, meaning). Frames: "world" = world frame; "about the reference point" =
# spatial quantities taken about world w's root body origin (see kernels/dynamics.py).

# Public state: indexed [world, item] (or [world] where the item size is None); the Simulator
# exposes each as a zero-copy torch view of the same name. Other packages read these.
PUBLIC_STATE_FIELDS = (
    ("qpos", "nq", float, "generalized positions (layout in warp_sim/model.py)"),
    ("qvel", "nv", float, "generalized velocities"),
    ("qacc", "nv", float, "generalized accelerations of the last solve"),
    ("ctrl", "nu", float, "actuator inputs: position targets (position) or controls (motor)"),
    ("qfrc_applied", "nv", float, "user generalized forces, N m"),
    ("qfrc_actuator", "nv", float, "actuator forces applied in the last physics step"),
    ("body_pos", "nbody", wp.vec3, "body frame origin, world frame (the model's body_offset_pos is parent frame)"),
    ("body_quat", "nbody", wp.quat, "body orientation, world frame, xyzw"),
    ("body_com", "nbody", wp.vec3, "centre of mass, world frame"),
    ("body_lin_vel", "nbody", wp.vec3, "velocity of the body frame origin, world frame"),
    ("body_ang_vel", "nbody", wp.vec3, "angular velocity, world frame"),
    ("body_f_ext", "nbody", wp.spatial_vector, "input: external wrench about the body COM, (torque, force), world"),
    ("diverged", None, int, "1 once the world diverged (it is parked at qpos0 until reset)"),
    ("solve_count", None, int, "articulated-body solves so far (a cost counter)"),
)

# Solver scratch: indexed [item, world] so that the threads of a warp (adjacent worlds) touch
# adjacent memory; written and read inside one step only, not part of the public state.
SCRATCH_FIELDS = (
    ("dof_motion", "nv", wp.spatial_vector, "motion subspace S about the reference point"),
    ("dof_bias_acc", "nv", wp.spatial_vector, "velocity-product acceleration c"),
    ("dof_U", "nv", wp.spatial_vector, "ABA: U = IA S"),
    ("dof_D", "nv", float, "ABA: D = S^T U (+ dof_implicit)"),
    ("dof_u", "nv", float, "ABA: u = tau - S^T pA"),
    ("dof_tau", "nv", float, "generalized force of this substep (bias excluded)"),
    ("dof_implicit", "nv", float, "dt*damping + dt^2*stiffness folded into D"),
    ("dof_saturated", "nv", int, "-1/+1: the actuator on this dof hit its torque clamp"),
    ("body_vel", "nbody", wp.spatial_vector, "spatial velocity about the reference point"),
    ("body_IA", "nbody", wp.spatial_matrix, "articulated inertia"),
    ("body_pA", "nbody", wp.spatial_vector, "articulated bias force"),
    ("body_acc", "nbody", wp.spatial_vector, "spatial acceleration (+ gravity offset)"),
)


def _state_arrays_struct():
    ann = {}
    for name, size, dtype, _ in PUBLIC_STATE_FIELDS + SCRATCH_FIELDS:
        ann[name] = wp.array(dtype=dtype) if size is None else wp.array2d(dtype=dtype)
    cls = type("StateArrays", (), {
        "__annotations__": ann,
        "__module__": __name__,
        "__doc__": "Batched state: PUBLIC_STATE_FIELDS ([world, item]) then SCRATCH_FIELDS ([item, world]).",
    })
    return wp.struct(cls)


StateArrays = _state_arrays_struct()
