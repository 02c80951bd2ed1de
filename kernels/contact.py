"""Contact of one world: candidate generation and the linearly implicit contact model.

Method (docs/contact.md has the derivation and the measurements behind the choice): every
contact is a stiff spring-damper along its normal plus viscous friction along two tangents,
each treated *implicitly*: a row with force direction f (a spatial force (p x d, d) about the
reference point) and force lambda = lambda0 - K f.A, linear in the body's spatial acceleration
A, adds K f f^T to the body's spatial inertia and lambda0 f to its external force before the
articulated-body solve. The ABA then solves the whole articulated system with all contacts at
O(1) extra cost per contact, and a spring of any stiffness stays stable (backward Euler).
Unilateral normals and the Coulomb cone are active-set decisions taken after a solve: a normal
that would pull is dropped, a tangent force beyond mu * lambda_n becomes an explicit sliding
force mu * lambda_n against the slip, and the step is solved again.

Contacts between two moving bodies use the same rows with the other body's acceleration taken
as zero for the implicit part on each side (exact against static geometry, approximate for
body-body contact).
"""

import warp as wp

from kernels.collision import (ContactOut, collide_geom_hfield, collide_geom_plane, collide_geoms, max_contacts_hfield,
                               max_contacts_pair, max_contacts_plane)
from kernels.types import ModelArrays, StateArrays

wp.set_module_options({"enable_backward": False})  # forward simulation only: halves compile time

CONTACT_OFF = wp.constant(0)
CONTACT_STICK = wp.constant(1)
CONTACT_SLIDE = wp.constant(2)


@wp.struct
class ContactModel:
    """Static collision data: which geoms can touch what, and the contact parameters."""

    max_contacts: int  # per world
    margin: float  # m: contacts are generated this far before touching
    stiffness: float  # N/m per contact point
    damping: float  # N s/m per contact point
    friction_damping: float  # N s/m: viscous friction below the Coulomb limit ("stick")
    slip_speed: float  # m/s: a contact slipping faster than this starts a step sliding
    pair_max_depth: float  # m: body-body penetration beyond this adds no spring force

    geom_type: wp.array(dtype=int)
    geom_body: wp.array(dtype=int)
    geom_pos: wp.array(dtype=wp.vec3)
    geom_quat: wp.array(dtype=wp.quat)
    geom_size: wp.array(dtype=wp.vec3)
    geom_friction: wp.array(dtype=float)  # sliding friction coefficient
    body_inv_mass: wp.array(dtype=float)  # 1 / body mass, for body-body contact rows

    plane_pos: wp.array(dtype=wp.vec3)  # static planes
    plane_normal: wp.array(dtype=wp.vec3)
    plane_friction: wp.array(dtype=float)
    plane_geoms: wp.array(dtype=int)  # body geoms tested against every plane

    has_terrain: int
    terrain_heights: wp.array3d(dtype=float)
    terrain_origin: wp.vec2
    terrain_spacing: float
    terrain_friction: float
    world_terrain: wp.array(dtype=int)  # terrain index of each world
    terrain_geoms: wp.array(dtype=int)

    pair_geom_a: wp.array(dtype=int)  # body-body pairs (self collision, free objects)
    pair_geom_b: wp.array(dtype=int)


@wp.struct
class ContactState:
    count: wp.array(dtype=int)  # (world,) contacts found this substep
    overflow: wp.array(dtype=int)  # (world,) contacts dropped for lack of room
    points: ContactOut  # flat (world * max_contacts): witness point on body a, normal from b into a, depth
    body_a: wp.array2d(dtype=int)  # (world, contact)
    body_b: wp.array2d(dtype=int)  # -1: static scene
    mu: wp.array2d(dtype=float)
    mode: wp.array2d(dtype=int)  # CONTACT_OFF / STICK / SLIDE
    force: wp.array2d(dtype=wp.vec3)  # force on body a, world (normal + friction), N
    slide_force: wp.array2d(dtype=wp.vec3)  # explicit friction force while sliding
    body_force: wp.array2d(dtype=wp.vec3)  # (world, body) sum of contact forces on the body


@wp.func
def geom_world_pose(m: ModelArrays, cm: ContactModel, s: StateArrays, w: int, g: int):
    """World position and xyzw orientation of geom g; reads s.body_pos, s.body_quat."""
    b = cm.geom_body[g]
    bq = s.body_quat[w, b]
    return s.body_pos[w, b] + wp.quat_rotate(bq, cm.geom_pos[g]), bq * cm.geom_quat[g]


@wp.func
def _label(cs: ContactState, w: int, base: int, first: int, n: int, room: int, body_a: int,
           body_b: int, mu: float) -> int:
    """Tag the n contacts just written at flat slots base+first.. with their bodies.
    Writes cs.body_a, cs.body_b, cs.mu, cs.mode, cs.force, cs.slide_force, cs.overflow.
    """
    kept = wp.min(n, room)
    for k in range(kept):
        c = first + k
        cs.body_a[w, c] = body_a
        cs.body_b[w, c] = body_b
        cs.mu[w, c] = mu
        cs.mode[w, c] = CONTACT_OFF
        cs.force[w, c] = wp.vec3(0.0)
        cs.slide_force[w, c] = wp.vec3(0.0)
    if n > kept:
        cs.overflow[w] = cs.overflow[w] + (n - kept)
    return kept


@wp.func
def detect_contacts(m: ModelArrays, cm: ContactModel, s: StateArrays, cs: ContactState, w: int):
    """All contact candidates of world w (within the margin) into cs.
    Reads s.body_pos, s.body_quat; writes cs.points, cs.count, cs.overflow and the per-contact labels.
    """
    cap = cm.max_contacts
    base = w * cap
    count = int(0)
    cs.overflow[w] = 0
    # A pair is tested only with room for its maximum (collision.max_contacts_*) so the
    # narrow phase never writes past this world's slots.
    for p in range(cm.plane_pos.shape[0]):
        for i in range(cm.plane_geoms.shape[0]):
            g = cm.plane_geoms[i]
            if count + max_contacts_plane(cm.geom_type[g]) <= cap:
                gp, gq = geom_world_pose(m, cm, s, w, g)
                n = collide_geom_plane(cm.geom_type[g], gp, gq, cm.geom_size[g], cm.plane_pos[p],
                                       cm.plane_normal[p], cm.margin, base + count, cs.points)
                mu = wp.max(cm.geom_friction[g], cm.plane_friction[p])
                count += _label(cs, w, base, count, n, cap - count, cm.geom_body[g], -1, mu)
            else:
                cs.overflow[w] = cs.overflow[w] + 1
    if cm.has_terrain != 0:
        t = cm.world_terrain[w]
        for i in range(cm.terrain_geoms.shape[0]):
            g = cm.terrain_geoms[i]
            if count + max_contacts_hfield(cm.geom_type[g]) <= cap:
                gp, gq = geom_world_pose(m, cm, s, w, g)
                n = collide_geom_hfield(cm.geom_type[g], gp, gq, cm.geom_size[g], cm.terrain_heights, t,
                                        cm.terrain_origin, cm.terrain_spacing, cm.margin, base + count,
                                        cs.points)
                mu = wp.max(cm.geom_friction[g], cm.terrain_friction)
                count += _label(cs, w, base, count, n, cap - count, cm.geom_body[g], -1, mu)
            else:
                cs.overflow[w] = cs.overflow[w] + 1
    for i in range(cm.pair_geom_a.shape[0]):
        ga = cm.pair_geom_a[i]
        gb = cm.pair_geom_b[i]
        if count + max_contacts_pair(cm.geom_type[ga], cm.geom_type[gb]) <= cap:
            pa, qa = geom_world_pose(m, cm, s, w, ga)
            pb, qb = geom_world_pose(m, cm, s, w, gb)
            # cheap bounding-sphere reject before the narrow phase
            ra = wp.length(cm.geom_size[ga]) + cm.margin
            rb = wp.length(cm.geom_size[gb])
            if wp.length(pa - pb) < ra + rb:
                n = collide_geoms(cm.geom_type[ga], pa, qa, cm.geom_size[ga], cm.geom_type[gb], pb, qb,
                                  cm.geom_size[gb], cm.margin, base + count, cs.points)
                mu = wp.max(cm.geom_friction[ga], cm.geom_friction[gb])
                count += _label(cs, w, base, count, n, cap - count, cm.geom_body[ga], cm.geom_body[gb], mu)
        else:
            cs.overflow[w] = cs.overflow[w] + 1
    cs.count[w] = count


@wp.func
def tangent_basis(n: wp.vec3):
    """Two unit tangents completing the unit normal n to a right-handed frame (pure)."""
    e = wp.vec3(1.0, 0.0, 0.0)
    if wp.abs(n[0]) > 0.6:
        e = wp.vec3(0.0, 1.0, 0.0)
    t1 = wp.normalize(wp.cross(n, e))
    return t1, wp.cross(n, t1)


@wp.func
def row_force(p: wp.vec3, d: wp.vec3) -> wp.spatial_vector:
    """Spatial force (about the reference point) of a unit force along d applied at p."""
    return wp.spatial_vector(wp.cross(p, d), d)


@wp.func
def relative_velocity(s: StateArrays, w: int, a: int, b: int) -> wp.spatial_vector:
    """Spatial velocity of a minus b (b = -1: the static world); reads s.body_vel."""
    v = s.body_vel[a, w]
    if b >= 0:
        v = v - s.body_vel[b, w]
    return v


@wp.func
def relative_acceleration(m: ModelArrays, s: StateArrays, w: int, a: int, b: int) -> wp.spatial_vector:
    """True relative spatial acceleration (body_acc carries the -g base offset).
    Reads s.body_acc.
    """
    acc = s.body_acc[a, w]
    if b >= 0:
        acc = acc - s.body_acc[b, w]
    else:
        acc = acc - wp.spatial_vector(wp.vec3(0.0), -m.gravity)
    return acc


@wp.func
def normal_force_at_rest_acc(cm: ContactModel, depth: float, vn: float, dt: float, b: int) -> float:
    """lambda0 of the normal row: the end-of-step spring-damper force before the acceleration
    term, k (depth - dt vn) - d vn. Between two bodies (b >= 0) the spring stops growing at
    pair_max_depth: poses taken from mocap can start with limbs deep inside each other, and
    the full spring would throw them apart in one step."""
    d_spring = depth
    if b >= 0:
        d_spring = wp.min(depth, cm.pair_max_depth)
    return cm.stiffness * d_spring - (cm.stiffness * dt + cm.damping) * vn


@wp.func
def _row_scale(cm: ContactModel, other: int, k_implicit: float) -> float:
    """Against static geometry a row is exact. Between two moving bodies each side is solved
    with the other replaced by a free point mass of inverse mass w (its body mass): the spring
    in series with that mass has lam0 / (1 + K w) and K / (1 + K w), so a light body cannot
    stop a heavy one and the heavy one does not crush the light one."""
    scale = float(1.0)
    if other >= 0:
        scale = 1.0 / (1.0 + k_implicit * cm.body_inv_mass[other])
    return scale


@wp.func
def _row_inertia(f: wp.spatial_vector, k_implicit: float, scale: float) -> wp.spatial_matrix:
    """What one implicit row (force lam0 - K f.A along f) adds to the body's spatial inertia."""
    return wp.outer(f * (k_implicit * scale), f)


@wp.func
def _row_bias(m: ModelArrays, f: wp.spatial_vector, lam0: float, k_implicit: float,
              scale: float) -> wp.spatial_vector:
    """What the row adds to the side's bias force for a force +f on it (body_acc carries the
    -g base offset, hence the a_base term)."""
    a_base = wp.spatial_vector(wp.vec3(0.0), -m.gravity)
    return -f * (lam0 * scale + wp.dot(f * (k_implicit * scale), a_base))


@wp.func
def _apply_row_to_b(m: ModelArrays, cm: ContactModel, s: StateArrays, w: int, a: int, b: int,
                    f: wp.spatial_vector, lam0: float, k_implicit: float):
    """The opposite side of a body-body row: force -(lam0 + K f.A_b) f on b (a held still).
    Writes s.body_IA, s.body_pA of body b.
    """
    if b >= 0:
        scale = _row_scale(cm, a, k_implicit)
        a_base = wp.spatial_vector(wp.vec3(0.0), -m.gravity)
        s.body_IA[b, w] = s.body_IA[b, w] + _row_inertia(f, k_implicit, scale)
        s.body_pA[b, w] = s.body_pA[b, w] + f * (lam0 * scale - wp.dot(f * (k_implicit * scale), a_base))


@wp.func
def add_contact_rows(m: ModelArrays, cm: ContactModel, s: StateArrays, cs: ContactState, w: int, dt: float):
    """Fold every active contact into the body inertias / bias forces (after
    body_inertias_and_bias, before aba_solve).

    Contacts of one body are consecutive (they are generated geom by geom), so the rows of a
    run of contacts on the same body a are summed in registers and written to body_IA once per
    run instead of once per row.
    Reads cs (points, bodies, modes, slide_force), s.body_pos, s.body_vel; adds into s.body_IA, s.body_pA (scratch).
    """
    origin = s.body_pos[w, 0]
    base = w * cm.max_contacts
    kn = (cm.stiffness * dt + cm.damping) * dt
    kt = cm.friction_damping * dt
    run_body = int(-1)
    run_ia = wp.spatial_matrix()
    run_pa = wp.spatial_vector()
    for c in range(cs.count[w]):
        mode = cs.mode[w, c]
        if mode != CONTACT_OFF:
            a = cs.body_a[w, c]
            b = cs.body_b[w, c]
            if a != run_body:
                if run_body >= 0:
                    s.body_IA[run_body, w] = s.body_IA[run_body, w] + run_ia
                    s.body_pA[run_body, w] = s.body_pA[run_body, w] + run_pa
                run_body = a
                run_ia = wp.spatial_matrix()
                run_pa = wp.spatial_vector()
            n = cs.points.normal[base + c]
            p = cs.points.pos[base + c] - origin
            v = relative_velocity(s, w, a, b)
            fn = row_force(p, n)
            vn = wp.dot(fn, v)
            lam0 = normal_force_at_rest_acc(cm, cs.points.depth[base + c], vn, dt, b)
            scale_n = _row_scale(cm, b, kn)
            run_ia = run_ia + _row_inertia(fn, kn, scale_n)
            run_pa = run_pa + _row_bias(m, fn, lam0, kn, scale_n)
            _apply_row_to_b(m, cm, s, w, a, b, fn, lam0, kn)
            t1, t2 = tangent_basis(n)
            f1 = row_force(p, t1)
            f2 = row_force(p, t2)
            if mode == CONTACT_STICK:
                scale_t = _row_scale(cm, b, kt)
                lam1 = -cm.friction_damping * wp.dot(f1, v)
                lam2 = -cm.friction_damping * wp.dot(f2, v)
                run_ia = run_ia + _row_inertia(f1, kt, scale_t) + _row_inertia(f2, kt, scale_t)
                run_pa = run_pa + _row_bias(m, f1, lam1, kt, scale_t) + _row_bias(m, f2, lam2, kt, scale_t)
                _apply_row_to_b(m, cm, s, w, a, b, f1, lam1, kt)
                _apply_row_to_b(m, cm, s, w, a, b, f2, lam2, kt)
            else:
                # sliding: explicit Coulomb force, no implicit part
                sf = cs.slide_force[w, c]
                run_pa = run_pa - f1 * wp.dot(sf, t1) - f2 * wp.dot(sf, t2)
                _apply_row_to_b(m, cm, s, w, a, b, f1, wp.dot(sf, t1), 0.0)
                _apply_row_to_b(m, cm, s, w, a, b, f2, wp.dot(sf, t2), 0.0)
    if run_body >= 0:
        s.body_IA[run_body, w] = s.body_IA[run_body, w] + run_ia
        s.body_pA[run_body, w] = s.body_pA[run_body, w] + run_pa


@wp.func
def tangential_velocity(n: wp.vec3, p: wp.vec3, v: wp.spatial_vector) -> wp.vec3:
    """The component of velocity v orthogonal to the unit normal n (pure)."""
    vp = wp.spatial_bottom(v) + wp.cross(wp.spatial_top(v), p)
    return vp - n * wp.dot(n, vp)


@wp.func
def init_contact_modes(cm: ContactModel, s: StateArrays, cs: ContactState, w: int, dt: float):
    """Before the first solve: a contact starts active if, at its current velocity, it would
    penetrate by the end of the step; it starts sliding (friction set after the first solve)
    if it already slips faster than slip_speed, else sticking.
    Reads cs.points, cs.body_a/b, s.body_pos, s.body_vel; writes cs.mode, cs.slide_force.
    """
    origin = s.body_pos[w, 0]
    base = w * cm.max_contacts
    for c in range(cs.count[w]):
        a = cs.body_a[w, c]
        b = cs.body_b[w, c]
        n = cs.points.normal[base + c]
        p = cs.points.pos[base + c] - origin
        v = relative_velocity(s, w, a, b)
        vn = wp.dot(row_force(p, n), v)
        cs.slide_force[w, c] = wp.vec3(0.0)
        if cs.points.depth[base + c] - dt * vn > 0.0:
            if wp.length(tangential_velocity(n, p, v)) > cm.slip_speed:
                cs.mode[w, c] = CONTACT_SLIDE
            else:
                cs.mode[w, c] = CONTACT_STICK
        else:
            cs.mode[w, c] = CONTACT_OFF


@wp.func
def update_contact_modes(m: ModelArrays, cm: ContactModel, s: StateArrays, cs: ContactState, w: int,
                         dt: float) -> int:
    """After a solve: forces of every contact from the solved accelerations, and the active-set
    changes (pulling normals off, cone violations to sliding, newly penetrating on, sliding
    friction re-scaled to mu times the new normal force). Returns the number of changes.
    Reads cs.points, cs.mu, cs.body_a/b, s.body_pos, s.body_vel, s.body_acc; writes cs.force, cs.mode, cs.slide_force; returns the number of mode changes.
    """
    origin = s.body_pos[w, 0]
    base = w * cm.max_contacts
    kn = (cm.stiffness * dt + cm.damping) * dt
    kt = cm.friction_damping * dt
    changes = int(0)
    for c in range(cs.count[w]):
        a = cs.body_a[w, c]
        b = cs.body_b[w, c]
        n = cs.points.normal[base + c]
        p = cs.points.pos[base + c] - origin
        v = relative_velocity(s, w, a, b)
        acc = relative_acceleration(m, s, w, a, b)
        # Forces are evaluated as the solve applied them. Against static geometry that is the
        # relative acceleration. A body-body row was solved on each side with the other body
        # held still (_row_scale), so the force a received follows from a's own acceleration;
        # the relative one (which the solve never saw) fed back through the sliding force and
        # drove deep self-penetrations to 100 kN and more within one step.
        acc_force = acc
        scale_n = float(1.0)
        scale_t = float(1.0)
        if b >= 0:
            acc_force = relative_acceleration(m, s, w, a, -1)  # a against the static world
            scale_n = _row_scale(cm, b, kn)
            scale_t = _row_scale(cm, b, kt)
        fn = row_force(p, n)
        vn = wp.dot(fn, v)
        lam = scale_n * (normal_force_at_rest_acc(cm, cs.points.depth[base + c], vn, dt, b) - kn * wp.dot(fn, acc_force))
        mode = cs.mode[w, c]
        if mode == CONTACT_OFF:
            if lam > 0.0 and cs.points.depth[base + c] - dt * (vn + dt * wp.dot(fn, acc)) > 0.0:
                cs.mode[w, c] = CONTACT_STICK
                if wp.length(tangential_velocity(n, p, v)) > cm.slip_speed:
                    cs.mode[w, c] = CONTACT_SLIDE
                changes += 1
            cs.force[w, c] = wp.vec3(0.0)
        elif lam <= 0.0:
            cs.mode[w, c] = CONTACT_OFF
            cs.force[w, c] = wp.vec3(0.0)
            cs.slide_force[w, c] = wp.vec3(0.0)
            changes += 1
        else:
            limit = cs.mu[w, c] * lam
            friction = wp.vec3(0.0)
            if mode == CONTACT_STICK:
                t1, t2 = tangent_basis(n)
                f1 = row_force(p, t1)
                f2 = row_force(p, t2)
                phi1 = scale_t * (-cm.friction_damping * wp.dot(f1, v) - kt * wp.dot(f1, acc_force))
                phi2 = scale_t * (-cm.friction_damping * wp.dot(f2, v) - kt * wp.dot(f2, acc_force))
                friction = t1 * phi1 + t2 * phi2
                mag = wp.length(friction)
                if mag > limit:
                    friction = friction * (limit / mag)
                    cs.mode[w, c] = CONTACT_SLIDE
                    cs.slide_force[w, c] = friction
                    changes += 1
            else:
                # Coulomb: mu * lambda_n against the slip (against the previous friction
                # direction when the slip is too slow to have a direction)
                slip = tangential_velocity(n, p, v)
                old = cs.slide_force[w, c]
                # the sliding friction of this solve reverses the slip within the step: the
                # contact sticks (Coulomb friction never reverses a slip)
                slip_next = slip + dt * tangential_velocity(n, p, acc)
                if wp.length(old) > 0.0 and wp.dot(slip_next, slip) < 0.0:
                    cs.mode[w, c] = CONTACT_STICK
                    changes += 1
                direction = wp.vec3(0.0)
                if wp.length(slip) > 1.0e-6:
                    direction = -wp.normalize(slip)
                elif wp.length(old) > 0.0:
                    direction = wp.normalize(old)
                friction = direction * limit
                if wp.length(friction - old) > 0.05 * limit + 1.0e-3:
                    changes += 1
                cs.slide_force[w, c] = friction
            cs.force[w, c] = n * lam + friction
    return changes


@wp.func
def accumulate_body_forces(m: ModelArrays, cm: ContactModel, cs: ContactState, w: int):
    """Reads cs.force, cs.mode, cs.body_a/b; writes cs.body_force (per body, world frame)."""
    for b in range(m.nbody):
        cs.body_force[w, b] = wp.vec3(0.0)
    for c in range(cs.count[w]):
        if cs.mode[w, c] != CONTACT_OFF:
            a = cs.body_a[w, c]
            f = cs.force[w, c]
            cs.body_force[w, a] = cs.body_force[w, a] + f
            b = cs.body_b[w, c]
            if b >= 0:
                cs.body_force[w, b] = cs.body_force[w, b] - f
