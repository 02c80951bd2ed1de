"""Narrow-phase collision detection as ``@wp.func`` helpers (no allocation, fixed output counts).

Every ``collide_<a>_<b>`` function tests geom A (a body geom: sphere, capsule or box, pose given
as world position + xyzw quaternion, size per ``warp_sim.model`` layout: sphere ``(r, 0, 0)``,
capsule ``(r, half length, 0)`` along its local z, box half extents) against B (plane,
heightfield or another primitive) and writes at most ``MAX_CONTACTS[(a, b)]`` contacts into the
caller's :class:`ContactOut` arrays at slots ``base, base + 1, ...``; it returns the number ``n`` written (slots past
``base + n - 1`` are left untouched). The caller must have room for the pair's maximum at
``base``. Contacts are packed: only those with ``depth > -margin`` are written. Slots are the
world ``out.world``'s; ``contact_index`` maps a slot to its place in the arrays ([contact, world]),
so ``out.pos[k]`` below reads ``out.pos[contact_index(out, k)]`` when ``out.worlds > 1``.

Contact semantics (world frame), for ``out: ContactOut``:

* ``out.pos[k]``: witness point on A's surface (A's deepest point into B); for the end-sphere
  contacts of capsule-box it is on the end sphere, which can lie just inside the capsule.
* ``out.normal[k]``: unit normal pointing from B into A (the direction A must move to separate).
* ``out.depth[k]``: penetration along the normal, ``> 0`` when penetrating, in ``(-margin, 0]``
  when within the margin but separated. The matching witness on B is
  ``out.pos[k] + out.normal[k] * out.depth[k]``; ``swap_contacts`` turns an (A, B) result into a
  (B, A) one in place.

Quaternions must be unit. Planes are infinite (given by a point and a normal, which need not
be unit). Heightfields follow
``kernels.terrain`` (clamped outside the grid). Approximations are documented per function;
``collide_geoms`` / ``collide_geom_plane`` / ``collide_geom_hfield`` dispatch on model geom
types.
"""

from __future__ import annotations

import warp as wp

from kernels.layout import GEOM_BOX, GEOM_CAPSULE, GEOM_SPHERE
from kernels.terrain import hfield_query

wp.set_module_options({"enable_backward": False})  # forward simulation only: halves compile time


# maximum contacts written per pair (A, B)
MAX_CONTACTS = {
    ("sphere", "plane"): 1, ("capsule", "plane"): 2, ("box", "plane"): 4,
    ("sphere", "hfield"): 1, ("capsule", "hfield"): 3, ("box", "hfield"): 13,
    ("sphere", "sphere"): 1, ("sphere", "capsule"): 1, ("capsule", "capsule"): 2,
    ("sphere", "box"): 1, ("capsule", "box"): 2, ("box", "box"): 8,
}
MAX_CONTACTS_PRIMITIVE_PAIR = wp.constant(8)  # max over collide_geoms pairs
MAX_CONTACTS_PLANE = wp.constant(4)  # max over collide_geom_plane
MAX_CONTACTS_HFIELD = wp.constant(13)  # max over collide_geom_hfield


# The same table per geom type, so that a caller reserves room for what a pair can write and
# not for the largest pair: a capsule against the floor needs 2 slots, not a box's 4.
@wp.func
def max_contacts_plane(type_a: int) -> int:
    """MAX_CONTACTS[(type_a, "plane")] (0 for unsupported types) (pure)."""
    n = int(0)
    if type_a == GEOM_SPHERE:
        n = 1
    elif type_a == GEOM_CAPSULE:
        n = 2
    elif type_a == GEOM_BOX:
        n = 4
    return n


@wp.func
def max_contacts_hfield(type_a: int) -> int:
    """MAX_CONTACTS[(type_a, "hfield")] (0 for unsupported types) (pure)."""
    n = int(0)
    if type_a == GEOM_SPHERE:
        n = 1
    elif type_a == GEOM_CAPSULE:
        n = 3
    elif type_a == GEOM_BOX:
        n = 13
    return n


@wp.func
def max_contacts_pair(type_a: int, type_b: int) -> int:
    """MAX_CONTACTS of a primitive pair, either order (pure)."""
    lo = wp.min(type_a, type_b)
    hi = wp.max(type_a, type_b)
    n = int(0)
    if lo == GEOM_SPHERE and (hi == GEOM_SPHERE or hi == GEOM_CAPSULE or hi == GEOM_BOX):
        n = 1
    elif lo == GEOM_CAPSULE and (hi == GEOM_CAPSULE or hi == GEOM_BOX):
        n = 2
    elif lo == GEOM_BOX and hi == GEOM_BOX:
        n = 8
    return n



@wp.struct
class ContactOut:
    """Where the narrow phase writes its contacts (flat slots, world frame)."""

    pos: wp.array(dtype=wp.vec3)  # witness point on A
    normal: wp.array(dtype=wp.vec3)  # unit, from B into A
    depth: wp.array(dtype=float)  # penetration along normal, > 0 when penetrating
    # storage [contact, world] (contact_index): a world's slot k is stored at k * worlds + world,
    # so that adjacent worlds (the threads of a warp) touch adjacent memory. The caller sets
    # world on its own copy of the struct; worlds 0 (a struct left at its defaults) counts as 1.
    worlds: int
    world: int


_EPS = wp.constant(1.0e-9)
_GOLDEN_ITERS = wp.constant(24)  # golden-section steps for capsule-box: bracket 0.618^24 ~ 1e-5


# --------------------------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------------------------
@wp.func
def storage_index(worlds: int, world: int, slot: int) -> int:
    """Where contact slot ``slot`` of world ``world`` lies in arrays of ``worlds`` worlds stored
    [contact, world] (worlds 0 counts as 1)."""
    return slot * wp.max(worlds, 1) + world


@wp.func
def contact_index(out: ContactOut, slot: int) -> int:
    """Storage index of slot ``slot`` of world ``out.world``."""
    return storage_index(out.worlds, out.world, slot)


@wp.func
def _emit(pos: wp.vec3, normal: wp.vec3, depth: float, margin: float, slot: int,
          out: ContactOut) -> int:
    """Write one contact into out at slot if depth > -margin; returns 1 if written."""
    if depth > -margin:
        i = contact_index(out, slot)
        out.pos[i] = pos
        out.normal[i] = normal
        out.depth[i] = depth
        return 1
    return 0


@wp.func
def _sign(x: float) -> float:
    """+1 for x >= 0, else -1."""
    return wp.where(x >= 0.0, 1.0, -1.0)


@wp.func
def _capsule_ends(pos: wp.vec3, quat: wp.quat, half_length: float):
    """World centres of a capsule's two end spheres."""
    axis = wp.quat_rotate(quat, wp.vec3(0.0, 0.0, half_length))
    return pos - axis, pos + axis


@wp.func
def _mat_col(m: wp.mat33, i: int) -> wp.vec3:
    """Column i of m."""
    return wp.vec3(m[0, i], m[1, i], m[2, i])


@wp.func
def swap_contacts(base: int, n: int, out: ContactOut):
    """Turn n contacts of pair (A, B) at base into contacts of pair (B, A), in place."""
    for k in range(n):
        s = contact_index(out, base + k)
        nrm = out.normal[s]
        out.pos[s] = out.pos[s] + nrm * out.depth[s]
        out.normal[s] = -nrm


@wp.func
def closest_point_segment(p: wp.vec3, a: wp.vec3, b: wp.vec3) -> wp.vec3:
    """Closest point to p on segment [a, b] (a point if a == b)."""
    d = b - a
    t = wp.clamp(wp.dot(p - a, d) / wp.max(wp.dot(d, d), _EPS), 0.0, 1.0)
    return a + d * t


@wp.func
def closest_points_segments(p1: wp.vec3, q1: wp.vec3, p2: wp.vec3, q2: wp.vec3):
    """Closest points (c1 on [p1, q1], c2 on [p2, q2]); parallel segments get one valid pair."""
    d1 = q1 - p1
    d2 = q2 - p2
    r = p1 - p2
    a = wp.dot(d1, d1)
    e = wp.dot(d2, d2)
    f = wp.dot(d2, r)
    c = wp.dot(d1, r)
    b = wp.dot(d1, d2)
    s = float(0.0)
    t = float(0.0)
    if a <= _EPS:
        t = wp.clamp(f / wp.max(e, _EPS), 0.0, 1.0)
    elif e <= _EPS:
        s = wp.clamp(-c / a, 0.0, 1.0)
    else:
        denom = a * e - b * b
        if denom > 1.0e-7 * a * e:
            s = wp.clamp((b * f - c * e) / denom, 0.0, 1.0)
        t = (b * s + f) / e
        if t < 0.0:
            t = 0.0
            s = wp.clamp(-c / a, 0.0, 1.0)
        elif t > 1.0:
            t = 1.0
            s = wp.clamp((b - c) / a, 0.0, 1.0)
    return p1 + d1 * s, p2 + d2 * t


@wp.func
def _box_sdf_local(p: wp.vec3, h: wp.vec3) -> float:
    """Signed distance of local point p to a box of half extents h (exact, convex in p)."""
    q = wp.vec3(wp.abs(p[0]) - h[0], wp.abs(p[1]) - h[1], wp.abs(p[2]) - h[2])
    outside = wp.length(wp.vec3(wp.max(q[0], 0.0), wp.max(q[1], 0.0), wp.max(q[2], 0.0)))
    return outside + wp.min(wp.max(q[0], wp.max(q[1], q[2])), 0.0)


@wp.func
def _box_closest_local(p: wp.vec3, h: wp.vec3):
    """(signed distance, outward unit normal at the closest surface point), box-local frame.

    Outside: the normal points from the closest surface point to p. Inside: the normal of the
    nearest face (ties broken x, y, z in that order).
    """
    q = wp.vec3(wp.clamp(p[0], -h[0], h[0]), wp.clamp(p[1], -h[1], h[1]),
                wp.clamp(p[2], -h[2], h[2]))
    diff = p - q
    dist = wp.length(diff)
    sd = dist
    n = diff / wp.max(dist, _EPS)
    if dist <= _EPS:
        # inside: nearest face
        best = h[0] - wp.abs(p[0])
        axis = int(0)
        for i in range(1, 3):
            gap = h[i] - wp.abs(p[i])
            if gap < best:
                best = gap
                axis = i
        n = wp.vec3(0.0)
        n[axis] = _sign(p[axis])
        sd = -best
    return sd, n


# --------------------------------------------------------------------------------------------
# vs plane
# --------------------------------------------------------------------------------------------
@wp.func
def collide_sphere_plane(a_pos: wp.vec3, a_quat: wp.quat, a_size: wp.vec3, plane_pos: wp.vec3,
                         plane_normal: wp.vec3, margin: float, base: int,
                         out: ContactOut) -> int:
    """Sphere vs infinite plane: 1 contact."""
    n = wp.normalize(plane_normal)
    r = a_size[0]
    depth = r - wp.dot(a_pos - plane_pos, n)
    return _emit(a_pos - n * r, n, depth, margin, base, out)


@wp.func
def collide_capsule_plane(a_pos: wp.vec3, a_quat: wp.quat, a_size: wp.vec3, plane_pos: wp.vec3,
                          plane_normal: wp.vec3, margin: float, base: int,
                          out: ContactOut) -> int:
    """Capsule vs infinite plane: up to 2 contacts (its two end spheres; exact for a plane)."""
    n = wp.normalize(plane_normal)
    r = a_size[0]
    e0, e1 = _capsule_ends(a_pos, a_quat, a_size[1])
    k = _emit(e0 - n * r, n, r - wp.dot(e0 - plane_pos, n), margin, base,
              out)
    k += _emit(e1 - n * r, n, r - wp.dot(e1 - plane_pos, n), margin, base + k,
               out)
    return k


@wp.func
def collide_box_plane(a_pos: wp.vec3, a_quat: wp.quat, a_size: wp.vec3, plane_pos: wp.vec3,
                      plane_normal: wp.vec3, margin: float, base: int,
                      out: ContactOut) -> int:
    """Box vs infinite plane: up to 4 contacts, the corners within margin on the plane's side of
    the box centre, the first 4 in corner order (x fastest), as MuJoCo's mjc_PlaneBox. A corner
    on the far side is never the deepest: a resting box gets its 4 bottom corners, not also the
    top ones that a margin deeper than the box (a toe box 4 cm high, margin 5 cm) would reach."""
    n = wp.normalize(plane_normal)
    k = int(0)
    for i in range(8):
        local = wp.vec3(a_size[0] * float((i & 1) * 2 - 1), a_size[1] * float(((i >> 1) & 1) * 2 - 1),
                        a_size[2] * float(((i >> 2) & 1) * 2 - 1))
        offset = wp.quat_rotate(a_quat, local)
        if wp.dot(offset, n) <= 0.0 and k < 4:
            corner = a_pos + offset
            k += _emit(corner, n, -wp.dot(corner - plane_pos, n), margin, base + k, out)
    return k


# --------------------------------------------------------------------------------------------
# vs heightfield
# --------------------------------------------------------------------------------------------
@wp.func
def _sphere_hfield_point(center: wp.vec3, r: float, heights: wp.array3d(dtype=float), terrain: int,
                         origin: wp.vec2, spacing: float, margin: float, slot: int,
                         out: ContactOut) -> int:
    """One sphere (centre, r) against the heightfield plane under it; writes at most 1 contact into out."""
    # plane of the triangle under the centre; distance along that plane's normal
    h, n = hfield_query(heights, terrain, origin, spacing, center[0], center[1])
    dist = (center[2] - h) * n[2]
    return _emit(center - n * r, n, r - dist, margin, slot, out)


@wp.func
def collide_sphere_hfield(a_pos: wp.vec3, a_quat: wp.quat, a_size: wp.vec3,
                          heights: wp.array3d(dtype=float), terrain: int, origin: wp.vec2,
                          spacing: float, margin: float, base: int,
                          out: ContactOut) -> int:
    """Sphere vs heightfield: 1 contact, the centre against the plane of the triangle under it
    (depth = radius - signed distance of the centre to that plane, normal = its normal).

    Approximation: only the triangle under the centre is seen. The heightfield is a function of
    xy, so a sphere can never pass down through the ground: any centre below the surface is
    reported (depth > radius) and pushed up. A vertical step is a steep one-cell ramp; a sphere
    moving sideways into it feels it once its centre is over the ramp cells, then with a normal
    pointing away from the step (and up); until then its side can overlap the riser by up to
    its radius. With per-step displacement below the grid spacing the centre cannot skip the
    ramp cells; if it does, it lands inside the upper step and is popped up onto it, never
    through. Use spacing <= radius (0.05 m for humanoid feet and hands).
    """
    return _sphere_hfield_point(a_pos, a_size[0], heights, terrain, origin, spacing, margin, base,
                                out)


@wp.func
def collide_capsule_hfield(a_pos: wp.vec3, a_quat: wp.quat, a_size: wp.vec3,
                           heights: wp.array3d(dtype=float), terrain: int, origin: wp.vec2,
                           spacing: float, margin: float, base: int,
                           out: ContactOut) -> int:
    """Capsule vs heightfield: up to 3 contacts, spheres at both ends and at the middle."""
    r = a_size[0]
    e0, e1 = _capsule_ends(a_pos, a_quat, a_size[1])
    k = _sphere_hfield_point(e0, r, heights, terrain, origin, spacing, margin, base,
                             out)
    k += _sphere_hfield_point(a_pos, r, heights, terrain, origin, spacing, margin, base + k,
                              out)
    k += _sphere_hfield_point(e1, r, heights, terrain, origin, spacing, margin, base + k,
                              out)
    return k


@wp.func
def collide_box_hfield(a_pos: wp.vec3, a_quat: wp.quat, a_size: wp.vec3,
                       heights: wp.array3d(dtype=float), terrain: int, origin: wp.vec2,
                       spacing: float, margin: float, base: int,
                       out: ContactOut) -> int:
    """Box vs heightfield: up to 13 point contacts.

    Samples: the 8 corners, plus the centre and the 4 edge midpoints of the bottom-most face
    (the face whose outward normal is closest to world -z), each tested against the plane of
    the triangle under it. Terrain bumps narrower than the sample spacing can poke into a face.
    """
    # bottom-most face: local axis most aligned with world down, and its sign
    down = wp.quat_rotate_inv(a_quat, wp.vec3(0.0, 0.0, -1.0))
    axis = int(0)
    for j in range(1, 3):
        if wp.abs(down[j]) > wp.abs(down[axis]):
            axis = j
    face = wp.vec3(0.0)
    face[axis] = a_size[axis] * _sign(down[axis])
    k = int(0)
    for i in range(13):
        local = wp.vec3(face[0], face[1], face[2])
        if i < 8:
            local = wp.vec3(a_size[0] * float((i & 1) * 2 - 1),
                            a_size[1] * float(((i >> 1) & 1) * 2 - 1),
                            a_size[2] * float(((i >> 2) & 1) * 2 - 1))
        elif i > 8:
            m = i - 9  # edge midpoints: -/+ along the face's first, then second tangent axis
            t = (axis + 1 + m // 2) % 3
            local[t] = a_size[t] * float((m & 1) * 2 - 1)
        p = a_pos + wp.quat_rotate(a_quat, local)
        h, n = hfield_query(heights, terrain, origin, spacing, p[0], p[1])
        k += _emit(p, n, -(p[2] - h) * n[2], margin, base + k, out)
    return k


# --------------------------------------------------------------------------------------------
# primitive vs primitive
# --------------------------------------------------------------------------------------------
@wp.func
def _spheres(ca: wp.vec3, ra: float, cb: wp.vec3, rb: float, margin: float, slot: int,
             out: ContactOut) -> int:
    """Sphere (ca, ra) vs sphere (cb, rb); writes at most 1 contact into out."""
    d = ca - cb
    dist = wp.length(d)
    # coincident centres: any direction is valid, pick world +z
    n = wp.where(dist > _EPS, d / wp.max(dist, _EPS), wp.vec3(0.0, 0.0, 1.0))
    return _emit(ca - n * ra, n, ra + rb - dist, margin, slot, out)


@wp.func
def collide_sphere_sphere(a_pos: wp.vec3, a_quat: wp.quat, a_size: wp.vec3, b_pos: wp.vec3,
                          b_quat: wp.quat, b_size: wp.vec3, margin: float, base: int,
                          out: ContactOut) -> int:
    """Sphere vs sphere: 1 contact (exact)."""
    return _spheres(a_pos, a_size[0], b_pos, b_size[0], margin, base, out)


@wp.func
def collide_sphere_capsule(a_pos: wp.vec3, a_quat: wp.quat, a_size: wp.vec3, b_pos: wp.vec3,
                           b_quat: wp.quat, b_size: wp.vec3, margin: float, base: int,
                           out: ContactOut) -> int:
    """Sphere vs capsule: 1 contact (exact)."""
    b0, b1 = _capsule_ends(b_pos, b_quat, b_size[1])
    cb = closest_point_segment(a_pos, b0, b1)
    return _spheres(a_pos, a_size[0], cb, b_size[0], margin, base, out)


@wp.func
def collide_capsule_capsule(a_pos: wp.vec3, a_quat: wp.quat, a_size: wp.vec3, b_pos: wp.vec3,
                            b_quat: wp.quat, b_size: wp.vec3, margin: float, base: int,
                            out: ContactOut) -> int:
    """Capsule vs capsule: 1 contact at the closest points of the axes, 2 when the axes are
    parallel (angle below ~3e-4 rad) and overlap along their length: at both ends of the
    overlap, so a capsule lying along another is supported without rocking.
    """
    ra = a_size[0]
    rb = b_size[0]
    a0, a1 = _capsule_ends(a_pos, a_quat, a_size[1])
    b0, b1 = _capsule_ends(b_pos, b_quat, b_size[1])
    da = a1 - a0
    db = b1 - b0
    laa = wp.dot(da, da)
    lbb = wp.dot(db, db)
    cr = wp.cross(da, db)
    parallel = laa > _EPS and lbb > _EPS and wp.dot(cr, cr) <= 1.0e-7 * laa * lbb
    lo = float(0.0)
    hi = float(-1.0)
    if parallel:
        s0 = wp.dot(b0 - a0, da) / laa
        s1 = wp.dot(b1 - a0, da) / laa
        lo = wp.max(wp.min(s0, s1), 0.0)
        hi = wp.min(wp.max(s0, s1), 1.0)
    if hi - lo > 1.0e-4:
        pa0 = a0 + da * lo
        pa1 = a0 + da * hi
        k = _spheres(pa0, ra, closest_point_segment(pa0, b0, b1), rb, margin, base,
                     out)
        k += _spheres(pa1, ra, closest_point_segment(pa1, b0, b1), rb, margin, base + k,
                      out)
        return k
    ca, cb = closest_points_segments(a0, a1, b0, b1)
    return _spheres(ca, ra, cb, rb, margin, base, out)


@wp.func
def _sphere_box(center: wp.vec3, r: float, b_pos: wp.vec3, b_quat: wp.quat, b_size: wp.vec3,
                margin: float, slot: int, out: ContactOut) -> int:
    """Sphere (center, r) vs box; writes at most 1 contact into out."""
    local = wp.quat_rotate_inv(b_quat, center - b_pos)
    sd, n_local = _box_closest_local(local, b_size)
    n = wp.quat_rotate(b_quat, n_local)
    return _emit(center - n * r, n, r - sd, margin, slot, out)


@wp.func
def collide_sphere_box(a_pos: wp.vec3, a_quat: wp.quat, a_size: wp.vec3, b_pos: wp.vec3,
                       b_quat: wp.quat, b_size: wp.vec3, margin: float, base: int,
                       out: ContactOut) -> int:
    """Sphere vs box: 1 contact (exact; a centre inside the box uses the nearest face)."""
    return _sphere_box(a_pos, a_size[0], b_pos, b_quat, b_size, margin, base,
                       out)


@wp.func
def collide_capsule_box(a_pos: wp.vec3, a_quat: wp.quat, a_size: wp.vec3, b_pos: wp.vec3,
                        b_quat: wp.quat, b_size: wp.vec3, margin: float, base: int,
                        out: ContactOut) -> int:
    """Capsule vs box: up to 2 contacts.

    The deepest axis point is found by golden-section search of the box's signed distance along
    the axis (convex, 24 steps: parameter error ~1e-5 of the length). If that point is no deeper
    than the deeper end (capsule lying on a face, or an end poking in), the contacts are the two
    end spheres; otherwise (axis crossing an edge/corner) the deepest point plus the deeper end.
    Approximation: a capsule lying on a face with one end overhanging gets a single end contact
    until it tilts over the edge.
    """
    r = a_size[0]
    a0, a1 = _capsule_ends(a_pos, a_quat, a_size[1])
    # axis in box-local frame
    l0 = wp.quat_rotate_inv(b_quat, a0 - b_pos)
    l1 = wp.quat_rotate_inv(b_quat, a1 - b_pos)
    g = 0.6180339887
    lo = float(0.0)
    hi = float(1.0)
    x1 = hi - g * (hi - lo)
    x2 = lo + g * (hi - lo)
    f1 = _box_sdf_local(l0 + (l1 - l0) * x1, b_size)
    f2 = _box_sdf_local(l0 + (l1 - l0) * x2, b_size)
    for it in range(_GOLDEN_ITERS):
        if f1 <= f2:
            hi = x2
            x2 = x1
            f2 = f1
            x1 = hi - g * (hi - lo)
            f1 = _box_sdf_local(l0 + (l1 - l0) * x1, b_size)
        else:
            lo = x1
            x1 = x2
            f1 = f2
            x2 = lo + g * (hi - lo)
            f2 = _box_sdf_local(l0 + (l1 - l0) * x2, b_size)
    t = 0.5 * (lo + hi)
    sd_mid = _box_sdf_local(l0 + (l1 - l0) * t, b_size)
    sd0 = _box_sdf_local(l0, b_size)
    sd1 = _box_sdf_local(l1, b_size)
    sd_end = wp.min(sd0, sd1)
    if sd_mid >= sd_end - 1.0e-5 - 1.0e-3 * r:
        k = _sphere_box(a0, r, b_pos, b_quat, b_size, margin, base, out)
        k += _sphere_box(a1, r, b_pos, b_quat, b_size, margin, base + k,
                         out)
        return k
    pm = a0 + (a1 - a0) * t
    k = _sphere_box(pm, r, b_pos, b_quat, b_size, margin, base, out)
    pe = wp.where(sd0 <= sd1, a0, a1)
    k += _sphere_box(pe, r, b_pos, b_quat, b_size, margin, base + k, out)
    return k


@wp.func
def _box_radius(axes: wp.mat33, h: wp.vec3, l: wp.vec3) -> float:
    """Half-width of a box (axes = columns) projected on unit direction l."""
    return (h[0] * wp.abs(wp.dot(_mat_col(axes, 0), l)) + h[1] * wp.abs(wp.dot(_mat_col(axes, 1), l))
            + h[2] * wp.abs(wp.dot(_mat_col(axes, 2), l)))


@wp.func
def _face_point(p: wp.vec3, nr: wp.vec3, ref_offset: float, ref_is_b: bool, margin: float,
                base: int, k: int, out: ContactOut) -> int:
    """Emit point p of the incident face against the reference face plane dot(nr, x) = offset."""
    if k >= 8:
        return 0
    depth = ref_offset - wp.dot(nr, p)
    pos = wp.where(ref_is_b, p, p + nr * depth)
    normal = wp.where(ref_is_b, nr, -nr)
    return _emit(pos, normal, depth, margin, base + k, out)


@wp.func
def collide_box_box(a_pos: wp.vec3, a_quat: wp.quat, a_size: wp.vec3, b_pos: wp.vec3,
                    b_quat: wp.quat, b_size: wp.vec3, margin: float, base: int,
                    out: ContactOut) -> int:
    """Box vs box: separating-axis test over the 15 axes, then up to 8 contacts.

    The axis of least overlap (for two boxes, the minimum translation direction) gives the
    normal of every contact. Face axes are preferred over edge axes unless an edge axis
    overlaps less by more than 1 mm + 5 %, and B's faces over A's within 0.1 mm (less jitter).

    * Face axis: the incident face of the other box (the one most anti-parallel to the
      reference face) is clipped against the reference face rectangle; the contacts are the
      vertices of the clipped polygon (incident corners inside the rectangle, rectangle corners
      inside the incident face, edge crossings, at most 8), each with its depth below the
      reference face plane. Exact for face-face, edge-face and corner-face contacts.
    * Edge axis: 1 contact at the closest points of the two supporting edges.

    Approximations: only the incident face is clipped, so a deep penetration whose contact
    region spans several faces of the incident box gets the points of one face only; the face
    preference can report an edge-edge touch as a face contact whose depth exceeds the true
    penetration by less than the bias (1 mm + 5 %); an edge-edge contact is a single point.
    Separated boxes within the margin get contacts only when the face axis separates them
    (corner-to-corner near misses may report none).
    """
    ra = wp.quat_to_matrix(a_quat)
    rb = wp.quat_to_matrix(b_quat)
    d = a_pos - b_pos
    best = float(1.0e30)
    best_axis = wp.vec3(0.0, 0.0, 1.0)
    best_kind = int(0)  # 0: face of B, 1: face of A, 2: edge-edge
    best_i = int(0)
    best_j = int(0)
    for i in range(3):
        l = _mat_col(rb, i)
        ov = _box_radius(ra, a_size, l) + b_size[i] - wp.abs(wp.dot(d, l))
        if ov < best - 1.0e-4:
            best = ov
            best_axis = l
            best_kind = 0
            best_i = i
    for i in range(3):
        l = _mat_col(ra, i)
        ov = a_size[i] + _box_radius(rb, b_size, l) - wp.abs(wp.dot(d, l))
        if ov < best - 1.0e-4:
            best = ov
            best_axis = l
            best_kind = 1
            best_i = i
    for i in range(3):
        for j in range(3):
            c = wp.cross(_mat_col(ra, i), _mat_col(rb, j))
            lc = wp.length(c)
            if lc > 1.0e-4:
                l = c / lc
                ov = _box_radius(ra, a_size, l) + _box_radius(rb, b_size, l) - wp.abs(wp.dot(d, l))
                if ov < best - 1.0e-3 - 0.05 * wp.abs(best):
                    best = ov
                    best_axis = l
                    best_kind = 2
                    best_i = i
                    best_j = j
    if best < -margin:
        return 0
    # normal from B into A
    nba = best_axis * _sign(wp.dot(d, best_axis))

    if best_kind == 2:
        # supporting edge of A (towards B) and of B (towards A)
        ea = a_pos
        eb = b_pos
        for k in range(3):
            if k != best_i:
                ak = _mat_col(ra, k)
                ea = ea - ak * (a_size[k] * _sign(wp.dot(ak, nba)))
            if k != best_j:
                bk = _mat_col(rb, k)
                eb = eb + bk * (b_size[k] * _sign(wp.dot(bk, nba)))
        ha = _mat_col(ra, best_i) * a_size[best_i]
        hb = _mat_col(rb, best_j) * b_size[best_j]
        pa, pb = closest_points_segments(ea - ha, ea + ha, eb - hb, eb + hb)
        return _emit(pa, nba, wp.dot(pb - pa, nba), margin, base, out)

    # reference box R (owner of the face), incident box I
    ref_is_b = best_kind == 0
    r_rot = wp.where(ref_is_b, rb, ra)
    r_pos = wp.where(ref_is_b, b_pos, a_pos)
    r_size = wp.where(ref_is_b, b_size, a_size)
    i_rot = wp.where(ref_is_b, ra, rb)
    i_pos = wp.where(ref_is_b, a_pos, b_pos)
    i_size = wp.where(ref_is_b, a_size, b_size)
    nr = wp.where(ref_is_b, nba, -nba)  # reference face outward normal (towards I)
    fr = r_pos + nr * r_size[best_i]
    ref_offset = wp.dot(nr, fr)
    iu = (best_i + 1) % 3
    iv = (best_i + 2) % 3
    u = _mat_col(r_rot, iu)
    v = _mat_col(r_rot, iv)
    eu = r_size[iu]
    ev = r_size[iv]
    # incident face: the face of I most anti-parallel to nr
    j = int(0)
    for m in range(1, 3):
        if wp.abs(wp.dot(_mat_col(i_rot, m), nr)) > wp.abs(wp.dot(_mat_col(i_rot, j), nr)):
            j = m
    ij = _mat_col(i_rot, j)
    ni = ij * (-_sign(wp.dot(ij, nr)))
    fi = i_pos + ni * i_size[j]
    ju = (j + 1) % 3
    jv = (j + 2) % 3
    tu = _mat_col(i_rot, ju) * i_size[ju]
    tv = _mat_col(i_rot, jv) * i_size[jv]
    eps = 1.0e-5
    k = int(0)
    # incident corners inside the reference rectangle; corners ordered around the face
    for c in range(4):
        su = wp.where(c == 1 or c == 2, 1.0, -1.0)
        sv = wp.where(c >= 2, 1.0, -1.0)
        p = fi + tu * su + tv * sv
        if wp.abs(wp.dot(p - fr, u)) <= eu + eps and wp.abs(wp.dot(p - fr, v)) <= ev + eps:
            k += _face_point(p, nr, ref_offset, ref_is_b, margin, base, k,
                             out)
    # reference corners inside the incident face (projected along nr onto its plane)
    denom = wp.dot(ni, nr)
    for c in range(4):
        su = wp.where(c == 1 or c == 2, 1.0, -1.0)
        sv = wp.where(c >= 2, 1.0, -1.0)
        rc = fr + u * (eu * su) + v * (ev * sv)
        p = rc + nr * (wp.dot(ni, fi - rc) / denom)
        if (wp.abs(wp.dot(p - fi, _mat_col(i_rot, ju))) < i_size[ju] - eps
                and wp.abs(wp.dot(p - fi, _mat_col(i_rot, jv))) < i_size[jv] - eps):
            k += _face_point(p, nr, ref_offset, ref_is_b, margin, base, k,
                             out)
    # incident edges crossing the rectangle's edges (strictly inside both)
    for c in range(4):
        su0 = wp.where(c == 1 or c == 2, 1.0, -1.0)
        sv0 = wp.where(c >= 2, 1.0, -1.0)
        su1 = wp.where(c == 0 or c == 1, 1.0, -1.0)
        sv1 = wp.where(c == 1 or c == 2, 1.0, -1.0)
        p0 = fi + tu * su0 + tv * sv0
        p1 = fi + tu * su1 + tv * sv1
        u0 = wp.dot(p0 - fr, u)
        v0 = wp.dot(p0 - fr, v)
        u1 = wp.dot(p1 - fr, u)
        v1 = wp.dot(p1 - fr, v)
        for side in range(4):
            # side 0/1: line u = -eu / +eu ; side 2/3: line v = -ev / +ev
            along_u = side < 2
            lim = wp.where(along_u, eu, ev) * wp.where(side % 2 == 1, 1.0, -1.0)
            a0 = wp.where(along_u, u0, v0) - lim
            a1 = wp.where(along_u, u1, v1) - lim
            if (a0 < -eps and a1 > eps) or (a0 > eps and a1 < -eps):
                t = a0 / (a0 - a1)
                other = wp.where(along_u, v0 + (v1 - v0) * t, u0 + (u1 - u0) * t)
                other_lim = wp.where(along_u, ev, eu)
                if wp.abs(other) < other_lim - eps:
                    k += _face_point(p0 + (p1 - p0) * t, nr, ref_offset, ref_is_b, margin, base,
                                     k, out)
    return k


# --------------------------------------------------------------------------------------------
# dispatch on model geom types
# --------------------------------------------------------------------------------------------
@wp.func
def _collide_ordered(type_a: int, a_pos: wp.vec3, a_quat: wp.quat, a_size: wp.vec3, type_b: int,
                     b_pos: wp.vec3, b_quat: wp.quat, b_size: wp.vec3, margin: float, base: int,
                     out: ContactOut) -> int:
    """Dispatch on GEOM_* for type_a <= type_b (sphere < capsule < box); writes into out, returns the count."""
    if type_a == GEOM_SPHERE:
        if type_b == GEOM_SPHERE:
            return collide_sphere_sphere(a_pos, a_quat, a_size, b_pos, b_quat, b_size, margin, base,
                                         out)
        if type_b == GEOM_CAPSULE:
            return collide_sphere_capsule(a_pos, a_quat, a_size, b_pos, b_quat, b_size, margin,
                                          base, out)
        if type_b == GEOM_BOX:
            return collide_sphere_box(a_pos, a_quat, a_size, b_pos, b_quat, b_size, margin, base,
                                      out)
    if type_a == GEOM_CAPSULE:
        if type_b == GEOM_CAPSULE:
            return collide_capsule_capsule(a_pos, a_quat, a_size, b_pos, b_quat, b_size, margin,
                                           base, out)
        if type_b == GEOM_BOX:
            return collide_capsule_box(a_pos, a_quat, a_size, b_pos, b_quat, b_size, margin, base,
                                       out)
    if type_a == GEOM_BOX and type_b == GEOM_BOX:
        return collide_box_box(a_pos, a_quat, a_size, b_pos, b_quat, b_size, margin, base,
                               out)
    return 0


@wp.func
def collide_geoms(type_a: int, a_pos: wp.vec3, a_quat: wp.quat, a_size: wp.vec3, type_b: int,
                  b_pos: wp.vec3, b_quat: wp.quat, b_size: wp.vec3, margin: float, base: int,
                  out: ContactOut) -> int:
    """Any pair of sphere/capsule/box geoms (either order): up to MAX_CONTACTS_PRIMITIVE_PAIR
    contacts, witness on A and normal from B into A. Unsupported types give 0."""
    if type_a <= type_b:
        return _collide_ordered(type_a, a_pos, a_quat, a_size, type_b, b_pos, b_quat, b_size,
                                margin, base, out)
    n = _collide_ordered(type_b, b_pos, b_quat, b_size, type_a, a_pos, a_quat, a_size, margin,
                         base, out)
    swap_contacts(base, n, out)
    return n


@wp.func
def collide_geom_plane(type_a: int, a_pos: wp.vec3, a_quat: wp.quat, a_size: wp.vec3,
                       plane_pos: wp.vec3, plane_normal: wp.vec3, margin: float, base: int,
                       out: ContactOut) -> int:
    """Sphere/capsule/box vs plane: up to MAX_CONTACTS_PLANE contacts."""
    if type_a == GEOM_SPHERE:
        return collide_sphere_plane(a_pos, a_quat, a_size, plane_pos, plane_normal, margin, base,
                                    out)
    if type_a == GEOM_CAPSULE:
        return collide_capsule_plane(a_pos, a_quat, a_size, plane_pos, plane_normal, margin, base,
                                     out)
    if type_a == GEOM_BOX:
        return collide_box_plane(a_pos, a_quat, a_size, plane_pos, plane_normal, margin, base,
                                 out)
    return 0


@wp.func
def collide_geom_hfield(type_a: int, a_pos: wp.vec3, a_quat: wp.quat, a_size: wp.vec3,
                        heights: wp.array3d(dtype=float), terrain: int, origin: wp.vec2,
                        spacing: float, margin: float, base: int,
                        out: ContactOut) -> int:
    """Sphere/capsule/box vs heightfield: up to MAX_CONTACTS_HFIELD contacts."""
    if type_a == GEOM_SPHERE:
        return collide_sphere_hfield(a_pos, a_quat, a_size, heights, terrain, origin, spacing,
                                     margin, base, out)
    if type_a == GEOM_CAPSULE:
        return collide_capsule_hfield(a_pos, a_quat, a_size, heights, terrain, origin, spacing,
                                      margin, base, out)
    if type_a == GEOM_BOX:
        return collide_box_hfield(a_pos, a_quat, a_size, heights, terrain, origin, spacing,
                                  margin, base, out)
    return 0
