"""Episode bookkeeping of the imitation task: actions to PD targets, the per-world placement of
the reference clip (a turn about z and a shift), and masked resets to reference states.

A world's reference is its clip's motion turned by `ref_turn` (a rotation about z) about the
clip's root position at the episode start, then shifted by `ref_shift`:
    p_world = ref_turn p_clip + ref_shift,  q_world = ref_turn q_clip,  v_world = ref_turn v_clip.
"""

import warp as wp

from kernels.kinematics import fk_world, velocity_world
from kernels.types import ModelArrays, StateArrays

wp.set_module_options({"enable_backward": False})


@wp.func
def pd_target(x: float, scale: float, clip_actions: int, residual: int, ref: float, residual_clamp: float,
              q: float) -> float:
    """One hinge's PD target for action x (see ImitationConfig.action_mode): ref is the reference
    angle of the next step, q the current angle."""
    if not wp.isfinite(x):
        x = 0.0  # a non-finite action must not reach the solver (checked before the clamp, which maps NaN to -1)
    if clip_actions != 0:
        x = wp.clamp(x, -1.0, 1.0)
    target = scale * x
    if residual != 0:
        target = target + ref
        if residual_clamp > 0.0:
            target = wp.clamp(target, q - residual_clamp, q + residual_clamp)
    return target


@wp.kernel
def action_to_target_kernel(
    actions: wp.array2d(dtype=float),  # (world, nu) policy output
    action_scale: wp.array(dtype=float),  # (nu,)
    clip_actions: int,
    residual: int,  # 1: targets are offsets of the reference hinge angles
    ref_dof_pos: wp.array2d(dtype=float),  # (world, nu) reference hinge angles of the next step
    residual_clamp: float,  # residual targets within the current angle +- this (0: no clamp)
    qpos: wp.array2d(dtype=float),  # (world, nq) current state; hinge a is qpos[7 + a]
    ctrl: wp.array2d(dtype=float),  # out: PD targets (world, nu)
):
    w, a = wp.tid()
    ctrl[w, a] = pd_target(actions[w, a], action_scale[a], clip_actions, residual, ref_dof_pos[w, a],
                           residual_clamp, qpos[w, 7 + a])


@wp.kernel
def relabel_actions_kernel(
    actions: wp.array2d(dtype=float),  # (world, nu) actions of another mapping (a teacher's)
    src_scale: wp.array(dtype=float),  # (nu,) that mapping's action scale
    src_clip: int,
    src_residual: int,
    src_residual_clamp: float,
    dst_scale: wp.array(dtype=float),  # (nu,) the env's own mapping
    dst_clip: int,
    dst_residual: int,
    ref_dof_pos: wp.array2d(dtype=float),  # (world, nu) reference hinge angles of the next step
    qpos: wp.array2d(dtype=float),  # (world, nq) current state
    out: wp.array2d(dtype=float),  # (world, nu) the env's actions that give the same PD targets
):
    """The inverse of the env's mapping applied to the other mapping's PD target, clipped to the
    env's action range where it clips: the nearest target the env's actions reach. (A residual
    clamp of the env's own is not inverted: any action past it gives the clamped target.)"""
    w, a = wp.tid()
    ref = ref_dof_pos[w, a]
    x = pd_target(actions[w, a], src_scale[a], src_clip, src_residual, ref, src_residual_clamp, qpos[w, 7 + a])
    if dst_residual != 0:
        x = x - ref
    x = x / dst_scale[a]
    if dst_clip != 0:
        x = wp.clamp(x, -1.0, 1.0)
    out[w, a] = x


@wp.kernel
def place_reference_kernel(
    # clip-frame reference (world, body), from kernels.motion.motion_state_kernel
    clip_pos: wp.array2d(dtype=wp.vec3),
    clip_quat: wp.array2d(dtype=wp.quat),
    clip_lin_vel: wp.array2d(dtype=wp.vec3),
    clip_ang_vel: wp.array2d(dtype=wp.vec3),
    ref_turn: wp.array(dtype=wp.quat),  # (world,)
    ref_shift: wp.array(dtype=wp.vec3),  # (world,)
    # outputs (world, body), world frame
    ref_pos: wp.array2d(dtype=wp.vec3),
    ref_quat: wp.array2d(dtype=wp.quat),
    ref_lin_vel: wp.array2d(dtype=wp.vec3),
    ref_ang_vel: wp.array2d(dtype=wp.vec3),
):
    w, b = wp.tid()
    r = ref_turn[w]
    ref_pos[w, b] = wp.quat_rotate(r, clip_pos[w, b]) + ref_shift[w]
    ref_quat[w, b] = r * clip_quat[w, b]
    ref_lin_vel[w, b] = wp.quat_rotate(r, clip_lin_vel[w, b])
    ref_ang_vel[w, b] = wp.quat_rotate(r, clip_ang_vel[w, b])


@wp.kernel
def begin_episodes_kernel(
    reset: wp.array(dtype=wp.bool),  # (world,) worlds that start a new episode
    new_clip: wp.array(dtype=int),  # (world,) drawn clip of each world (used where reset)
    u_time: wp.array(dtype=float),  # (world,) uniform [0, 1) draws for the start time
    new_turn: wp.array(dtype=float),  # (world,) heading turn (rad) of the new episode
    clip_duration: wp.array(dtype=float),
    time_quantum: float,  # start times floored to this (s); <= 0: not floored
    random_start: int,  # 0: start at the clip's first frame
    # in/out episode state
    clip_id: wp.array(dtype=int),
    start_time: wp.array(dtype=float),
    progress: wp.array(dtype=int),
    turn_angle: wp.array(dtype=float),
):
    w = wp.tid()
    if reset[w]:
        c = new_clip[w]
        clip_id[w] = c
        t = float(0.0)
        if random_start != 0:
            t = u_time[w] * clip_duration[c]
            if time_quantum > 0.0:
                t = wp.floor(t / time_quantum) * time_quantum
        start_time[w] = t
        progress[w] = 0
        turn_angle[w] = new_turn[w]


@wp.kernel
def reset_to_reference_kernel(
    m: ModelArrays,
    reset: wp.array(dtype=wp.bool),
    # clip-frame reference at the start time
    clip_root_pos: wp.array(dtype=wp.vec3),
    clip_root_quat: wp.array(dtype=wp.quat),
    clip_root_lin_vel: wp.array(dtype=wp.vec3),
    clip_root_ang_vel: wp.array(dtype=wp.vec3),  # world frame of the clip
    clip_dof_pos: wp.array2d(dtype=float),
    clip_dof_vel: wp.array2d(dtype=float),
    turn_angle: wp.array(dtype=float),
    # outputs: the placement of the reference, and the simulator state of reset worlds
    ref_turn: wp.array(dtype=wp.quat),
    ref_shift: wp.array(dtype=wp.vec3),
    s: StateArrays,
):
    """Reference state initialisation: the new episode's placement (turned about the clip's
    root), then qpos / qvel of the reference, cleared flags and fresh kinematics."""
    w = wp.tid()
    if not reset[w]:
        return
    r = wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), turn_angle[w])
    c = clip_root_pos[w]
    pivot = wp.vec3(c[0], c[1], 0.0)
    shift = pivot - wp.quat_rotate(r, pivot)
    ref_turn[w] = r
    ref_shift[w] = shift
    root_pos = wp.quat_rotate(r, c) + shift
    root_quat = r * clip_root_quat[w]
    s.qpos[w, 0] = root_pos[0]
    s.qpos[w, 1] = root_pos[1]
    s.qpos[w, 2] = root_pos[2]
    s.qpos[w, 3] = root_quat[0]
    s.qpos[w, 4] = root_quat[1]
    s.qpos[w, 5] = root_quat[2]
    s.qpos[w, 6] = root_quat[3]
    v = wp.quat_rotate(r, clip_root_lin_vel[w])
    # the free joint's angular velocity is in the root's own frame
    om = wp.quat_rotate_inv(root_quat, wp.quat_rotate(r, clip_root_ang_vel[w]))
    s.qvel[w, 0] = v[0]
    s.qvel[w, 1] = v[1]
    s.qvel[w, 2] = v[2]
    s.qvel[w, 3] = om[0]
    s.qvel[w, 4] = om[1]
    s.qvel[w, 5] = om[2]
    nd = clip_dof_pos.shape[1]
    for d in range(nd):
        s.qpos[w, 7 + d] = clip_dof_pos[w, d]
        s.qvel[w, 6 + d] = clip_dof_vel[w, d]
    for d in range(m.nv):
        s.qacc[w, d] = 0.0
        s.qfrc_actuator[w, d] = 0.0
    s.diverged[w] = 0
    fk_world(m, s, w)
    velocity_world(m, s, w)
