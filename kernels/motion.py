"""Interpolated reference states of N worlds at arbitrary (clip, time) pairs, one launch.

The motion library stores every clip's frames back to back in flat arrays (frame-major);
clip c occupies frames [clip_start[c], clip_start[c] + clip_len[c]) sampled at clip_fps[c].
A query time t (s) is clamped to [0, (len - 1) / fps]; the state blends frames i0 = floor(t fps)
and i0 + 1: positions and velocities (and hinge angles) linearly, rotations by shortest-path
slerp. The root state is body 0's (the pelvis frame is the free joint's frame).
"""

import warp as wp

wp.set_module_options({"enable_backward": False})  # forward simulation only: halves compile time


@wp.func
def quat_slerp_short(q0: wp.quat, q1: wp.quat, t: float) -> wp.quat:
    """Shortest-path slerp of unit quaternions (xyzw); falls back to nlerp when nearly equal."""
    d = wp.dot(q0, q1)
    b = q1
    if d < 0.0:
        d = -d
        b = wp.quat(-q1[0], -q1[1], -q1[2], -q1[3])
    w0 = 1.0 - t
    w1 = t
    if d < 0.9995:
        theta = wp.acos(wp.clamp(d, -1.0, 1.0))
        s = wp.sin(theta)
        w0 = wp.sin((1.0 - t) * theta) / s
        w1 = wp.sin(t * theta) / s
    q = wp.quat(w0 * q0[0] + w1 * b[0], w0 * q0[1] + w1 * b[1], w0 * q0[2] + w1 * b[2],
                w0 * q0[3] + w1 * b[3])
    return wp.normalize(q)


@wp.kernel
def motion_state_kernel(
    # library inputs
    clip_start: wp.array(dtype=wp.int32),
    clip_len: wp.array(dtype=wp.int32),
    clip_fps: wp.array(dtype=wp.float32),
    dof_pos: wp.array2d(dtype=wp.float32),  # (frames, ndof)
    dof_vel: wp.array2d(dtype=wp.float32),
    body_pos: wp.array2d(dtype=wp.vec3),  # (frames, nbody) world
    body_quat: wp.array2d(dtype=wp.quat),
    body_lin_vel: wp.array2d(dtype=wp.vec3),  # world frame
    body_ang_vel: wp.array2d(dtype=wp.vec3),  # world frame
    # query inputs
    query_clip: wp.array(dtype=wp.int32),
    query_time: wp.array(dtype=wp.float32),
    # outputs (N = number of queries)
    root_pos_out: wp.array(dtype=wp.vec3),
    root_quat_out: wp.array(dtype=wp.quat),
    root_lin_vel_out: wp.array(dtype=wp.vec3),
    root_ang_vel_out: wp.array(dtype=wp.vec3),
    dof_pos_out: wp.array2d(dtype=wp.float32),
    dof_vel_out: wp.array2d(dtype=wp.float32),
    body_pos_out: wp.array2d(dtype=wp.vec3),
    body_quat_out: wp.array2d(dtype=wp.quat),
    body_lin_vel_out: wp.array2d(dtype=wp.vec3),
    body_ang_vel_out: wp.array2d(dtype=wp.vec3),
):
    # one thread per (query, k); k indexes dofs and bodies (grid width = max(ndof, nbody))
    """Interpolated reference state of each query (clip frame pair, lerp / slerp); reads the motion arrays, writes the out arrays."""
    i, k = wp.tid()
    c = query_clip[i]
    n = clip_len[c]
    f = query_time[i] * clip_fps[c]
    f = wp.clamp(f, 0.0, float(n - 1))
    i0 = wp.min(int(wp.floor(f)), n - 1)
    i1 = wp.min(i0 + 1, n - 1)
    w = f - float(i0)
    g0 = clip_start[c] + i0
    g1 = clip_start[c] + i1

    if k < dof_pos.shape[1]:
        dof_pos_out[i, k] = dof_pos[g0, k] * (1.0 - w) + dof_pos[g1, k] * w
        dof_vel_out[i, k] = dof_vel[g0, k] * (1.0 - w) + dof_vel[g1, k] * w
    if k < body_pos.shape[1]:
        p = wp.lerp(body_pos[g0, k], body_pos[g1, k], w)
        q = quat_slerp_short(body_quat[g0, k], body_quat[g1, k], w)
        v = wp.lerp(body_lin_vel[g0, k], body_lin_vel[g1, k], w)
        av = wp.lerp(body_ang_vel[g0, k], body_ang_vel[g1, k], w)
        body_pos_out[i, k] = p
        body_quat_out[i, k] = q
        body_lin_vel_out[i, k] = v
        body_ang_vel_out[i, k] = av
        if k == 0:
            root_pos_out[i] = p
            root_quat_out[i] = q
            root_lin_vel_out[i] = v
            root_ang_vel_out[i] = av
