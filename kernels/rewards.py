"""Imitation reward, energy penalty and episode ends of the imitation task (one thread per world).

Imitation reward against the reference at the current time, over all bodies, world frame:
  r_im = w_p exp(-k_p e_p) + w_r exp(-k_r e_r) + w_v exp(-k_v e_v) + w_w exp(-k_w e_w)
"mse" (public PHC code): e_p = mean_j mean_xyz (p_ref - p)^2, likewise e_v, e_w, and
  e_r = mean_j theta_j^2 with theta_j the angle of q_ref q^-1;
"norm" (the paper's writing): e_p = mean_j |p_ref - p|, e_r = mean_j |theta_j|, ...
Energy: "abs_power" -c sum_d |tau_d qdot_d| (code) or "squared" -c sum_d (tau_d qdot_d)^2
(paper), over the actuated dofs, zero in the first `energy_skip_steps` steps of an episode.
reward = task_weight * (r_task + r_energy), r_task = r_im; with the point-goal reward on (the
env's zero_out_far, fail-state recovery, as the public code) r_task = r_pg beyond close_distance
of the root from the reference root and r_pg + near_imitation_weight * r_im within it, where
r_pg = point_goal_scale * min(d_prev - d, point_goal_cap) rewards closing the root distance d
(d_prev: the distance the last observation showed, to the reference root of this step's time;
goal_obs_kernel keeps it per world in goal_distance, as the public code's _point_goal).

Episode ends: `terminated` when any termination body is farther than termination_distance
from its reference, or with the evaluation rule when the mean distance of the eval bodies
exceeds eval_distance, either after the first step; or when the simulator flagged the world.
`truncated` when the clip has no reference frame left for the next step, or after
max_episode_steps. A recovery countdown > 0 disables termination.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

REWARD_MSE = wp.constant(0)
REWARD_NORM = wp.constant(1)
ENERGY_ABS_POWER = wp.constant(0)
ENERGY_SQUARED = wp.constant(1)

# columns of the per-term output
TERM_POS = wp.constant(0)
TERM_ROT = wp.constant(1)
TERM_VEL = wp.constant(2)
TERM_ANG_VEL = wp.constant(3)
TERM_IMITATION = wp.constant(4)
TERM_ENERGY = wp.constant(5)
TERM_POINT_GOAL = wp.constant(6)
NUM_TERMS = 7


@wp.struct
class RewardParams:
    form: int  # REWARD_MSE or REWARD_NORM
    w_pos: float
    w_rot: float
    w_vel: float
    w_ang_vel: float
    k_pos: float
    k_rot: float
    k_vel: float
    k_ang_vel: float
    energy_form: int
    energy_coef: float
    energy_skip_steps: int
    task_weight: float
    dof_start: int  # first actuated dof in qvel (6: after the free root)
    point_goal: int  # 1: the zero_out_far task reward (module docstring)
    close_distance: float  # m, root to reference root
    point_goal_scale: float
    point_goal_cap: float  # m of progress per step
    near_imitation_weight: float


@wp.struct
class EndParams:
    termination_distance: float
    eval_distance: float
    use_eval_rule: int
    max_episode_steps: int  # 0 = none
    control_dt: float


@wp.func
def rotation_angle(q: wp.quat) -> float:
    """Angle in [0, pi] of a unit quaternion's rotation."""
    s = wp.length(wp.vec3(q[0], q[1], q[2]))
    return 2.0 * wp.atan2(s, wp.abs(q[3]))


@wp.func
def error_measure(d: wp.vec3, form: int) -> float:
    """Squared component mean (mse) or norm (norm) of an error vector."""
    if form == REWARD_MSE:
        return wp.dot(d, d) / 3.0
    return wp.length(d)


@wp.kernel
def imitation_reward_kernel(
    # state inputs (world, body) world frame, generalized (world, dof)
    body_pos: wp.array2d(dtype=wp.vec3),
    body_quat: wp.array2d(dtype=wp.quat),
    body_lin_vel: wp.array2d(dtype=wp.vec3),
    body_ang_vel: wp.array2d(dtype=wp.vec3),
    qvel: wp.array2d(dtype=float),
    qfrc_actuator: wp.array2d(dtype=float),
    diverged: wp.array(dtype=int),
    # reference inputs at the current time
    ref_pos: wp.array2d(dtype=wp.vec3),
    ref_quat: wp.array2d(dtype=wp.quat),
    ref_lin_vel: wp.array2d(dtype=wp.vec3),
    ref_ang_vel: wp.array2d(dtype=wp.vec3),
    # episode inputs
    progress: wp.array(dtype=int),  # control steps done in this episode (after this step)
    motion_time: wp.array(dtype=float),  # reference time of this step (s)
    clip_id: wp.array(dtype=int),
    clip_duration: wp.array(dtype=float),  # (clips,) (len - 1) / fps
    recovery_left: wp.array(dtype=int),  # steps of termination grace left
    termination_body: wp.array(dtype=int),  # (nbody,) 1 = its distance can terminate
    eval_body: wp.array(dtype=int),  # (nbody,) 1 = enters the evaluation mean
    rp: RewardParams,
    ep: EndParams,
    # root to reference root that the last observation showed (goal_obs_kernel writes it)
    goal_distance: wp.array(dtype=float),
    # outputs
    reward: wp.array(dtype=float),
    terms: wp.array2d(dtype=float),  # (world, NUM_TERMS)
    terminated: wp.array(dtype=wp.bool),
    truncated: wp.array(dtype=wp.bool),
    done: wp.array(dtype=wp.bool),
):
    w = wp.tid()
    nb = body_pos.shape[1]
    e_p = float(0.0)
    e_r = float(0.0)
    e_v = float(0.0)
    e_w = float(0.0)
    far = int(0)
    eval_sum = float(0.0)
    eval_n = float(0.0)
    for b in range(nb):
        dp = ref_pos[w, b] - body_pos[w, b]
        e_p += error_measure(dp, rp.form)
        th = rotation_angle(ref_quat[w, b] * wp.quat_inverse(body_quat[w, b]))
        if rp.form == REWARD_MSE:
            e_r += th * th
        else:
            e_r += th
        e_v += error_measure(ref_lin_vel[w, b] - body_lin_vel[w, b], rp.form)
        e_w += error_measure(ref_ang_vel[w, b] - body_ang_vel[w, b], rp.form)
        dist = wp.length(dp)
        if termination_body[b] != 0 and dist > ep.termination_distance:
            far = 1
        if eval_body[b] != 0:
            eval_sum += dist
            eval_n += 1.0
    inv = 1.0 / float(nb)
    r_p = wp.exp(-rp.k_pos * e_p * inv)
    r_r = wp.exp(-rp.k_rot * e_r * inv)
    r_v = wp.exp(-rp.k_vel * e_v * inv)
    r_w = wp.exp(-rp.k_ang_vel * e_w * inv)
    r_im = rp.w_pos * r_p + rp.w_rot * r_r + rp.w_vel * r_v + rp.w_ang_vel * r_w

    power = float(0.0)
    for d in range(rp.dof_start, qvel.shape[1]):
        pw = qfrc_actuator[w, d] * qvel[w, d]
        if rp.energy_form == ENERGY_ABS_POWER:
            power += wp.abs(pw)
        else:
            power += pw * pw
    r_e = -rp.energy_coef * power
    if progress[w] <= rp.energy_skip_steps:
        r_e = 0.0

    term = int(0)
    if recovery_left[w] <= 0:
        if ep.use_eval_rule != 0:
            if eval_n > 0.0 and eval_sum / eval_n > ep.eval_distance and progress[w] > 1:
                term = 1
        elif far != 0 and progress[w] > 1:
            term = 1
    r_task = r_im
    r_pg = float(0.0)
    if rp.point_goal != 0:
        root_dist = wp.length(ref_pos[w, 0] - body_pos[w, 0])
        r_pg = rp.point_goal_scale * wp.min(goal_distance[w] - root_dist, rp.point_goal_cap)
        r_task = r_pg
        if root_dist <= rp.close_distance:
            r_task = r_pg + rp.near_imitation_weight * r_im
    r = rp.task_weight * (r_task + r_e)
    if diverged[w] != 0 or not wp.isfinite(r):
        term = 1
        r = 0.0
        r_p = 0.0
        r_r = 0.0
        r_v = 0.0
        r_w = 0.0
        r_im = 0.0
        r_e = 0.0
        r_pg = 0.0
    trunc = int(0)
    if motion_time[w] + ep.control_dt > clip_duration[clip_id[w]] + 1.0e-4:
        trunc = 1
    if ep.max_episode_steps > 0 and progress[w] >= ep.max_episode_steps:
        trunc = 1
    if term != 0:
        trunc = 0
    reward[w] = r
    terms[w, TERM_POS] = r_p
    terms[w, TERM_ROT] = r_r
    terms[w, TERM_VEL] = r_v
    terms[w, TERM_ANG_VEL] = r_w
    terms[w, TERM_IMITATION] = r_im
    terms[w, TERM_ENERGY] = r_e
    terms[w, TERM_POINT_GOAL] = r_pg
    terminated[w] = term != 0
    truncated[w] = trunc != 0
    done[w] = (term != 0) or (trunc != 0)
