"""The staged layout of the step (``Simulator(step_layout="staged")``): the stages of
kernels/step.py's fused ``step_kernel`` as separate launches, still one thread per world. Per
physics step: ``substep_begin_kernel``, ``MAX_SOLVES`` x ``solve_round_kernel``,
``substep_end_kernel``; after the last, ``kinematics_kernel``. Each kernel holds fewer live
values than the fused one, so far fewer registers spill to local memory (sm_90 cubins:
docs/perf-notes.md); the per-world scratch is in global arrays in both layouts, so nothing else
travels between the launches but a flag per world. Same functions in the same order: on the CPU
the two layouts give bitwise equal states (a compiler may contract floating-point operations
differently inside one fused CUDA kernel, so on a GPU they may differ by rounding).
A module of its own: Warp compiles a module as one unit, and the fused default should not pay
for compiling these.
"""

import warp as wp

from kernels.contact import ContactModel, ContactState
from kernels.kinematics import fk_world, velocity_world
from kernels.step import finish_solve, integrate_and_check, prepare_solve, solve_round
from kernels.types import ModelArrays, StateArrays

wp.set_module_options({"enable_backward": False})  # forward simulation only: halves compile time


@wp.kernel
def substep_begin_kernel(m: ModelArrays, cm: ContactModel, s: StateArrays, cs: ContactState, dt: float,
                         contacts: int, solving: wp.array(dtype=int)):
    """Staged layout, start of a physics step: kinematics, contact detection and contact modes
    of every live world; marks it ``solving``. A diverged world is skipped (not solving)."""
    w = wp.tid()
    if s.diverged[w] != 0:
        solving[w] = 0
        return
    fk_world(m, s, w)
    velocity_world(m, s, w)
    prepare_solve(m, cm, s, cs, w, dt, contacts)
    solving[w] = 1


@wp.kernel
def solve_round_kernel(m: ModelArrays, cm: ContactModel, s: StateArrays, cs: ContactState, dt: float,
                       contacts: int, last_friction: int, solving: wp.array(dtype=int)):
    """Staged layout, one active-set round of ``solve_substep`` for the worlds still solving;
    a world whose round changes no actuator or contact mode stops solving (the fused break)."""
    w = wp.tid()
    if solving[w] == 0:
        return
    if solve_round(m, cm, s, cs, w, dt, contacts, last_friction) == 0:
        solving[w] = 0


@wp.kernel
def substep_end_kernel(m: ModelArrays, cm: ContactModel, s: StateArrays, cs: ContactState, dt: float,
                       contacts: int, max_speed: float):
    """Staged layout, end of a physics step: actuator and contact forces, integration, the
    divergence check (a diverged world is parked and flagged)."""
    w = wp.tid()
    if s.diverged[w] != 0:
        return
    finish_solve(m, cm, s, cs, w, dt, contacts)
    integrate_and_check(m, s, w, dt, max_speed)
