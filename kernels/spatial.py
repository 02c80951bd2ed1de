"""Quaternion (xyzw) and spatial-vector algebra as ``@wp.func``.

Spatial vectors are ``wp.spatial_vector`` with the angular part on top (Featherstone order):
a motion vector is (omega, v_o), a force vector is (torque_o, f), both expressed in world
orientation about a reference point o. The dynamics kernels put o at the root body's origin of
each world at the current instant, which keeps float32 coordinates small wherever the humanoid
walks.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})  # forward simulation only: halves compile time


@wp.func
def quat_exp_step(q: wp.quat, omega_local: wp.vec3, dt: float) -> wp.quat:
    """Integrate an orientation by a body-frame angular velocity over dt (q <- q * exp(w dt))."""
    angle = wp.length(omega_local) * dt
    if angle < 1.0e-12:
        return q
    axis = omega_local / wp.length(omega_local)
    return wp.normalize(q * wp.quat_from_axis_angle(axis, angle))


@wp.func
def motion_cross(a: wp.spatial_vector, b: wp.spatial_vector) -> wp.spatial_vector:
    """a x b for motion vectors: (wa x wb, wa x vb + va x wb)."""
    wa = wp.spatial_top(a)
    va = wp.spatial_bottom(a)
    wb = wp.spatial_top(b)
    vb = wp.spatial_bottom(b)
    return wp.spatial_vector(wp.cross(wa, wb), wp.cross(wa, vb) + wp.cross(va, wb))


@wp.func
def force_cross(a: wp.spatial_vector, f: wp.spatial_vector) -> wp.spatial_vector:
    """a x* f for a motion vector a and a force vector f: (wa x n + va x f, wa x f)."""
    wa = wp.spatial_top(a)
    va = wp.spatial_bottom(a)
    n = wp.spatial_top(f)
    fl = wp.spatial_bottom(f)
    return wp.spatial_vector(wp.cross(wa, n) + wp.cross(va, fl), wp.cross(wa, fl))


@wp.func
def spatial_inertia(mass: float, com: wp.vec3, inertia_com: wp.mat33) -> wp.spatial_matrix:
    """Spatial inertia about the reference point of a body with its COM at ``com`` (relative
    to that point) and rotational inertia ``inertia_com`` about the COM, world orientation."""
    cx = wp.skew(com)
    tl = inertia_com - mass * (cx * cx)  # I_c + m [c]x [c]x^T
    tr = mass * cx
    return wp.spatial_matrix(
        tl[0, 0], tl[0, 1], tl[0, 2], tr[0, 0], tr[0, 1], tr[0, 2],
        tl[1, 0], tl[1, 1], tl[1, 2], tr[1, 0], tr[1, 1], tr[1, 2],
        tl[2, 0], tl[2, 1], tl[2, 2], tr[2, 0], tr[2, 1], tr[2, 2],
        -tr[0, 0], -tr[0, 1], -tr[0, 2], mass, 0.0, 0.0,
        -tr[1, 0], -tr[1, 1], -tr[1, 2], 0.0, mass, 0.0,
        -tr[2, 0], -tr[2, 1], -tr[2, 2], 0.0, 0.0, mass,
    )


@wp.func
def rotated_inertia(q: wp.quat, principal: wp.vec3) -> wp.mat33:
    """R diag(principal) R^T for the rotation q."""
    r = wp.quat_to_matrix(q)
    return r * wp.diag(principal) * wp.transpose(r)


@wp.func
def point_velocity(v: wp.spatial_vector, p: wp.vec3) -> wp.vec3:
    """Linear velocity of the point p (relative to the reference point) of a body moving with v."""
    return wp.spatial_bottom(v) + wp.cross(wp.spatial_top(v), p)
