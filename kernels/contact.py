"""Contact of one world: candidate generation and the linearly implicit contact model.

Method (docs/contact.md has the derivation and the measurements behind the choice): every
contact is a stiff spring-damper along its normal plus viscous friction along two tangents,
each treated *implicitly*: a row with force direction f (a spatial force (p x d, d) about the
reference point) and force lambda = lambda0 - K f.A, linear in the body's spatial acceleration
A, adds K f f^T to the body's spatial inertia and lambda0 f to its external force before the
articulated-body solve. The ABA then solves the whole articulated system with all contacts at
O(1) extra cost per contact, and a spring of any stiffness stays stable (backward Euler).
Unilateral normals and the Coulomb cone are active-set decisions taken after a solve: a normal
that would pull is dropped and the step is solved again. Friction is a viscous row along each
tangent whose coefficient is the sticking one below the cone and, while sliding, the one that
gives mu * lambda_n at the end-of-step slip; the coefficient each step starts with is
predicted from the previous step's accelerations (s.qacc), so steady sliding and resting
contacts need one solve. A solve whose friction misses Coulomb by more than the tolerance
corrects the coefficients (or, for a resting contact that leaves the cone, projects its
sticking force onto the cone as an explicit force) and solves again (docs/contact.md).

Contacts between two moving bodies use the same rows with the other body's acceleration taken
as zero for the implicit part on each side (exact against static geometry, approximate for
body-body contact).
"""

import warp as wp

from kernels.collision import (ContactOut, collide_geom_hfield, collide_geom_plane, collide_geoms, max_contacts_hfield,
                               max_contacts_pair, max_contacts_plane, storage_index)
from kernels.types import ModelArrays, StateArrays

wp.set_module_options({"enable_backward": False})  # forward simulation only: halves compile time

CONTACT_OFF = wp.constant(0)
CONTACT_STICK = wp.constant(1)
CONTACT_SLIDE = wp.constant(2)
# cs.flags bits, per contact and step
EXPLICIT = wp.constant(1)  # its friction is the explicit cs.slide_force (it left sticking in this step)
REVERSED = wp.constant(2)  # that explicit force reversed the slip: it sticks for the rest of the step


@wp.struct
class ContactModel:
    """Static collision data: which geoms can touch what, and the contact parameters."""

    max_contacts: int  # per world
    margin: float  # m: contacts are generated this far before touching
    stiffness: float  # N/m per contact point
    damping: float  # N s/m per contact point
    friction_damping: float  # N s/m: viscous friction below the Coulomb limit ("stick")
    friction_tolerance: float  # relative miss of mu * lambda_n that a step's first solve accepts
    friction_tolerance_growth: float  # factor on it for each further solve of the step
    pair_max_depth: float  # m: body-body penetration beyond this adds no spring force

    geom_type: wp.array(dtype=int)
    geom_body: wp.array(dtype=int)
    geom_pos: wp.array(dtype=wp.vec3)
    geom_quat: wp.array(dtype=wp.quat)
    geom_size: wp.array(dtype=wp.vec3)
    geom_rbound: wp.array(dtype=float)  # m: radius of a sphere about the geom's centre that holds it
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
    # Per-contact arrays are stored [contact, world] (and body_force [body, world]), as the
    # solver scratch, so that adjacent worlds (the threads of a warp) touch adjacent memory;
    # the Simulator's torch views are their (world, contact) transposes.
    points: ContactOut  # flat [contact, world] (contact_index): witness point on body a, normal from b into a, depth
    body_a: wp.array2d(dtype=int)  # [contact, world]
    body_b: wp.array2d(dtype=int)  # -1: static scene
    mu: wp.array2d(dtype=float)
    mode: wp.array2d(dtype=int)  # CONTACT_OFF / STICK / SLIDE
    force: wp.array2d(dtype=wp.vec3)  # force on body a, world (normal + friction), N
    friction_coef: wp.array2d(dtype=float)  # N s/m: viscous coefficient of the two tangent rows
    slide_force: wp.array2d(dtype=wp.vec3)  # explicit friction force (a contact that left sticking this step)
    flags: wp.array2d(dtype=int)  # EXPLICIT / REVERSED bits of this step
    body_force: wp.array2d(dtype=wp.vec3)  # [body, world] sum of contact forces on the body


@wp.func
def geom_world_pose(m: ModelArrays, cm: ContactModel, s: StateArrays, w: int, g: int):
    """World position and xyzw orientation of geom g; reads s.body_pos, s.body_quat."""
    b = cm.geom_body[g]
    bq = s.body_quat[w, b]
    return s.body_pos[w, b] + wp.quat_rotate(bq, cm.geom_pos[g]), bq * cm.geom_quat[g]


@wp.func
def _point(cs: ContactState, w: int, c: int) -> int:
    """Index of world w's contact c in cs.points (stored [contact, world])."""
    return storage_index(cs.points.worlds, w, c)


@wp.func
def _label(cs: ContactState, w: int, first: int, n: int, room: int, body_a: int,
           body_b: int, mu: float) -> int:
    """Tag the n contacts just written at world w's slots first.. with their bodies.
    Writes cs.body_a, cs.body_b, cs.mu, cs.mode, cs.force, cs.overflow.
    """
    kept = wp.min(n, room)
    for k in range(kept):
        c = first + k
        cs.body_a[c, w] = body_a
        cs.body_b[c, w] = body_b
        cs.mu[c, w] = mu
        cs.mode[c, w] = CONTACT_OFF
        cs.force[c, w] = wp.vec3(0.0)
    if n > kept:
        cs.overflow[w] = cs.overflow[w] + (n - kept)
    return kept


@wp.func
def _detect_static(m: ModelArrays, cm: ContactModel, s: StateArrays, cs: ContactState, w: int,
                   pts: ContactOut) -> int:
    """The first part of detect_contacts: world w's body geoms against the planes and its
    terrain, into its slots from 0; the number of slots used. Clears cs.overflow[w] first.
    A pair is tested only with room for its maximum (collision.max_contacts_*) so the narrow
    phase never writes past this world's slots."""
    cap = cm.max_contacts
    count = int(0)
    cs.overflow[w] = 0
    for p in range(cm.plane_pos.shape[0]):
        for i in range(cm.plane_geoms.shape[0]):
            g = cm.plane_geoms[i]
            if count + max_contacts_plane(cm.geom_type[g]) <= cap:
                gp, gq = geom_world_pose(m, cm, s, w, g)
                n = collide_geom_plane(cm.geom_type[g], gp, gq, cm.geom_size[g], cm.plane_pos[p],
                                       cm.plane_normal[p], cm.margin, count, pts)
                mu = wp.max(cm.geom_friction[g], cm.plane_friction[p])
                count += _label(cs, w, count, n, cap - count, cm.geom_body[g], -1, mu)
            else:
                cs.overflow[w] = cs.overflow[w] + 1
    if cm.has_terrain != 0:
        t = cm.world_terrain[w]
        for i in range(cm.terrain_geoms.shape[0]):
            g = cm.terrain_geoms[i]
            if count + max_contacts_hfield(cm.geom_type[g]) <= cap:
                gp, gq = geom_world_pose(m, cm, s, w, g)
                n = collide_geom_hfield(cm.geom_type[g], gp, gq, cm.geom_size[g], cm.terrain_heights, t,
                                        cm.terrain_origin, cm.terrain_spacing, cm.margin, count, pts)
                mu = wp.max(cm.geom_friction[g], cm.terrain_friction)
                count += _label(cs, w, count, n, cap - count, cm.geom_body[g], -1, mu)
            else:
                cs.overflow[w] = cs.overflow[w] + 1
    return count


@wp.func
def _pair_contacts(m: ModelArrays, cm: ContactModel, s: StateArrays, w: int, i: int, base: int,
                   pts: ContactOut) -> int:
    """The narrow phase of body-body pair i of world w into pts' slots from base; the number
    written (at most max_contacts_pair of its types)."""
    ga = cm.pair_geom_a[i]
    gb = cm.pair_geom_b[i]
    pa, qa = geom_world_pose(m, cm, s, w, ga)
    pb, qb = geom_world_pose(m, cm, s, w, gb)
    n = int(0)
    # cheap bounding-sphere reject before the narrow phase (each sphere holds its geom)
    if wp.length(pa - pb) < cm.geom_rbound[ga] + cm.geom_rbound[gb] + cm.margin:
        n = collide_geoms(cm.geom_type[ga], pa, qa, cm.geom_size[ga], cm.geom_type[gb], pb, qb,
                          cm.geom_size[gb], cm.margin, base, pts)
    return n


@wp.func
def _label_pair(cm: ContactModel, cs: ContactState, w: int, i: int, first: int, n: int) -> int:
    """_label for the n contacts of body-body pair i at world w's slots first.."""
    ga = cm.pair_geom_a[i]
    gb = cm.pair_geom_b[i]
    mu = wp.max(cm.geom_friction[ga], cm.geom_friction[gb])
    return _label(cs, w, first, n, cm.max_contacts - first, cm.geom_body[ga], cm.geom_body[gb], mu)


@wp.func
def _pair_fits(cm: ContactModel, i: int, count: int) -> int:
    """1 when a world with count slots used has room for all that body-body pair i can write
    (the rule of both detection paths, which must agree slot for slot)."""
    need = max_contacts_pair(cm.geom_type[cm.pair_geom_a[i]], cm.geom_type[cm.pair_geom_b[i]])
    return int(count + need <= cm.max_contacts)


@wp.func
def detect_contacts(m: ModelArrays, cm: ContactModel, s: StateArrays, cs: ContactState, w: int):
    """All contact candidates of world w (within the margin) into cs.
    Reads s.body_pos, s.body_quat; writes cs.points, cs.count, cs.overflow and the per-contact labels.
    """
    pts = cs.points  # this world's copy: the narrow phase writes its slots (collision.contact_index)
    pts.world = w
    count = _detect_static(m, cm, s, cs, w, pts)
    for i in range(cm.pair_geom_a.shape[0]):
        if _pair_fits(cm, i, count) != 0:
            n = _pair_contacts(m, cm, s, w, i, count, pts)
            count += _label_pair(cm, cs, w, i, count, n)
        else:
            cs.overflow[w] = cs.overflow[w] + 1
    cs.count[w] = count


@wp.struct
class PairScratch:
    """The body-body narrow phase run a thread per (pair, world) (``step_layout="pairs"``):
    pair i's contacts of world w in slots slot[i] .. slot[i] + max_contacts_pair - 1 of
    points (stored [slot, world] as ContactState's), their number in count[i, w]."""

    points: ContactOut
    slot: wp.array(dtype=int)  # (pairs,) first slot of each pair
    count: wp.array2d(dtype=int)  # [pair, world]


@wp.func
def pair_contacts_into_scratch(m: ModelArrays, cm: ContactModel, s: StateArrays, ps: PairScratch,
                               w: int, i: int):
    """Pair i of world w into its own slots of ps (every pair, whatever room the world has
    left: detect_contacts_from_pairs keeps only those detect_contacts would have tested)."""
    pts = ps.points
    pts.world = w
    ps.count[i, w] = _pair_contacts(m, cm, s, w, i, ps.slot[i], pts)


@wp.func
def detect_contacts_from_pairs(m: ModelArrays, cm: ContactModel, s: StateArrays, cs: ContactState,
                               ps: PairScratch, w: int):
    """detect_contacts with its body-body narrow phase already run into ps: the same contacts in
    the same slots, the same labels and overflow counts."""
    pts = cs.points
    pts.world = w
    count = _detect_static(m, cm, s, cs, w, pts)
    for i in range(cm.pair_geom_a.shape[0]):
        if _pair_fits(cm, i, count) != 0:
            n = ps.count[i, w]
            for k in range(n):
                src = storage_index(ps.points.worlds, w, ps.slot[i] + k)
                dst = storage_index(cs.points.worlds, w, count + k)
                cs.points.pos[dst] = ps.points.pos[src]
                cs.points.normal[dst] = ps.points.normal[src]
                cs.points.depth[dst] = ps.points.depth[src]
            count += _label_pair(cm, cs, w, i, count, n)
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
def _row_to_b(m: ModelArrays, cm: ContactModel, a: int, f: wp.spatial_vector, lam0: float, k_implicit: float):
    """The opposite side of a body-body row: what the force -(lam0 + K f.A_b) f on b (a held
    still) adds to b's inertia and bias force (pure)."""
    scale = _row_scale(cm, a, k_implicit)
    a_base = wp.spatial_vector(wp.vec3(0.0), -m.gravity)
    return _row_inertia(f, k_implicit, scale), f * (lam0 * scale - wp.dot(f * (k_implicit * scale), a_base))


@wp.struct
class ContactRows:
    """The three implicit rows of one contact (normal, then the two tangents) about the
    reference point: force directions, free forces, and the implicit gains of the normal and
    tangent rows (contact_rows)."""

    fn: wp.spatial_vector
    f1: wp.spatial_vector
    f2: wp.spatial_vector
    lam0: float
    lam1: float
    lam2: float
    kn: float
    kt: float


@wp.func
def contact_rows(m: ModelArrays, cm: ContactModel, s: StateArrays, cs: ContactState, w: int, c: int,
                 dt: float, origin: wp.vec3) -> ContactRows:
    """The rows of active contact c (origin: the root body's position, the reference point)."""
    r = ContactRows()
    r.kn = (cm.stiffness * dt + cm.damping) * dt
    b = cs.body_b[c, w]
    n = cs.points.normal[_point(cs, w, c)]
    p = cs.points.pos[_point(cs, w, c)] - origin
    v = relative_velocity(s, w, cs.body_a[c, w], b)
    r.fn = row_force(p, n)
    vn = wp.dot(r.fn, v)
    r.lam0 = normal_force_at_rest_acc(cm, cs.points.depth[_point(cs, w, c)], vn, dt, b)
    # friction: viscous rows along both tangents (coefficient of this contact) plus
    # the explicit force of a contact that left sticking in this step
    t1, t2 = tangent_basis(n)
    r.f1 = row_force(p, t1)
    r.f2 = row_force(p, t2)
    coef = cs.friction_coef[c, w]
    r.kt = coef * dt
    sf = cs.slide_force[c, w]
    r.lam1 = -coef * wp.dot(r.f1, v) + wp.dot(sf, t1)
    r.lam2 = -coef * wp.dot(r.f2, v) + wp.dot(sf, t2)
    return r


@wp.func
def rows_on_a(m: ModelArrays, cm: ContactModel, b: int, r: ContactRows, ia: wp.spatial_matrix,
              pa: wp.spatial_vector):
    """A contact's rows r added to its body a's inertia and bias force (ia, pa; b: its other
    body, -1 for static geometry): the normal row, then both tangent rows; returns the sums."""
    scale_n = _row_scale(cm, b, r.kn)
    ia = ia + _row_inertia(r.fn, r.kn, scale_n)
    pa = pa + _row_bias(m, r.fn, r.lam0, r.kn, scale_n)
    scale_t = _row_scale(cm, b, r.kt)
    ia = ia + _row_inertia(r.f1, r.kt, scale_t) + _row_inertia(r.f2, r.kt, scale_t)
    pa = pa + _row_bias(m, r.f1, r.lam1, r.kt, scale_t) + _row_bias(m, r.f2, r.lam2, r.kt, scale_t)
    return ia, pa


@wp.func
def rows_on_b(m: ModelArrays, cm: ContactModel, a: int, r: ContactRows, ia: wp.spatial_matrix,
              pa: wp.spatial_vector):
    """A body-body contact's rows r on its body b (ia, pa: b's inertia and bias force; a: its
    body a), row by row in the order normal, tangent 1, tangent 2; returns the sums."""
    i0, p0 = _row_to_b(m, cm, a, r.fn, r.lam0, r.kn)
    ia = ia + i0
    pa = pa + p0
    i1, p1 = _row_to_b(m, cm, a, r.f1, r.lam1, r.kt)
    ia = ia + i1
    pa = pa + p1
    i2, p2 = _row_to_b(m, cm, a, r.f2, r.lam2, r.kt)
    ia = ia + i2
    pa = pa + p2
    return ia, pa


@wp.func
def add_contact_rows(m: ModelArrays, cm: ContactModel, s: StateArrays, cs: ContactState, w: int, dt: float):
    """Fold every active contact into the body inertias / bias forces (after
    body_inertias_and_bias, before aba_solve).

    Contacts of one body are consecutive (they are generated geom by geom), so the rows of a
    run of contacts on the same body a are summed in registers and written to body_IA once per
    run instead of once per row.
    Reads cs (points, bodies, modes, friction_coef, slide_force), s.body_pos, s.body_vel; adds into s.body_IA, s.body_pA (scratch).
    """
    origin = s.body_pos[w, 0]
    run_body = int(-1)
    run_ia = wp.spatial_matrix()
    run_pa = wp.spatial_vector()
    for c in range(cs.count[w]):
        mode = cs.mode[c, w]
        if mode != CONTACT_OFF:
            a = cs.body_a[c, w]
            b = cs.body_b[c, w]
            if a != run_body:
                if run_body >= 0:
                    s.body_IA[run_body, w] = s.body_IA[run_body, w] + run_ia
                    s.body_pA[run_body, w] = s.body_pA[run_body, w] + run_pa
                run_body = a
                run_ia = wp.spatial_matrix()
                run_pa = wp.spatial_vector()
            r = contact_rows(m, cm, s, cs, w, c, dt, origin)
            run_ia, run_pa = rows_on_a(m, cm, b, r, run_ia, run_pa)
            if b >= 0:
                ia_b, pa_b = rows_on_b(m, cm, a, r, s.body_IA[b, w], s.body_pA[b, w])
                s.body_IA[b, w] = ia_b
                s.body_pA[b, w] = pa_b
    if run_body >= 0:
        s.body_IA[run_body, w] = s.body_IA[run_body, w] + run_ia
        s.body_pA[run_body, w] = s.body_pA[run_body, w] + run_pa


@wp.func
def tangential_velocity(n: wp.vec3, p: wp.vec3, v: wp.spatial_vector) -> wp.vec3:
    """The component of velocity v orthogonal to the unit normal n (pure)."""
    vp = wp.spatial_bottom(v) + wp.cross(wp.spatial_top(v), p)
    return vp - n * wp.dot(n, vp)


@wp.func
def evaluate_contact(m: ModelArrays, cm: ContactModel, s: StateArrays, cs: ContactState, w: int, c: int,
                     dt: float):
    """Normal force and viscous-row friction force of contact c for the body accelerations in
    s.body_acc, with the contact's friction coefficient, and its slip now and at the end of
    the step. Body-body rows are evaluated as the solve applied them to body a: from a's own
    acceleration and the series scale (_row_scale), not from the relative acceleration, which
    the solve never saw (that mismatch once drove deep self-penetrations to 100 kN and more).
    Reads cs.points, cs.body_a/b, cs.friction_coef, s.body_pos, s.body_vel, s.body_acc;
    returns (lambda_n, friction of the rows, slip, end-of-step slip, end-of-step slip as the
    rows see it, inverse mass of body b or 0 against static geometry)."""
    origin = s.body_pos[w, 0]
    a = cs.body_a[c, w]
    b = cs.body_b[c, w]
    n = cs.points.normal[_point(cs, w, c)]
    p = cs.points.pos[_point(cs, w, c)] - origin
    v = relative_velocity(s, w, a, b)
    acc = relative_acceleration(m, s, w, a, b)
    coef = cs.friction_coef[c, w]
    kn = (cm.stiffness * dt + cm.damping) * dt
    acc_force = acc
    scale_n = float(1.0)
    inv_mass_b = float(0.0)
    if b >= 0:
        acc_force = relative_acceleration(m, s, w, a, -1)  # a against the static world
        scale_n = _row_scale(cm, b, kn)
        inv_mass_b = cm.body_inv_mass[b]
    fn = row_force(p, n)
    vn = wp.dot(fn, v)
    lam = scale_n * (normal_force_at_rest_acc(cm, cs.points.depth[_point(cs, w, c)], vn, dt, b) - kn * wp.dot(fn, acc_force))
    slip_row = tangential_velocity(n, p, v + acc_force * dt)
    friction = slip_row * (-_effective_coef(coef, inv_mass_b, dt))
    return lam, friction, tangential_velocity(n, p, v), tangential_velocity(n, p, v + acc * dt), slip_row, inv_mass_b


@wp.func
def _effective_coef(coef: float, inv_mass_b: float, dt: float) -> float:
    """Force per unit of row slip of a tangent row of coefficient coef: against a moving body
    b the row is in series with b's mass (_row_scale) (pure)."""
    return coef / (1.0 + coef * dt * inv_mass_b)


@wp.func
def _coef_of_effective(cm: ContactModel, effective: float, inv_mass_b: float, dt: float) -> float:
    """Inverse of _effective_coef, capped at the sticking coefficient (also when body b is too
    light to carry that much friction at any coefficient) (pure)."""
    den = 1.0 - effective * dt * inv_mass_b
    coef = cm.friction_damping
    if den > 0.0:
        coef = wp.min(coef, effective / den)
    return coef


@wp.func
def coulomb_coef(cm: ContactModel, limit: float, slip: wp.vec3, slip_row: wp.vec3, inv_mass_b: float,
                 dt: float) -> float:
    """Friction coefficient of a contact that ends the step slipping at slip_row: the sticking
    one, unless that would exceed the cone (limit = mu * lambda_n), in which case the one that
    gives exactly the limit at that slip. A slip that reverses within the step means the
    contact stops: sticking (pure)."""
    coef = cm.friction_damping
    speed = wp.length(slip_row)
    if wp.dot(slip_row, slip) > 0.0 and _effective_coef(coef, inv_mass_b, dt) * speed > limit:
        coef = _coef_of_effective(cm, wp.max(limit, 0.0) / speed, inv_mass_b, dt)
    return coef


@wp.func
def sliding_coef(cm: ContactModel, limit: float, mag: float, slip: wp.vec3, slip_row: wp.vec3, inv_mass_b: float,
                 dt: float) -> float:
    """The friction coefficient that brings a contact whose rows gave friction mag (at end slip
    slip_row, from slip at the start) to the limit, by the one-contact model v_end = v_free /
    (1 + sigma): sigma = coef dt / m_eff is estimated from the slip the solve removed, so a
    higher coefficient also slowing the slip is accounted for (a plain ratio limit / mag is
    not enough where friction dominates the contact's motion). The sticking coefficient when
    no sliding coefficient reaches the limit (the contact stops within the step) (pure)."""
    speed = wp.length(slip_row)
    sigma = wp.max(wp.length(slip) - speed, 0.0) / wp.max(speed, 1.0e-6)
    held = 1.0 - sigma * (limit / wp.max(mag, 1.0e-9) - 1.0)
    coef = cm.friction_damping
    if held > 0.0:
        coef = _coef_of_effective(cm, limit / wp.max(speed, 1.0e-6) / held, inv_mass_b, dt)
    return coef


@wp.func
def _set_coef(cm: ContactModel, cs: ContactState, w: int, c: int, coef: float):
    """Store a viscous friction coefficient (no explicit force) and the mode it means."""
    cs.friction_coef[c, w] = coef
    cs.slide_force[c, w] = wp.vec3(0.0)
    cs.flags[c, w] = cs.flags[c, w] & ~EXPLICIT
    if coef >= cm.friction_damping:
        cs.mode[c, w] = CONTACT_STICK
    else:
        cs.mode[c, w] = CONTACT_SLIDE


@wp.func
def init_contact_modes(m: ModelArrays, cm: ContactModel, s: StateArrays, cs: ContactState, w: int, dt: float):
    """Before the first solve (s.body_acc holds the accelerations of the previous step's qacc,
    body_accelerations_from_qacc): a contact starts active if, at its current velocity, it
    would penetrate by the end of the step. Its friction coefficient is coulomb_coef of the
    normal force and end-of-step slip that the previous accelerations predict: a contact that
    kept sliding in steady motion starts with the coefficient that gives mu * lambda_n, a
    resting or stopping one sticks.
    Reads cs.points, cs.body_a/b, cs.mu, s.body_pos, s.body_vel, s.body_acc; writes cs.mode, cs.friction_coef, cs.slide_force, cs.flags.
    """
    origin = s.body_pos[w, 0]
    for c in range(cs.count[w]):
        n = cs.points.normal[_point(cs, w, c)]
        p = cs.points.pos[_point(cs, w, c)] - origin
        v = relative_velocity(s, w, cs.body_a[c, w], cs.body_b[c, w])
        vn = wp.dot(row_force(p, n), v)
        cs.flags[c, w] = 0
        _set_coef(cm, cs, w, c, cm.friction_damping)
        if cs.points.depth[_point(cs, w, c)] - dt * vn > 0.0:
            lam, _friction, slip, _slip_end, slip_row, inv_mass_b = evaluate_contact(m, cm, s, cs, w, c, dt)
            _set_coef(cm, cs, w, c, coulomb_coef(cm, cs.mu[c, w] * lam, slip, slip_row, inv_mass_b, dt))
        else:
            cs.mode[c, w] = CONTACT_OFF


@wp.func
def update_contact_mode(m: ModelArrays, cm: ContactModel, s: StateArrays, cs: ContactState, w: int, c: int,
                        dt: float, last: int, tolerance: float, origin: wp.vec3) -> int:
    """update_contact_modes of contact c (origin: the root body's position): 1 if it changed."""
    changes = int(0)
    n = cs.points.normal[_point(cs, w, c)]
    lam, friction, slip, slip_end, slip_row, inv_mass_b = evaluate_contact(m, cm, s, cs, w, c, dt)
    friction = friction + cs.slide_force[c, w]
    mode = cs.mode[c, w]
    flags = cs.flags[c, w]
    limit = cs.mu[c, w] * lam
    if mode == CONTACT_OFF:
        p = cs.points.pos[_point(cs, w, c)] - origin
        v = relative_velocity(s, w, cs.body_a[c, w], cs.body_b[c, w])
        acc = relative_acceleration(m, s, w, cs.body_a[c, w], cs.body_b[c, w])
        fn = row_force(p, n)
        if lam > 0.0 and cs.points.depth[_point(cs, w, c)] - dt * (wp.dot(fn, v) + dt * wp.dot(fn, acc)) > 0.0:
            _set_coef(cm, cs, w, c, coulomb_coef(cm, 0.0, slip, slip_row, inv_mass_b, dt))
            changes += 1
        cs.force[c, w] = wp.vec3(0.0)
    elif lam <= 0.0:
        cs.mode[c, w] = CONTACT_OFF
        cs.force[c, w] = wp.vec3(0.0)
        changes += 1
    else:
        mag = wp.length(friction)
        slack = tolerance * limit + 1.0e-3  # N
        if mode == CONTACT_STICK:
            if mag > limit + slack and (flags & REVERSED) == 0:
                coef = sliding_coef(cm, limit, mag, slip, slip_row, inv_mass_b, dt)
                moving = wp.length(slip) > 2.0 * wp.length(slip_row)
                if (moving or last != 0) and coef < cm.friction_damping:
                    # the solve stopped a moving contact: the slip it removed tells the
                    # contact's mass (sliding_coef), and the viscous coefficient follows:
                    # implicit, so safe with several contacts on one body and in the last
                    # solve of the step
                    _set_coef(cm, cs, w, c, coef)
                    changes += 1
                elif last == 0:
                    # a resting contact: its sticking force projected onto the cone is its
                    # Coulomb force (along the sticking force and smaller, it cannot reverse
                    # the slip of that contact alone)
                    cs.mode[c, w] = CONTACT_SLIDE
                    cs.friction_coef[c, w] = 0.0
                    cs.slide_force[c, w] = friction * (limit / mag)
                    cs.flags[c, w] = flags | EXPLICIT
                    changes += 1
        elif (flags & EXPLICIT) == 0:
            if wp.abs(mag - limit) > slack:
                _set_coef(cm, cs, w, c, sliding_coef(cm, limit, mag, slip, slip_row, inv_mass_b, dt))
                changes += 1
        else:
            sf = cs.slide_force[c, w]
            if wp.dot(sf, slip_end) > 0.0:
                cs.flags[c, w] = flags | REVERSED
                _set_coef(cm, cs, w, c, cm.friction_damping)
                changes += 1
            elif wp.abs(mag - limit) > slack:
                cs.slide_force[c, w] = sf * (limit / wp.max(mag, 1.0e-9))
                changes += 1
        cs.force[c, w] = n * lam + friction
    return changes


@wp.func
def update_contact_modes(m: ModelArrays, cm: ContactModel, s: StateArrays, cs: ContactState, w: int,
                         dt: float, last: int, tolerance: float) -> int:
    """After a solve: the force of every contact as the solve applied it, and the changes for
    the next solve; returns their number. A solve is accepted when no normal switches and every
    friction force is within ``tolerance`` (relative) of what Coulomb asks:
    - a normal that would pull is switched off; a newly penetrating one is switched on (without
      friction if it slips: its force in a solve without it overestimates what it carries);
    - a sticking contact beyond the cone slides: with the viscous coefficient that gives the
      limit (sliding_coef) if the solve stopped it from moving, or with its sticking force
      projected onto the cone as an explicit force if it was resting;
    - a viscous sliding contact whose force misses mu * lambda_n gets a new coefficient
      (sliding_coef); one that no sliding coefficient can bring to the limit sticks;
    - an explicit sliding force that the solve found to push along the end-of-step slip (it
      reversed the slip) sticks for the rest of the step; one off the cone by more than the
      tolerance is re-scaled.
    ``last`` (1: the next solve is the step's last) allows no new explicit force, so that an
    unchecked explicit force is never accepted.
    Reads cs.points, cs.mu, cs.body_a/b, cs.friction_coef, cs.slide_force, cs.flags, s.body_pos, s.body_vel, s.body_acc; writes cs.force, cs.mode, cs.friction_coef, cs.slide_force, cs.flags; returns the number of changes.
    """
    origin = s.body_pos[w, 0]
    changes = int(0)
    for c in range(cs.count[w]):
        changes += update_contact_mode(m, cm, s, cs, w, c, dt, last, tolerance, origin)
    return changes


@wp.func
def accumulate_body_forces(m: ModelArrays, cm: ContactModel, cs: ContactState, w: int):
    """Reads cs.force, cs.mode, cs.body_a/b; writes cs.body_force (per body, world frame)."""
    for b in range(m.nbody):
        cs.body_force[b, w] = wp.vec3(0.0)
    for c in range(cs.count[w]):
        if cs.mode[c, w] != CONTACT_OFF:
            a = cs.body_a[c, w]
            f = cs.force[c, w]
            cs.body_force[a, w] = cs.body_force[a, w] + f
            b = cs.body_b[c, w]
            if b >= 0:
                cs.body_force[b, w] = cs.body_force[b, w] - f
