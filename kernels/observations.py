"""Heading-frame observations of the imitation task (one thread per world and body).

The heading frame of a world is the rotation about z by minus the yaw of the root's x-axis,
centred on the root. Rotations enter observations as "tangent-normal" 6-vectors
[R e_x, R e_z] (the rotated x- and z-axes), as the public PHC code writes them.

Self observation (358 for 24 bodies), in this order:
  root height (1) | body positions - root, bodies 1.. (3 (nb-1)) | body rotations (6 nb) |
  body linear velocities (3 nb) | body angular velocities (3 nb)
Goal observation of T tracked bodies against the reference, block after block:
  "full" (24 T):      d_pos (3T) | d_rot (6T) | d_vel (3T) | d_ang_vel (3T) | ref_pos (3T) | ref_rot (6T)
  "keypoints" (9 T):  d_pos (3T) | d_vel (3T) | ref_pos (3T)
where d_x = heading^-1 (ref - sim), d_rot = heading^-1 (q_ref q^-1) heading, ref_pos is the
reference body relative to the simulated root and ref_rot = heading^-1 q_ref.
AMP features of one frame (196 for the humanoid): root height (1) | root rotation in the
heading frame (6) | root linear and angular velocity in the heading frame (3 + 3) | local joint
rotations of the AMP joints (6 each) | their dof velocities (3 each) | key bodies - root in the
heading frame (3 each).
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

GOAL_FULL = wp.constant(0)
GOAL_KEYPOINTS = wp.constant(1)


@wp.func
def heading_inverse(root_quat: wp.quat) -> wp.quat:
    """Rotation about z by minus the yaw of the root's x-axis."""
    x = wp.quat_rotate(root_quat, wp.vec3(1.0, 0.0, 0.0))
    h = wp.atan2(x[1], x[0])
    return wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), -h)


@wp.func
def write_vec3(out: wp.array2d(dtype=float), w: int, offset: int, v: wp.vec3):
    out[w, offset + 0] = v[0]
    out[w, offset + 1] = v[1]
    out[w, offset + 2] = v[2]


@wp.func
def write_tan_norm(out: wp.array2d(dtype=float), w: int, offset: int, q: wp.quat):
    """Writes [R e_x, R e_z] of q at out[w, offset:offset + 6]."""
    write_vec3(out, w, offset, wp.quat_rotate(q, wp.vec3(1.0, 0.0, 0.0)))
    write_vec3(out, w, offset + 3, wp.quat_rotate(q, wp.vec3(0.0, 0.0, 1.0)))


@wp.kernel
def self_obs_kernel(
    # state inputs (world, body), world frame
    body_pos: wp.array2d(dtype=wp.vec3),
    body_quat: wp.array2d(dtype=wp.quat),
    body_lin_vel: wp.array2d(dtype=wp.vec3),
    body_ang_vel: wp.array2d(dtype=wp.vec3),
    # output
    obs: wp.array2d(dtype=float),  # (world, obs_dim); self block at column 0
):
    w, b = wp.tid()
    nb = body_pos.shape[1]
    root_pos = body_pos[w, 0]
    hinv = heading_inverse(body_quat[w, 0])
    if b == 0:
        obs[w, 0] = root_pos[2]
    else:
        write_vec3(obs, w, 1 + 3 * (b - 1), wp.quat_rotate(hinv, body_pos[w, b] - root_pos))
    rot0 = 1 + 3 * (nb - 1)
    write_tan_norm(obs, w, rot0 + 6 * b, hinv * body_quat[w, b])
    write_vec3(obs, w, rot0 + 6 * nb + 3 * b, wp.quat_rotate(hinv, body_lin_vel[w, b]))
    write_vec3(obs, w, rot0 + 9 * nb + 3 * b, wp.quat_rotate(hinv, body_ang_vel[w, b]))


@wp.kernel
def goal_obs_kernel(
    # state inputs (world, body), world frame
    body_pos: wp.array2d(dtype=wp.vec3),
    body_quat: wp.array2d(dtype=wp.quat),
    body_lin_vel: wp.array2d(dtype=wp.vec3),
    body_ang_vel: wp.array2d(dtype=wp.vec3),
    # reference inputs (world, body) at the goal time, world frame
    ref_pos: wp.array2d(dtype=wp.vec3),
    ref_quat: wp.array2d(dtype=wp.quat),
    ref_lin_vel: wp.array2d(dtype=wp.vec3),
    ref_ang_vel: wp.array2d(dtype=wp.vec3),
    # layout
    tracked_bodies: wp.array(dtype=int),  # (T,) body indices
    goal_form: int,  # GOAL_FULL or GOAL_KEYPOINTS
    goal_offset: int,  # first column of the goal block in obs
    # far-reference masking (fail-state recovery): beyond close_distance only the root target
    # remains (its position, clipped to far_distance; no body keeps a velocity target)
    zero_out_far: int,
    close_distance: float,
    far_distance: float,
    # outputs
    obs: wp.array2d(dtype=float),
    goal_distance: wp.array(dtype=float),  # (W,) root to reference root: the point-goal reward's d_prev
):
    w, i = wp.tid()
    T = tracked_bodies.shape[0]
    b = tracked_bodies[i]
    root_pos = body_pos[w, 0]
    hinv = heading_inverse(body_quat[w, 0])
    h = wp.quat_inverse(hinv)
    p = body_pos[w, b]
    q = body_quat[w, b]
    v = body_lin_vel[w, b]
    om = body_ang_vel[w, b]
    rp = ref_pos[w, b]
    rq = ref_quat[w, b]
    rv = ref_lin_vel[w, b]
    rom = ref_ang_vel[w, b]
    d = ref_pos[w, 0] - root_pos
    dist = wp.length(d)
    if i == 0:
        # the distance to the goal this observation shows: the next step's reward pays for closing
        # it, against the same reference time (the public code's _point_goal)
        goal_distance[w] = dist
    if zero_out_far != 0 and dist > close_distance:
        rv = v
        rom = om
        if b != 0:
            rp = p
            rq = q
        elif dist > far_distance:
            rp = root_pos + d * (far_distance / dist)
    o = goal_offset
    write_vec3(obs, w, o + 3 * i, wp.quat_rotate(hinv, rp - p))
    if goal_form == GOAL_FULL:
        write_tan_norm(obs, w, o + 3 * T + 6 * i, hinv * (rq * wp.quat_inverse(q)) * h)
        write_vec3(obs, w, o + 9 * T + 3 * i, wp.quat_rotate(hinv, rv - v))
        write_vec3(obs, w, o + 12 * T + 3 * i, wp.quat_rotate(hinv, rom - om))
        write_vec3(obs, w, o + 15 * T + 3 * i, wp.quat_rotate(hinv, rp - root_pos))
        write_tan_norm(obs, w, o + 18 * T + 6 * i, hinv * rq)
    else:
        write_vec3(obs, w, o + 3 * T + 3 * i, wp.quat_rotate(hinv, rv - v))
        write_vec3(obs, w, o + 6 * T + 3 * i, wp.quat_rotate(hinv, rp - root_pos))


@wp.kernel
def amp_features_kernel(
    # inputs (world, body) world frame, and dof velocities (world, dof) of the hinges
    body_pos: wp.array2d(dtype=wp.vec3),
    body_quat: wp.array2d(dtype=wp.quat),
    body_lin_vel: wp.array2d(dtype=wp.vec3),
    body_ang_vel: wp.array2d(dtype=wp.vec3),
    dof_vel: wp.array2d(dtype=float),  # (world, dof_offset + 3 * (nbody - 1)): three hinges per non-root body
    dof_offset: int,  # column of body 1's first hinge (6 in the simulator's qvel, 0 in the library's)
    body_parent: wp.array(dtype=int),
    amp_joints: wp.array(dtype=int),  # (J,) body indices whose joint enters the features
    key_bodies: wp.array(dtype=int),  # (K,)
    # output: features of one frame, written into slot `slot` of a (world, steps * dim) history
    slot: wp.array(dtype=int),  # (world,) which frame of the history to write
    feature_dim: int,
    out: wp.array2d(dtype=float),
):
    w = wp.tid()
    o = slot[w] * feature_dim
    root_pos = body_pos[w, 0]
    root_quat = body_quat[w, 0]
    hinv = heading_inverse(root_quat)
    out[w, o] = root_pos[2]
    write_tan_norm(out, w, o + 1, hinv * root_quat)
    write_vec3(out, w, o + 7, wp.quat_rotate(hinv, body_lin_vel[w, 0]))
    write_vec3(out, w, o + 10, wp.quat_rotate(hinv, body_ang_vel[w, 0]))
    J = amp_joints.shape[0]
    c = o + 13
    for j in range(J):
        b = amp_joints[j]
        local = wp.quat_inverse(body_quat[w, body_parent[b]]) * body_quat[w, b]
        write_tan_norm(out, w, c + 6 * j, local)
    c = c + 6 * J
    for j in range(J):
        d0 = dof_offset + 3 * (amp_joints[j] - 1)
        out[w, c + 3 * j + 0] = dof_vel[w, d0 + 0]
        out[w, c + 3 * j + 1] = dof_vel[w, d0 + 1]
        out[w, c + 3 * j + 2] = dof_vel[w, d0 + 2]
    c = c + 3 * J
    for k in range(key_bodies.shape[0]):
        write_vec3(out, w, c + 3 * k, wp.quat_rotate(hinv, body_pos[w, key_bodies[k]] - root_pos))
