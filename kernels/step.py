"""Kernels that sequence the stages for every world: one thread runs one world through all
physics substeps of a control step, so a control step is a single launch (the fused layout;
kernels/step_staged.py launches the same stages separately)."""

import warp as wp

from kernels.contact import (ContactModel, ContactState, accumulate_body_forces, add_contact_rows,
                             detect_contacts, init_contact_modes, update_contact_modes)
from kernels.dynamics import (aba_solve, assemble_forces, body_accelerations_from_qacc, body_inertias_and_bias,
                              mark_saturated_actuators, record_implicit_actuator_forces)
from kernels.integrate import check_world, integrate_world, park_world
from kernels.kinematics import fk_world, velocity_world
from kernels.types import STEP_KERNEL_OPTIONS, ModelArrays, StateArrays, step_module_options

wp.set_module_options(step_module_options())  # WARP_SIM_MAX_UNROLL: see kernels/types.py

MAX_SOLVES = wp.constant(4)  # active-set rounds (torque clamp, contact on/off, stick/slide)


@wp.func
def prepare_solve(m: ModelArrays, cm: ContactModel, s: StateArrays, cs: ContactState, w: int,
                  dt: float, contacts: int):
    """Start of ``solve_substep``: clear the torque-clamp marks; contacts and their modes (the
    friction prediction from s.qacc, the previous step's)."""
    for d in range(m.nv):
        s.dof_saturated[d, w] = 0
    if contacts != 0:
        detect_contacts(m, cm, s, cs, w)
        body_accelerations_from_qacc(m, s, w)
        init_contact_modes(m, cm, s, cs, w, dt)


@wp.func
def solve_round(m: ModelArrays, cm: ContactModel, s: StateArrays, cs: ContactState, w: int,
                dt: float, contacts: int, round_index: int) -> int:
    """Active-set round ``round_index`` (0 .. MAX_SOLVES - 1) of a physics step: assemble,
    solve, update the torque clamp and contact modes; the number of changes (0: converged).
    The round before the last makes no new explicit friction force; the friction tolerance is
    friction_tolerance * friction_tolerance_growth ** round_index."""
    assemble_forces(m, s, w, dt, 1)
    body_inertias_and_bias(m, s, w)
    if contacts != 0:
        add_contact_rows(m, cm, s, cs, w, dt)
    aba_solve(m, s, w)
    s.solve_count[w] = s.solve_count[w] + 1
    changes = mark_saturated_actuators(m, s, w, dt)
    if contacts != 0:
        tolerance = cm.friction_tolerance * wp.pow(cm.friction_tolerance_growth, float(round_index))
        changes += update_contact_modes(m, cm, s, cs, w, dt, int(round_index == MAX_SOLVES - 2), tolerance)
    return changes


@wp.func
def finish_solve(m: ModelArrays, cm: ContactModel, s: StateArrays, cs: ContactState, w: int,
                 dt: float, contacts: int):
    """End of ``solve_substep``: the implicit actuator forces and the contact forces per body."""
    record_implicit_actuator_forces(m, s, w, dt)
    if contacts != 0:
        accumulate_body_forces(m, cm, cs, w)


@wp.func
def solve_substep(m: ModelArrays, cm: ContactModel, s: StateArrays, cs: ContactState, w: int,
                  dt: float, contacts: int):
    """qacc of one implicit physics step of world w, with torque clamp and contact active sets.
    Needs fk_world and velocity_world of the current state; s.qacc on entry (the previous
    step's) is the warm start of the friction prediction.
    Reads the public state and fk/velocity scratch; writes s.qacc, s.qfrc_actuator, every solver scratch array, s.solve_count and (contacts) all of cs.
    """
    prepare_solve(m, cm, s, cs, w, dt, contacts)
    for _round in range(MAX_SOLVES):
        if solve_round(m, cm, s, cs, w, dt, contacts, _round) == 0:
            break
    finish_solve(m, cm, s, cs, w, dt, contacts)


@wp.func
def integrate_and_check(m: ModelArrays, s: StateArrays, w: int, dt: float, max_speed: float):
    """Integrate world w; a world that turned non-finite or too fast is flagged and parked."""
    integrate_world(m, s, w, dt)
    if check_world(m, s, w, max_speed) != 0:
        s.diverged[w] = 1
        park_world(m, s, w)


@wp.kernel
def forward_kernel(m: ModelArrays, s: StateArrays):
    """Kinematics and explicit accelerations without integrating (as MuJoCo's mj_forward,
    contacts not included)."""
    w = wp.tid()
    fk_world(m, s, w)
    velocity_world(m, s, w)
    assemble_forces(m, s, w, 0.0, 0)
    body_inertias_and_bias(m, s, w)
    aba_solve(m, s, w)


@wp.kernel(**STEP_KERNEL_OPTIONS)  # WARP_SIM_SPILL_TO_SHARED: see kernels/types.py
def step_kernel(m: ModelArrays, cm: ContactModel, s: StateArrays, cs: ContactState, dt: float,
                substeps: int, contacts: int, max_speed: float):
    """``substeps`` physics steps of length dt, then kinematics of the new state."""
    w = wp.tid()
    if s.diverged[w] == 0:
        for _sub in range(substeps):
            if s.diverged[w] == 0:
                fk_world(m, s, w)
                velocity_world(m, s, w)
                solve_substep(m, cm, s, cs, w, dt, contacts)
                integrate_and_check(m, s, w, dt, max_speed)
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
