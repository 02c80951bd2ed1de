"""Kernels that sequence the stages for every world: one thread runs one world through all
physics substeps of a control step, so a control step is a single launch."""

import warp as wp

from kernels.dynamics import aba_solve, assemble_forces, body_inertias_and_bias, solve_with_torque_clamp
from kernels.integrate import check_world, integrate_world, park_world
from kernels.kinematics import fk_world, velocity_world
from kernels.types import ModelArrays, StateArrays


@wp.kernel
def forward_kernel(m: ModelArrays, s: StateArrays):
    """Kinematics and explicit accelerations without integrating (as MuJoCo's mj_forward)."""
    w = wp.tid()
    fk_world(m, s, w)
    velocity_world(m, s, w)
    assemble_forces(m, s, w, 0.0, 0)
    body_inertias_and_bias(m, s, w)
    aba_solve(m, s, w)


@wp.kernel
def step_kernel(m: ModelArrays, s: StateArrays, dt: float, substeps: int, max_speed: float):
    """``substeps`` physics steps of length dt, then kinematics of the new state."""
    w = wp.tid()
    if s.diverged[w] == 0:
        for _sub in range(substeps):
            if s.diverged[w] == 0:
                fk_world(m, s, w)
                velocity_world(m, s, w)
                solve_with_torque_clamp(m, s, w, dt)
                integrate_world(m, s, w, dt)
                if check_world(m, s, w, max_speed) != 0:
                    s.diverged[w] = 1
                    park_world(m, s, w)
    fk_world(m, s, w)
    velocity_world(m, s, w)


@wp.kernel
def reset_kernel(
    m: ModelArrays,
    world_ids: wp.array(dtype=int),
    qpos_in: wp.array2d(dtype=float),
    qvel_in: wp.array2d(dtype=float),
    s: StateArrays,
):
    """Write new states into the listed worlds, clear their flags, refresh their kinematics."""
    i = wp.tid()
    w = world_ids[i]
    for k in range(m.nq):
        s.qpos[w, k] = qpos_in[i, k]
    for d in range(m.nv):
        s.qvel[w, d] = qvel_in[i, d]
        s.qacc[w, d] = 0.0
    s.diverged[w] = 0
    fk_world(m, s, w)
    velocity_world(m, s, w)
