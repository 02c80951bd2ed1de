"""The staged and compact layouts of the step (``Simulator(step_layout="staged")``): the stages of
kernels/step.py's fused ``step_kernel`` as separate launches, still one thread per world. Per
physics step: ``substep_begin_kernel``, ``MAX_SOLVES`` x ``solve_round_kernel``,
``substep_end_kernel``; after the last, ``kinematics_kernel``. Each kernel holds fewer live
values than the fused one, so far fewer registers spill to local memory (sm_90 cubins:
docs/perf-notes.md); the per-world scratch is in global arrays in every layout, so nothing else
travels between the launches but a flag per world. Same functions in the same order: on the CPU
the staged and fused layouts give bitwise equal states (a compiler may contract floating-point operations
differently inside one fused CUDA kernel, so on a GPU they may differ by rounding).
The compact layout (``step_layout="compact"``) runs the rounds after the first over a list of
the worlds still solving, rebuilt before each round (``list_solving_kernel``): same functions,
same states. The pairs layout (``step_layout="pairs"``) is the compact one with the body-body
narrow phase taken out of the per-world kernel: ``substep_kinematics_kernel``, then
``pair_contacts_kernel`` with a thread per (pair, world) into a scratch of its own slots per
pair, then ``substep_contacts_kernel`` copying them into the world's slots in pair order (the
slots the loop of detect_contacts fills): same states again.
A module of its own: Warp compiles a module as one unit, and the fused default should not pay
for compiling these.
"""

import warp as wp

from kernels.contact import (ContactModel, ContactState, PairScratch, detect_contacts_from_pairs,
                             init_contact_modes, pair_contacts_into_scratch)
from kernels.dynamics import body_accelerations_from_qacc
from kernels.kinematics import fk_world, velocity_world
from kernels.step import finish_solve, integrate_and_check, prepare_solve, solve_round
from kernels.types import STEP_KERNEL_OPTIONS, ModelArrays, StateArrays, step_module_options

wp.set_module_options(step_module_options())  # WARP_SIM_MAX_UNROLL: see kernels/types.py


@wp.func
def prepare_solve_from_pairs(m: ModelArrays, cm: ContactModel, s: StateArrays, cs: ContactState,
                             ps: PairScratch, w: int, dt: float, contacts: int):
    """prepare_solve with the body-body narrow phase already run into ps (the pairs layout)."""
    for d in range(m.nv):
        s.dof_saturated[d, w] = 0
    if contacts != 0:
        detect_contacts_from_pairs(m, cm, s, cs, ps, w)
        body_accelerations_from_qacc(m, s, w)
        init_contact_modes(m, cm, s, cs, w, dt)


@wp.func
def kinematics_if_live(m: ModelArrays, s: StateArrays, solving: wp.array(dtype=int), w: int) -> int:
    """Kinematics of world w at the start of a physics step, 1 if it is live; a diverged world
    is skipped and marked not solving (0)."""
    if s.diverged[w] != 0:
        solving[w] = 0
        return 0
    fk_world(m, s, w)
    velocity_world(m, s, w)
    return 1


@wp.kernel(**STEP_KERNEL_OPTIONS)
def substep_begin_kernel(m: ModelArrays, cm: ContactModel, s: StateArrays, cs: ContactState, dt: float,
                         contacts: int, solving: wp.array(dtype=int)):
    """Staged layout, start of a physics step: kinematics, contact detection and contact modes
    of every live world; marks it ``solving``. A diverged world is skipped (not solving)."""
    w = wp.tid()
    if kinematics_if_live(m, s, solving, w) != 0:
        prepare_solve(m, cm, s, cs, w, dt, contacts)
        solving[w] = 1


@wp.kernel(**STEP_KERNEL_OPTIONS)
def substep_kinematics_kernel(m: ModelArrays, s: StateArrays, solving: wp.array(dtype=int)):
    """Pairs layout, start of a physics step: kinematics of every live world (a diverged one is
    not solving)."""
    kinematics_if_live(m, s, solving, wp.tid())


@wp.kernel(**STEP_KERNEL_OPTIONS)
def pair_contacts_kernel(m: ModelArrays, cm: ContactModel, s: StateArrays, ps: PairScratch):
    """Pairs layout: the body-body narrow phase, a thread per (pair, world), pair-major so that
    adjacent threads are adjacent worlds of one pair (the same geom types, the same branch)."""
    t = wp.tid()
    worlds = s.diverged.shape[0]
    i = t // worlds
    w = t - i * worlds
    if s.diverged[w] != 0:
        return
    pair_contacts_into_scratch(m, cm, s, ps, w, i)


@wp.kernel(**STEP_KERNEL_OPTIONS)
def substep_contacts_kernel(m: ModelArrays, cm: ContactModel, s: StateArrays, cs: ContactState,
                            ps: PairScratch, dt: float, contacts: int, solving: wp.array(dtype=int)):
    """Pairs layout, after pair_contacts_kernel: the rest of detection (planes, terrain, the
    pairs' contacts copied into the world's slots in pair order) and the contact modes; marks
    the world solving."""
    w = wp.tid()
    if s.diverged[w] != 0:
        return
    prepare_solve_from_pairs(m, cm, s, cs, ps, w, dt, contacts)
    solving[w] = 1


@wp.kernel(**STEP_KERNEL_OPTIONS)
def solve_round_kernel(m: ModelArrays, cm: ContactModel, s: StateArrays, cs: ContactState, dt: float,
                       contacts: int, round_index: int, solving: wp.array(dtype=int)):
    """Staged layout, one active-set round of ``solve_substep`` for the worlds still solving;
    a world whose round changes no actuator or contact mode stops solving (the fused break)."""
    w = wp.tid()
    if solving[w] == 0:
        return
    if solve_round(m, cm, s, cs, w, dt, contacts, round_index) == 0:
        solving[w] = 0


@wp.kernel(**STEP_KERNEL_OPTIONS)
def list_solving_kernel(solving: wp.array(dtype=int), count: wp.array(dtype=int), worlds: wp.array(dtype=int)):
    """Compact layout, between rounds: the worlds still solving into worlds[0 : count[0]]
    (count zeroed before). The order is the atomics' (on a GPU typically ascending within a warp
    of 32, where the compiler aggregates a warp's atomics);
    the results do not depend on it, every world being solved on its own."""
    w = wp.tid()
    if solving[w] != 0:
        worlds[wp.atomic_add(count, 0, 1)] = w


@wp.kernel(**STEP_KERNEL_OPTIONS)
def solve_round_listed_kernel(m: ModelArrays, cm: ContactModel, s: StateArrays, cs: ContactState, dt: float,
                              contacts: int, round_index: int, solving: wp.array(dtype=int),
                              count: wp.array(dtype=int), worlds: wp.array(dtype=int)):
    """Compact layout, one active-set round of the listed worlds: thread i solves worlds[i], so
    the worlds still solving fill whole warps and the threads past count[0] return at once (in
    the staged round a warp runs as long as any of its 32 worlds still solves)."""
    i = wp.tid()
    if i >= count[0]:
        return
    w = worlds[i]
    if solve_round(m, cm, s, cs, w, dt, contacts, round_index) == 0:
        solving[w] = 0


@wp.kernel(**STEP_KERNEL_OPTIONS)
def substep_end_kernel(m: ModelArrays, cm: ContactModel, s: StateArrays, cs: ContactState, dt: float,
                       contacts: int, max_speed: float):
    """Staged layout, end of a physics step: actuator and contact forces, integration, the
    divergence check (a diverged world is parked and flagged)."""
    w = wp.tid()
    if s.diverged[w] != 0:
        return
    finish_solve(m, cm, s, cs, w, dt, contacts)
    integrate_and_check(m, s, w, dt, max_speed)
