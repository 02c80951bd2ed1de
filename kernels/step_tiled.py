"""The tiled layout's active-set solve (``Simulator(step_layout="tiled")``): several threads per
world instead of one, ``tile_lanes`` of them (DEFAULT_TILE_LANES = 8: 4 worlds a warp; 32 is a
warp per world; TILE_LANES / tile_lanes worlds in one block).

One launch per physics step runs every active-set round of a physics step, a world's lanes
splitting the work: dofs and actuators, bodies (inertias, bias forces and the contact rows
gathered per body), the articulated-body passes one tree level at a time (the bodies of a level
are independent: SMPL's 24 bodies are 9 levels, at most 5 bodies wide), and the contacts' mode
updates. A world's change count is its lanes' sum (an atomic add per lane into world_changes);
a world whose round changes nothing stops, the block when all of its worlds have. Contact
detection before it and integration after it stay a thread per world (kernels/step_staged.py).
The point is the small batch: at 32 lanes 4,096 worlds are 4,096 warps instead of 128, and no
thread holds a whole world's solve live at once.

The lanes call the same per-item functions as the fused kernel, in the same order per item (the
contact rows of a body and the children of a body are summed in the fused loop's order), so on
the CPU the states are bitwise the fused kernel's, with one lane (Warp's CPU default) and with
many (``warp.config.enable_cpu_blocks``: cooperative fibers; tests/kernels). The per-world
scratch stays in the global [item, world] arrays of the other layouts: between the phases the
threads of a block meet at a block barrier (``block_sync``), which orders those reads and writes;
every thread reaches every barrier, those of a world that is done (or past the last world) doing
nothing in between. A module of its own: a tile module is built for one block size.
"""

import warp as wp

from kernels.contact import (CONTACT_OFF, ContactModel, ContactState, contact_rows, rows_on_a, rows_on_b,
                             update_contact_mode)
from kernels.dynamics import (aba_body_backward, aba_body_forward, add_actuator_force, body_inertia_and_bias,
                              mark_saturated_actuator, passive_dof_force)
from kernels.step import MAX_SOLVES
from kernels.types import ModelArrays, StateArrays, step_module_options

wp.set_module_options(step_module_options())  # WARP_SIM_MAX_UNROLL: see kernels/types.py

TILE_LANES = 32  # threads per block (the launch's block_dim): one warp
# threads per world by default: 4 worlds a warp beat a warp per world in every row timed on an
# H200 (docs/benchmarks.md, 2026-12-21: +15 to +70 %)
DEFAULT_TILE_LANES = 8


@wp.func_native("WP_TILE_SYNC();")
def block_sync():
    """Barrier of the block's lanes (__syncthreads on CUDA; the fibers' sync on the CPU): the
    scratch writes of every lane before it are seen by every lane after it."""
    ...


@wp.func
def block_max(x: int) -> int:
    """Maximum of x over the block's lanes, in every lane (a barrier too)."""
    return wp.tile_max(wp.tile(x))[0]


@wp.func
def gather_contact_rows(m: ModelArrays, cm: ContactModel, s: StateArrays, cs: ContactState, w: int, x: int,
                        dt: float, origin: wp.vec3):
    """add_contact_rows for body x alone: the rows of the contacts on x (as body a or b) added to
    its inertia and bias force in the order the world loop adds them (a run of contacts on one
    body a is summed before it is added; the b side row by row), so the sums are bitwise the
    same. As there, x's sums stay in memory while a run is summed in registers (one 6x6 sum
    live, not two). Reads and writes only body x's s.body_IA, s.body_pA."""
    run_body = int(-1)
    run_ia = wp.spatial_matrix()
    run_pa = wp.spatial_vector()
    for c in range(cs.count[w]):
        if cs.mode[c, w] != CONTACT_OFF:
            a = cs.body_a[c, w]
            if a != run_body:
                if run_body == x:
                    s.body_IA[x, w] = s.body_IA[x, w] + run_ia
                    s.body_pA[x, w] = s.body_pA[x, w] + run_pa
                run_body = a
                run_ia = wp.spatial_matrix()
                run_pa = wp.spatial_vector()
            b = cs.body_b[c, w]
            if a == x:
                run_ia, run_pa = rows_on_a(m, cm, b, contact_rows(m, cm, s, cs, w, c, dt, origin), run_ia, run_pa)
            elif b == x:
                ia, pa = rows_on_b(m, cm, a, contact_rows(m, cm, s, cs, w, c, dt, origin), s.body_IA[x, w],
                                   s.body_pA[x, w])
                s.body_IA[x, w] = ia
                s.body_pA[x, w] = pa
    if run_body == x:
        s.body_IA[x, w] = s.body_IA[x, w] + run_ia
        s.body_pA[x, w] = s.body_pA[x, w] + run_pa


@wp.func
def aba_backward_gather(m: ModelArrays, s: StateArrays, w: int, b: int):
    """aba_solve's backward pass at body b once its children are done: their shares added in the
    world loop's order (the children other than b + 1, highest first, then b + 1, which the loop
    carries in registers), then b's dofs; b's own share replaces its s.body_IA, s.body_pA."""
    ia = s.body_IA[b, w]
    pa = s.body_pA[b, w]
    c = m.nbody - 1
    while c > b + 1:
        if m.body_parent[c] == b:
            ia = ia + s.body_IA[c, w]
            pa = pa + s.body_pA[c, w]
        c = c - 1
    if b + 1 < m.nbody:
        if m.body_parent[b + 1] == b:
            ia = ia + s.body_IA[b + 1, w]
            pa = pa + s.body_pA[b + 1, w]
    ia, pa = aba_body_backward(m, s, w, b, ia, pa)
    s.body_IA[b, w] = ia
    s.body_pA[b, w] = pa


@wp.func
def solve_round_lanes(m: ModelArrays, cm: ContactModel, s: StateArrays, cs: ContactState, w: int, live: int,
                      lane: int, lanes: int, depth_max: int, dt: float, contacts: int, round_index: int) -> int:
    """kernels.step.solve_round of world w by its lanes (lane of lanes); this lane's share of the
    round's change count. Every thread of the block calls it, to meet at the barriers; those of a
    world that is not solving (live == 0) do nothing else."""
    if live != 0:  # generalized forces: a dof's passive force before its actuators add to it
        d = lane
        while d < m.nv:
            passive_dof_force(m, s, w, d, dt, 1)
            d = d + lanes
    block_sync()
    origin = wp.vec3()
    if live != 0:
        a = lane
        while a < m.nu:  # one actuator per dof (the Simulator checks), so no two lanes share a dof
            add_actuator_force(m, s, w, a, dt, 1)
            a = a + lanes
        origin = s.body_pos[w, 0]
        b = lane
        while b < m.nbody:
            body_inertia_and_bias(m, s, w, b, origin)
            if contacts != 0:
                gather_contact_rows(m, cm, s, cs, w, b, dt, origin)
            b = b + lanes
    block_sync()
    # articulated-body passes, one tree level at a time
    level = depth_max
    while level >= 0:
        if live != 0:
            b = lane
            while b < m.nbody:
                if m.body_depth[b] == level:
                    aba_backward_gather(m, s, w, b)
                b = b + lanes
        block_sync()
        level = level - 1
    a_base = wp.spatial_vector(wp.vec3(0.0), -m.gravity)
    level = int(0)
    while level <= depth_max:
        if live != 0:
            b = lane
            while b < m.nbody:
                if m.body_depth[b] == level:
                    acc = a_base
                    parent = m.body_parent[b]
                    if parent >= 0:
                        acc = s.body_acc[parent, w]
                    s.body_acc[b, w] = aba_body_forward(m, s, w, b, acc)
                b = b + lanes
        block_sync()
        level = level + 1
    # the active sets: torque clamps, then contact modes
    changes = int(0)
    if live != 0:
        if lane == 0:
            s.solve_count[w] = s.solve_count[w] + 1
        a = lane
        while a < m.nu:
            changes = changes + mark_saturated_actuator(m, s, w, a, dt)
            a = a + lanes
        if contacts != 0:
            tolerance = cm.friction_tolerance * wp.pow(cm.friction_tolerance_growth, float(round_index))
            last = int(round_index == MAX_SOLVES - 2)
            c = lane
            while c < cs.count[w]:
                changes = changes + update_contact_mode(m, cm, s, cs, w, c, dt, last, tolerance, origin)
                c = c + lanes
    return changes


@wp.kernel
def solve_tiled_kernel(m: ModelArrays, cm: ContactModel, s: StateArrays, cs: ContactState, dt: float,
                       contacts: int, solving: wp.array(dtype=int), lanes: int, depth_max: int,
                       world_changes: wp.array(dtype=int)):
    """Tiled layout, between substep_contacts_kernel and substep_end_kernel: every active-set round
    of a physics step for the worlds solving, ``lanes`` threads per world and block_dim / lanes
    worlds per block (launch_tiled over the blocks). A world leaves the loop when its round
    changes nothing (its lanes' counts summed in world_changes), the block when all its worlds
    have; until then a world that is done only meets the others at the barriers. depth_max: the
    model's deepest tree level (max of m.body_depth)."""
    block, t = wp.tid()
    worlds = solving.shape[0]
    w = block * (wp.block_dim() // lanes) + t // lanes
    lane = t - (t // lanes) * lanes
    live = int(0)
    if w < worlds:
        live = solving[w]
    for round_index in range(MAX_SOLVES):
        if block_max(live) == 0:
            break  # every world of the block is done (the same answer in every thread)
        if live != 0 and lane == 0:
            # read last round before the block_max above; added to only after the round's first
            # barrier, so no barrier of its own (one must stay between this and the adds)
            world_changes[w] = 0
        changes = solve_round_lanes(m, cm, s, cs, w, live, lane, lanes, depth_max, dt, contacts, round_index)
        if changes != 0:
            wp.atomic_add(world_changes, w, changes)
        block_sync()
        if live != 0 and world_changes[w] == 0:
            live = 0
