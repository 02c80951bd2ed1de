"""Imitation environment: observations, rewards and episode ends against a plain numpy
implementation of the formulas in the docstrings of kernels/observations.py and
kernels/rewards.py, invariances, masked resets, divergence handling and checkpoint round trips. Runs on Warp's CPU device with a few worlds."""

import math
import pathlib

import numpy as np
import pytest
import torch
import warp as wp

from kernels.rewards import NUM_TERMS, imitation_reward_kernel
from warp_sim.envs import ImitationConfig, ImitationEnv
from warp_sim.envs.config import EVAL_EXCLUDE, TERMINATION_EXCLUDE

REPO = pathlib.Path(__file__).resolve().parents[3]
SHIPPED = REPO / "data" / "bandai-namco"
TERM_NAMES = ("pos", "rot", "vel", "ang_vel", "imitation", "energy", "point_goal")
VR_BODIES = ("Head", "L_Hand", "R_Hand")


# --- fixtures ---------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def motions_path(tmp_path_factory):
    from warp_sim.data.__main__ import main as cli_main

    out = tmp_path_factory.mktemp("imitation") / "motions.npz"
    rc = cli_main(["build", "--src", str(SHIPPED), "--out", str(out), "--test-fraction", "0"])
    assert rc == 0 and out.exists()
    return out


def make_env(motions_path, num_worlds=4, seed=0, auto_reset=None, **cfg):
    return ImitationEnv(str(motions_path), num_worlds, device="cpu", config=ImitationConfig(**cfg), seed=seed,
                        auto_reset=auto_reset)


def random_actions(env, gen):
    return torch.rand(env.num_worlds, env.act_dim, generator=gen) * 2.0 - 1.0


def run(env, steps, gen):
    out = None
    for _ in range(steps):
        out = env.step(random_actions(env, gen))
    return out


# --- plain numpy formulas (xyzw quaternions) --------------------------------------------------
def qmul(a, b):
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def qconj(q):
    return q * np.array([-1.0, -1.0, -1.0, 1.0])


def qrot(q, v):
    """Rotates v by unit quaternion q (broadcasting)."""
    u, w = q[..., :3], q[..., 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def qz(angle):
    angle = np.asarray(angle, dtype=np.float64)
    return np.stack([np.zeros_like(angle), np.zeros_like(angle), np.sin(angle / 2), np.cos(angle / 2)], axis=-1)


def heading_inv(root_quat):
    """(W, 4): rotation about z by minus the yaw of the root's x-axis."""
    x = qrot(root_quat, np.array([1.0, 0.0, 0.0]))
    return qz(-np.arctan2(x[..., 1], x[..., 0]))


def tan_norm(q):
    """[R e_x, R e_z] (..., 6)."""
    ex = np.broadcast_to([1.0, 0.0, 0.0], q.shape[:-1] + (3,))
    ez = np.broadcast_to([0.0, 0.0, 1.0], q.shape[:-1] + (3,))
    return np.concatenate([qrot(q, ex), qrot(q, ez)], axis=-1)


def np_state(env):
    s = env.sim
    return {k: getattr(s, k).double().numpy() for k in ("body_pos", "body_quat", "body_lin_vel", "body_ang_vel")}


def np_ref(ref):
    return {k: wp.to_torch(getattr(ref, k)).double().numpy() for k in ("pos", "quat", "lin_vel", "ang_vel")}


def np_self_obs(st):
    p, q, v, om = st["body_pos"], st["body_quat"], st["body_lin_vel"], st["body_ang_vel"]
    W, nb = p.shape[:2]
    hinv = heading_inv(q[:, 0])[:, None, :]  # (W, 1, 4)
    root = p[:, :1]
    blocks = [p[:, 0, 2:3],
              qrot(hinv, p[:, 1:] - root).reshape(W, -1),
              tan_norm(qmul(np.broadcast_to(hinv, q.shape), q)).reshape(W, -1),
              qrot(hinv, v).reshape(W, -1),
              qrot(hinv, om).reshape(W, -1)]
    return np.concatenate(blocks, axis=1)


def np_goal_obs(st, ref, bodies, form, far=None):
    """far = (close_distance, far_distance): the public code's zero_out_far masking. Beyond
    close_distance of the root from the reference root every velocity target and every non-root
    target is the simulated body's own, and the root target is clipped to far_distance."""
    idx = np.asarray(bodies)
    p, q, v, om = (st[k][:, idx] for k in ("body_pos", "body_quat", "body_lin_vel", "body_ang_vel"))
    rp, rq, rv, rom = (ref[k][:, idx].copy() for k in ("pos", "quat", "lin_vel", "ang_vel"))
    W = p.shape[0]
    if far is not None:
        close, far_d = far
        d = ref["pos"][:, 0] - st["body_pos"][:, 0]
        dist = np.linalg.norm(d, axis=-1)
        masked = dist > close
        non_root = idx != 0
        rv[masked], rom[masked] = v[masked], om[masked]
        for w in np.nonzero(masked)[0]:
            rp[w, non_root], rq[w, non_root] = p[w, non_root], q[w, non_root]
            if dist[w] > far_d:
                rp[w, ~non_root] = st["body_pos"][w, 0] + d[w] * (far_d / dist[w])
    hinv1 = heading_inv(st["body_quat"][:, 0])[:, None, :]
    hinv = np.broadcast_to(hinv1, q.shape)
    h = qconj(hinv)
    root = st["body_pos"][:, :1]
    d_pos = qrot(hinv1, rp - p).reshape(W, -1)
    d_vel = qrot(hinv1, rv - v).reshape(W, -1)
    ref_local = qrot(hinv1, rp - root).reshape(W, -1)
    if form == "keypoints":
        return np.concatenate([d_pos, d_vel, ref_local], axis=1)
    d_rot = tan_norm(qmul(qmul(hinv, qmul(rq, qconj(q))), h)).reshape(W, -1)
    d_ang = qrot(hinv1, rom - om).reshape(W, -1)
    ref_rot = tan_norm(qmul(hinv, rq)).reshape(W, -1)
    return np.concatenate([d_pos, d_rot, d_vel, d_ang, ref_local, ref_rot], axis=1)


def np_reward(st, ref, qvel, qfrc, progress, cfg, goal_distance_prev=None):
    """(reward (W,), terms (W, 7)) of kernels/rewards.py's docstring; with zero_out_far the
    point-goal task reward from the previous step's root distance goal_distance_prev."""
    dp = ref["pos"] - st["body_pos"]
    dv = ref["lin_vel"] - st["body_lin_vel"]
    dw = ref["ang_vel"] - st["body_ang_vel"]
    dq = qmul(ref["quat"], qconj(st["body_quat"]))
    theta = 2.0 * np.arctan2(np.linalg.norm(dq[..., :3], axis=-1), np.abs(dq[..., 3]))
    if cfg.reward_form == "mse":
        e_p, e_v, e_w = ((d ** 2).mean(axis=-1).mean(axis=1) for d in (dp, dv, dw))
        e_r = (theta ** 2).mean(axis=1)
    else:
        e_p, e_v, e_w = (np.linalg.norm(d, axis=-1).mean(axis=1) for d in (dp, dv, dw))
        e_r = theta.mean(axis=1)
    r_p, r_r = np.exp(-cfg.k_pos * e_p), np.exp(-cfg.k_rot * e_r)
    r_v, r_w = np.exp(-cfg.k_vel * e_v), np.exp(-cfg.k_ang_vel * e_w)
    r_im = cfg.w_pos * r_p + cfg.w_rot * r_r + cfg.w_vel * r_v + cfg.w_ang_vel * r_w
    power = qfrc[:, 6:] * qvel[:, 6:]
    power = np.abs(power).sum(axis=1) if cfg.energy_form == "abs_power" else (power ** 2).sum(axis=1)
    r_e = np.where(progress <= cfg.energy_skip_steps, 0.0, -cfg.energy_coef * power)
    r_task, r_pg = r_im, np.zeros_like(r_im)
    if cfg.zero_out_far:
        d = np.linalg.norm(ref["pos"][:, 0] - st["body_pos"][:, 0], axis=-1)
        r_pg = cfg.point_goal_scale * np.minimum(goal_distance_prev - d, cfg.point_goal_cap)
        r_task = np.where(d > cfg.close_distance, r_pg, r_pg + cfg.near_imitation_weight * r_im)
    reward = cfg.task_reward_weight * (r_task + r_e)
    return reward, np.stack([r_p, r_r, r_v, r_w, r_im, r_e, r_pg], axis=1)


def np_terminated(st, ref, progress, names, cfg, recovery_left=0):
    """Either rule after the first step, none while a recovery grace lasts."""
    dist = np.linalg.norm(ref["pos"] - st["body_pos"], axis=-1)  # (W, nb)
    if cfg.use_eval_rule:
        keep = np.array([n not in EVAL_EXCLUDE for n in names])
        far = dist[:, keep].mean(axis=1) > cfg.eval_distance
    else:
        keep = np.array([n not in TERMINATION_EXCLUDE for n in names])
        far = (dist[:, keep] > cfg.termination_distance).any(axis=1)
    return far & (progress > 1) & (np.asarray(recovery_left) <= 0)


def launch_reward(env, ref_pos, ref_quat, ref_lin, ref_ang, progress, recovery_left=None):
    """The env's reward kernel on its current simulator state against the given reference."""
    W = env.num_worlds
    s = env.sim._s
    f = lambda a, dt: wp.from_torch(a.contiguous(), dtype=dt)  # noqa: E731
    prog = wp.array(np.asarray(progress, np.int32), dtype=int, device="cpu")
    rec = wp.array(np.zeros(W, np.int32) if recovery_left is None else np.asarray(recovery_left, np.int32),
                   dtype=int, device="cpu")
    mtime = wp.zeros(W, dtype=float, device="cpu")  # reference time 0: never truncated here
    reward = wp.zeros(W, dtype=float, device="cpu")
    terms = wp.zeros((W, NUM_TERMS), dtype=float, device="cpu")
    flags = [wp.zeros(W, dtype=wp.bool, device="cpu") for _ in range(3)]
    wp.launch(imitation_reward_kernel, dim=W,
              inputs=[s.body_pos, s.body_quat, s.body_lin_vel, s.body_ang_vel, s.qvel, s.qfrc_actuator, s.diverged,
                      f(ref_pos, wp.vec3), f(ref_quat, wp.quat), f(ref_lin, wp.vec3), f(ref_ang, wp.vec3), prog,
                      mtime, env._clip_id, env._clip_duration, rec, env._term_mask, env._eval_mask,
                      env._reward_params, env._end_params, wp.zeros(W, dtype=float, device="cpu")],
              outputs=[reward] + [terms] + flags, device="cpu")
    t = wp.to_torch
    return t(reward).clone(), t(terms).clone(), t(flags[0]).clone()


# --- 1. shapes and dtypes ---------------------------------------------------------------------
def test_defaults_match_the_public_code():
    """The reward, energy, termination and control settings of facts.md (the released PHC
    config): the numpy oracles read their weights from the config, so only this pins them."""
    c = ImitationConfig()
    assert (c.w_pos, c.w_rot, c.w_vel, c.w_ang_vel) == (0.5, 0.3, 0.1, 0.1)
    assert (c.k_pos, c.k_rot, c.k_vel, c.k_ang_vel) == (100.0, 10.0, 0.1, 0.1)
    assert (c.reward_form, c.energy_form, c.energy_coef) == ("mse", "abs_power", 5.0e-4)
    assert (c.termination_distance, c.self_collision, c.action_mode) == (0.25, True, "phc")
    assert (c.physics_dt, c.substeps) == (1.0 / 120.0, 4) and abs(c.control_dt - 1.0 / 30.0) < 1e-12


@pytest.mark.parametrize("cfg, goal_dim", [({}, 576), ({"goal_form": "keypoints"}, 216),
                                           ({"tracked_bodies": VR_BODIES}, 72)])
def test_shapes_and_dtypes(motions_path, cfg, goal_dim):
    W = 3
    env = make_env(motions_path, W, **cfg)
    obs = env.reset()
    assert env.obs_dim == 358 + goal_dim and env.act_dim == 69
    assert env.obs_layout == {"self": slice(0, 358), "goal": slice(358, 358 + goal_dim)}
    assert obs.shape == (W, 358 + goal_dim) and obs.dtype == torch.float32
    obs, reward, done, info = env.step(torch.zeros(W, env.act_dim))
    assert obs.shape == (W, 358 + goal_dim) and obs.dtype == torch.float32
    assert reward.shape == (W,) and reward.dtype == torch.float32
    assert done.shape == (W,) and done.dtype == torch.bool
    for k in ("terminated", "truncated", "diverged", "contact_overflow"):
        assert info[k].shape == (W,) and info[k].dtype == torch.bool, k
    assert set(info["reward_terms"]) == set(TERM_NAMES)
    for v in info["reward_terms"].values():
        assert v.shape == (W,) and v.dtype == torch.float32
    assert info["clip_id"].shape == (W,) and info["clip_id"].dtype == torch.int64
    assert info["episode_length"].shape == (W,) and info["episode_length"].dtype == torch.int32
    assert info["body_pos"].shape == (W, 24, 3) and info["ref_body_pos"].shape == (W, 24, 3)
    assert torch.equal(done, info["terminated"] | info["truncated"])


def test_info_flags_the_worlds_whose_contacts_overflowed(motions_path):
    """A standing humanoid has about 30 contacts: 128 slots hold them, 8 do not, and the worlds
    that dropped some say so in info (the Simulator's per-world count of the last physics step)."""
    from warp_sim.simulator import ContactParams

    for slots, any_overflow in ((128, False), (8, True)):
        env = ImitationEnv(str(motions_path), 4, device="cpu", contact_params=ContactParams(max_contacts=slots))
        env.reset()
        _, _, _, info = env.step(torch.zeros(4, env.act_dim))
        assert torch.equal(info["contact_overflow"], env.sim.contact_overflow > 0)
        assert bool(info["contact_overflow"].any()) == any_overflow, slots


# --- 2. invariance under a turn about z and a horizontal shift of the whole scene ----------
@pytest.mark.parametrize("cfg", [{}, {"goal_form": "keypoints"}])
def test_observations_invariant_to_yaw_and_horizontal_shift(motions_path, cfg):
    env = make_env(motions_path, 4, seed=3, **cfg)
    env.reset()
    run(env, 6, torch.Generator().manual_seed(1))
    env._observe()
    before = env.obs.clone()
    pos_before = env.sim.body_pos.clone()
    angle, shift = 1.234, np.array([3.0, -2.0, 0.0])
    R = qz(angle)
    sim = env.sim
    qpos, qvel = sim.qpos.double().numpy().copy(), sim.qvel.double().numpy().copy()
    qpos[:, 0:3] = qrot(R, qpos[:, 0:3]) + shift
    qpos[:, 3:7] = qmul(np.broadcast_to(R, (4, 4)), qpos[:, 3:7])
    qvel[:, 0:3] = qrot(R, qvel[:, 0:3])  # world-frame root velocity turns; qvel[3:6] is root-local
    sim.qpos.copy_(torch.from_numpy(qpos))
    sim.qvel.copy_(torch.from_numpy(qvel))
    sim.kinematics()
    # the reference placement p = turn p_clip + shift becomes R turn p_clip + R shift + s
    turn, ref_shift = env._t["ref_turn"].double().numpy(), env._t["ref_shift"].double().numpy()
    env._t["ref_turn"].copy_(torch.from_numpy(qmul(np.broadcast_to(R, turn.shape), turn)))
    env._t["ref_shift"].copy_(torch.from_numpy(qrot(R, ref_shift) + shift))
    env._observe()
    after = env.obs.clone()
    # the whole scene moved rigidly (bodies by R p + s), the observations did not
    np.testing.assert_allclose(env.sim.body_pos.numpy(), qrot(R, pos_before.double().numpy()) + shift, atol=1e-4)
    assert (env.sim.body_pos - pos_before).norm(dim=-1).min() > 0.5
    assert torch.isfinite(after).all()
    np.testing.assert_allclose(after.numpy(), before.numpy(), atol=1e-4, rtol=0)


# --- 3. the reward is at its maximum when the simulated state is the reference --------------
def test_reward_maximal_at_reference(motions_path):
    env = make_env(motions_path, 4, seed=5)
    env.reset()  # random start times and headings: the sim is put at the reference
    ref = env._ref_start
    t = wp.to_torch
    sim = env.sim
    # reset placed the simulator at the start reference
    np.testing.assert_allclose(sim.body_pos.numpy(), t(ref.pos).numpy(), atol=5e-4)
    # (a) the kernel against the simulator's own state: every term exactly at its maximum
    progress = np.full(4, 10, np.int32)  # past the energy skip; qfrc_actuator is 0 after a reset
    reward, terms, term = launch_reward(env, sim.body_pos, sim.body_quat, sim.body_lin_vel, sim.body_ang_vel,
                                        progress)
    assert torch.all(terms[:, :4] == 1.0) and torch.allclose(terms[:, 4], torch.ones(4), atol=1e-6)
    assert torch.all(terms[:, 5] == 0.0)
    cfg = env.config
    assert math.isclose(cfg.w_pos + cfg.w_rot + cfg.w_vel + cfg.w_ang_vel, 1.0)
    assert torch.allclose(reward, torch.ones(4), atol=1e-6) and not term.any()
    # (b) against the placed reference the env built for the reset: the pose terms are 1 up to
    # float32 rounding. The velocity terms are not: the library's body velocities are smoothed
    # finite differences (PHC's poselib), the reset state's come from unsmoothed dof velocities.
    reward, terms, term = launch_reward(env, t(ref.pos), t(ref.quat), t(ref.lin_vel), t(ref.ang_vel), progress)
    np.testing.assert_allclose(terms.numpy()[:, :2], 1.0, atol=1e-4)
    assert (terms[:, 2:4] > 0.5).all() and not term.any()


# --- 4. kernels against numpy on a random-ish state -------------------------------------------
@pytest.mark.parametrize("cfg", [{}, {"goal_form": "keypoints"}, {"tracked_bodies": VR_BODIES}])
def test_observations_match_numpy(motions_path, cfg):
    env = make_env(motions_path, 4, seed=11, **cfg)
    env.reset()
    run(env, 7, torch.Generator().manual_seed(2))
    st, ref = np_state(env), np_ref(env._ref_next)
    names = list(env.model.body_name)
    bodies = list(range(24)) if env.config.tracked_bodies is None else [names.index(b) for b in VR_BODIES]
    expected = np.concatenate([np_self_obs(st), np_goal_obs(st, ref, bodies, env.config.goal_form)], axis=1)
    assert expected.shape == tuple(env.obs.shape)
    obs = env.obs.numpy()
    np.testing.assert_allclose(obs[:, :358], expected[:, :358], atol=1e-4, rtol=1e-4)
    np.testing.assert_allclose(obs[:, 358:], expected[:, 358:], atol=1e-4, rtol=1e-4)
    # the goal really is the next step's reference: start time + (progress + 1) control steps
    t_next = env._t["start_time"] + (env._t["progress"] + 1).float() * env.config.control_dt
    assert torch.allclose(env._t["query_time"], t_next)


# the public PHC code's AMP frame: every joint but the root's, the hands' and the toes', and
# four key bodies (facts.md section 2), written out here rather than imported from the env
AMP_JOINTS_EXCLUDED = ("Pelvis", "L_Hand", "R_Hand", "L_Toe", "R_Toe")
AMP_KEYS = ("R_Ankle", "L_Ankle", "R_Wrist", "L_Wrist")


def np_amp_frame(st, qvel, names, parent):
    """(W, 196) one AMP frame: root height | heading-frame root rotation (6) | heading-frame root
    linear and angular velocity | each AMP joint's local rotation (6) | its 3 dof velocities |
    key bodies - root in the heading frame."""
    p, q, v, om = st["body_pos"], st["body_quat"], st["body_lin_vel"], st["body_ang_vel"]
    W = p.shape[0]
    hinv = heading_inv(q[:, 0])
    joints = [b for b, n in enumerate(names) if n not in AMP_JOINTS_EXCLUDED]
    keys = [names.index(n) for n in AMP_KEYS]
    local = np.stack([qmul(qconj(q[:, parent[b]]), q[:, b]) for b in joints], axis=1)
    dof = np.stack([qvel[:, 6 + 3 * (b - 1):9 + 3 * (b - 1)] for b in joints], axis=1)
    key_pos = np.stack([qrot(hinv, p[:, k] - p[:, 0]) for k in keys], axis=1)
    return np.concatenate([p[:, 0, 2:3], tan_norm(qmul(hinv, q[:, 0])), qrot(hinv, v[:, 0]), qrot(hinv, om[:, 0]),
                           tan_norm(local).reshape(W, -1), dof.reshape(W, -1), key_pos.reshape(W, -1)], axis=1)


def test_amp_features_match_numpy(motions_path):
    """The newest frame of the AMP history is the numpy frame of the state after the step, the
    one before it the previous step's (no auto reset, so no history is refilled)."""
    env = make_env(motions_path, 4, seed=17, auto_reset=False, compute_amp_obs=True)
    env.reset()
    names, parent = list(env.model.body_name), np.asarray(env.model.body_parent)
    gen = torch.Generator().manual_seed(6)
    frames = []
    for _ in range(3):
        env.step(random_actions(env, gen) * 0.5)
        frames.append(np_amp_frame(np_state(env), env.sim.qvel.double().numpy(), names, parent))
    d = frames[-1].shape[1]
    assert d == env.amp_obs_dim == 196
    hist = env.amp_obs.numpy().reshape(4, env.config.amp_steps, d)
    np.testing.assert_allclose(hist[:, 0], frames[-1], atol=1e-4, rtol=1e-4)
    np.testing.assert_allclose(hist[:, 1], frames[-2], atol=1e-4, rtol=1e-4)
    np.testing.assert_allclose(hist[:, 2], frames[-3], atol=1e-4, rtol=1e-4)
    assert np.abs(frames[-1] - frames[-2]).max() > 1e-2  # the frames moved


FAR_STARTS = dict(zero_out_far=True, far_init_prob=0.5, far_init_min_distance=0.5, far_init_max_distance=2.0)


def test_far_reference_masking_matches_numpy(motions_path):
    """zero_out_far: worlds placed 0.1 (kept), 1 and 4 m (clipped to far_distance) from their
    reference, and one 1 m off with the root alone tracked, against the numpy masking."""
    env = make_env(motions_path, 4, seed=13, zero_out_far=True)
    env.reset()
    run(env, 3, torch.Generator().manual_seed(5))
    sim = env.sim
    q = sim.qpos.clone()
    ref_root = wp.to_torch(env._ref_next.pos)[:, 0]
    for w, off in enumerate((0.1, 1.0, 4.0, 1.0)):
        q[w, 0:2] = ref_root[w, 0:2] + torch.tensor([off, 0.0])
    sim.qpos.copy_(q)
    sim.kinematics()
    env._observe()
    st, ref = np_state(env), np_ref(env._ref_next)
    far = (env.config.close_distance, env.config.far_distance)
    expected = np_goal_obs(st, ref, list(range(24)), "full", far)
    np.testing.assert_allclose(env.obs.numpy()[:, 358:], expected, atol=1e-4, rtol=1e-4)
    # the masking did something: the unmasked formula differs in the far worlds only
    plain = np_goal_obs(st, ref, list(range(24)), "full")
    differs = np.abs(plain - expected).max(axis=1) > 1e-3
    assert differs.tolist() == [False, True, True, True]
    # the distance the point-goal reward will compare with is the one this observation shows
    d = np.linalg.norm(ref["pos"][:, 0] - st["body_pos"][:, 0], axis=-1)
    np.testing.assert_allclose(env._t["goal_distance"].numpy(), d, atol=1e-5)


@pytest.mark.parametrize("reward_form, energy_form, task_weight, extra",
                         [("mse", "abs_power", 1.0, {}), ("norm", "squared", 0.5, {}), ("mse", "squared", 1.0, {}),
                          ("norm", "abs_power", 1.0, {}), ("mse", "abs_power", 0.5, FAR_STARTS)])
def test_reward_matches_numpy(motions_path, reward_form, energy_form, task_weight, extra):
    # no auto reset: after the step the simulator still holds the state the reward saw
    env = make_env(motions_path, 4, seed=7, auto_reset=False, reward_form=reward_form, energy_form=energy_form,
                   task_reward_weight=task_weight, random_heading=True, **extra)
    env.reset()
    if extra:  # the point-goal reward: some worlds start 0.5-2 m from their reference, some on it
        start = (wp.to_torch(env._ref_start.pos)[:, 0] - env.sim.body_pos[:, 0]).norm(dim=1)
        assert int((start > env.config.close_distance).sum()) in (1, 2, 3)
    gen = torch.Generator().manual_seed(4)
    names = list(env.model.body_name)
    for step in range(5):
        # d_prev: the root distance the observation shows, to the goal reference (the next step's
        # time), which is the reference this step's reward compares with
        d_prev = np.linalg.norm(np_ref(env._ref_next)["pos"][:, 0] - np_state(env)["body_pos"][:, 0], axis=-1)
        _, reward, _, info = env.step(random_actions(env, gen) * 0.3)
        st, ref = np_state(env), np_ref(env._ref_now)
        progress = env._t["progress"].numpy()
        exp_r, exp_terms = np_reward(st, ref, env.sim.qvel.double().numpy(), env.sim.qfrc_actuator.double().numpy(),
                                     progress, env.config, d_prev)
        got_terms = np.stack([info["reward_terms"][n].numpy() for n in TERM_NAMES], axis=1)
        np.testing.assert_allclose(got_terms, exp_terms, rtol=2e-4, atol=1e-5, err_msg=f"step {step}")
        np.testing.assert_allclose(reward.numpy(), exp_r, rtol=2e-4, atol=1e-5, err_msg=f"step {step}")
        # termination (0.25 m rule, progress > 1) where no world is near the threshold
        dist = np.linalg.norm(ref["pos"] - st["body_pos"], axis=-1)
        if np.all(np.abs(dist - 0.25) > 1e-4):
            np.testing.assert_array_equal(info["terminated"].numpy(),
                                          np_terminated(st, ref, progress, names, env.config,
                                                        env._t["recovery_left"].numpy()))
    # the penalty was active (past the energy skip) and the terms were informative (neither 0 nor 1)
    active = progress > env.config.energy_skip_steps
    assert active.any() and (exp_terms[active, 5] < 0).all()
    assert (exp_terms[:, 6] != 0).all() == bool(extra)
    assert ((exp_terms[:, :4] > 1e-3) & (exp_terms[:, :4] < 0.999)).any()


# --- 5. termination at the threshold ---------------------------------------------------------
def test_termination_rule_in_kernel(motions_path):
    """The rule on exact displacements: the simulated state is the reference except for one body."""
    env = make_env(motions_path, 6, seed=1)
    env.start_clips([0, 1, 2, 3, 4, 5])
    sim = env.sim
    names = list(env.model.body_name)
    pos = sim.body_pos.clone()
    head, ankle, hand = names.index("Head"), names.index("L_Ankle"), names.index("R_Hand")
    # world: (body, x displacement, progress, recovery_left) -> terminated?
    cases = [(head, 0.24, 2, 0, False), (head, 0.26, 2, 0, True), (head, 0.26, 1, 0, False),
             (ankle, 1.0, 5, 0, False), (hand, 0.26, 5, 0, True), (head, 0.26, 5, 3, False)]
    prog, rec = [], []
    for w, (b, dx, p, r, _) in enumerate(cases):
        pos[w, b, 0] += dx
        prog.append(p)
        rec.append(r)
    _, _, term = launch_reward(env, pos, sim.body_quat, sim.body_lin_vel, sim.body_ang_vel, prog, rec)
    assert term.tolist() == [c[-1] for c in cases]
    for b in TERMINATION_EXCLUDE:  # every excluded body, displaced 1 m alone
        p2 = sim.body_pos.clone()
        p2[:, names.index(b), 0] += 1.0
        _, _, term = launch_reward(env, p2, sim.body_quat, sim.body_lin_vel, sim.body_ang_vel, [5] * 6)
        assert not term.any(), b

    # the evaluation rule: mean distance over the eval bodies (hands and toes excluded)
    env_e = make_env(motions_path, 4, seed=1, use_eval_rule=True)
    env_e.start_clips([0, 1, 2, 3])
    s = env_e.sim
    n_eval = sum(n not in EVAL_EXCLUDE for n in names)
    assert n_eval == 20
    pos = s.body_pos.clone()
    keep = torch.tensor([n not in EVAL_EXCLUDE for n in names])
    pos[0, keep, 0] += 0.49  # mean 0.49
    pos[1, keep, 0] += 0.51  # mean 0.51
    pos[2, ~keep, 0] += 5.0  # only excluded bodies far
    pos[3, names.index("Head"), 0] += 0.51 * n_eval  # one body carries the whole mean, at progress 2
    _, _, term = launch_reward(env_e, pos, s.body_quat, s.body_lin_vel, s.body_ang_vel, [5, 5, 5, 2])
    assert term.tolist() == [False, True, False, True]
    # after the first step only, as the training rule (the public code's progress_buf > 1 gate)
    _, _, term = launch_reward(env_e, pos, s.body_quat, s.body_lin_vel, s.body_ang_vel, [1, 1, 1, 1])
    assert not term.any()


def _threshold_shift(d, names, cfg):
    """Smallest x shift s >= 0 of the reference at which the rule of cfg triggers, d = ref - sim (nb, 3)."""
    if not cfg.use_eval_rule:
        keep = [i for i, n in enumerate(names) if n not in TERMINATION_EXCLUDE]
        thr = cfg.termination_distance
        cands = [-d[i, 0] + math.sqrt(thr ** 2 - d[i, 1] ** 2 - d[i, 2] ** 2) for i in keep
                 if d[i, 1] ** 2 + d[i, 2] ** 2 < thr ** 2]
        return min(c for c in cands if c >= 0.0)
    keep = [i for i, n in enumerate(names) if n not in EVAL_EXCLUDE]
    mean = lambda s: np.linalg.norm(d[keep] + np.array([s, 0.0, 0.0]), axis=1).mean()  # noqa: E731
    lo, hi = 0.0, 5.0
    assert mean(lo) < cfg.eval_distance < mean(hi)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if mean(mid) < cfg.eval_distance else (lo, mid)
    return hi


def tracking_actions(env):
    """Actions whose PD targets are the next step's reference pose: keeps the humanoid near the clip."""
    return wp.to_torch(env._ref_next.clip["dof_pos"]) / wp.to_torch(env._action_scale)


@pytest.mark.parametrize("cfg", [{}, {"use_eval_rule": True}])
def test_termination_threshold_through_step(motions_path, cfg):
    """Through env.step: the reference of world 0 is shifted in x by the smallest shift that
    crosses the rule (found from a replayed step) minus / plus 1 cm."""
    env = make_env(motions_path, 3, seed=2, **cfg)
    env.start_clips([0, 2, 5])
    for _ in range(2):
        env.step(tracking_actions(env))
    saved = env.state_dict()
    action = tracking_actions(env).clone()
    _, _, _, info = env.step(action)
    assert env._t["progress"].tolist() == [3, 3, 3] and not info["terminated"].any()
    d = (info["ref_body_pos"][0] - info["body_pos"][0]).double().numpy()
    s_star = _threshold_shift(d, list(env.model.body_name), env.config)
    for delta, expect in ((-0.01, False), (0.01, True)):
        env.load_state_dict(saved)
        env._t["ref_shift"][0, 0] += s_star + delta
        _, _, _, info = env.step(action)
        assert info["terminated"].tolist() == [expect, False, False], delta


# --- 6. masked resets leave the other worlds untouched ---------------------------------------
def test_reset_of_some_worlds_leaves_others_bit_identical(motions_path):
    envs = [make_env(motions_path, 4, seed=21) for _ in range(2)]
    gen = [torch.Generator().manual_seed(5) for _ in range(2)]
    for e, g in zip(envs, gen):
        e.reset()
        run(e, 3, g)
    forced = [1, 3]
    envs[1]._t["ref_shift"][forced, 0] += 100.0  # their reference is far away: they terminate
    a = random_actions(envs[0], gen[0])
    outs = [e.step(a.clone()) for e in envs]
    assert outs[1][3]["terminated"][forced].all()
    assert (envs[1]._t["progress"][forced] == 0).all()  # new episodes began there
    keep = [0, 2]
    assert torch.equal(outs[0][2][keep], outs[1][2][keep])
    for name in ("qpos", "qvel", "body_pos", "body_quat", "body_lin_vel", "body_ang_vel"):
        assert torch.equal(getattr(envs[0].sim, name)[keep], getattr(envs[1].sim, name)[keep]), name
    assert torch.equal(outs[0][0][keep], outs[1][0][keep])  # obs
    assert torch.equal(outs[0][1][keep], outs[1][1][keep])  # reward
    for k in ("clip_id", "start_time", "progress", "ref_turn", "ref_shift"):
        assert torch.equal(envs[0]._t[k][keep], envs[1]._t[k][keep]), k


# --- 7. a diverged world is reset and flagged ------------------------------------------------
@pytest.mark.parametrize("bad", [float("nan"), 1.0e7])
def test_diverged_world_is_reset_and_flagged(motions_path, bad):
    env = make_env(motions_path, 3, seed=4)
    env.reset()
    gen = torch.Generator().manual_seed(3)
    run(env, 2, gen)
    env.sim.qvel[1, 10] = bad
    length = int(env._t["progress"][1]) + 1
    obs, reward, done, info = env.step(random_actions(env, gen))
    assert info["diverged"].tolist() == [False, True, False]
    assert info["terminated"][1] and done[1] and not info["truncated"][1]
    assert reward[1] == 0.0
    assert torch.isfinite(obs).all() and torch.isfinite(reward).all()
    assert env._t["progress"][1] == 0 and env.sim.diverged[1] == 0
    assert info["episode_length"][1] == length
    # the new episode starts at its reference
    np.testing.assert_allclose(env.sim.body_pos[1].numpy(), wp.to_torch(env._ref_start.pos)[1].numpy(), atol=1e-4)
    obs, reward, done, info = env.step(random_actions(env, gen))
    assert not info["diverged"].any() and torch.isfinite(obs).all()


# --- 8. long random rollouts stay finite -----------------------------------------------------
def test_random_actions_1000_steps_finite(motions_path):
    env = make_env(motions_path, 4, seed=8)
    obs = env.reset()
    gen = torch.Generator().manual_seed(8)
    ends = 0
    for _ in range(1000):
        obs, reward, done, info = env.step(random_actions(env, gen))
        assert torch.isfinite(obs).all() and torch.isfinite(reward).all()
        ends += int(done.sum())
    assert ends > 0  # episodes ended and restarted along the way


def test_evaluation_starts_end_a_recovery_hold(motions_path):
    """start_clips on an env whose worlds were in a fail-state hold: the evaluation protocol's
    reference plays on and its termination is on from the first steps."""
    env = make_env(motions_path, 3, seed=2, recovery_episode_prob=1.0, recovery_steps=90)
    env.reset()
    env._t["recovery_left"].fill_(90)  # as a failed episode in the hold leaves them
    env.start_clips([0, 1, 2])
    assert not env._t["recovery_left"].any()
    env.step(torch.zeros(3, env.act_dim))
    assert (env._t["progress"] == 1).all()  # not frozen


# --- 9. checkpoint round trip ----------------------------------------------------------------
@pytest.mark.parametrize("action_mode", ["phc", "residual"])
def test_state_dict_round_trip(motions_path, action_mode):
    env = make_env(motions_path, 4, seed=13, action_mode=action_mode)
    env.reset()
    gen = torch.Generator().manual_seed(6)
    run(env, 4, gen)
    saved = env.state_dict()
    views_at_save = {v: getattr(env, v).clone() for v in ("current_ref_body_pos", "current_body_pos")}
    actions = [random_actions(env, gen) for _ in range(8)]

    def rollout(e):
        rec = []
        for a in actions:
            obs, reward, done, _ = e.step(a)
            rec.append((obs.clone(), reward.clone(), done.clone()))
        return rec

    first = rollout(env)
    assert any(r[2].any() for r in first)  # the replay crosses resets (the generator's draws)
    env.load_state_dict(saved)
    again = rollout(env)
    fresh = make_env(motions_path, 4, seed=999, action_mode=action_mode)  # a resumed run in a new process
    fresh.reset()  # as the runner resumes: the env initialises itself, then takes the saved state
    fresh.load_state_dict(saved)
    for view, want in views_at_save.items():  # what evaluation reads between steps, as at the save
        torch.testing.assert_close(getattr(fresh, view), want, atol=1e-6, rtol=0, msg=view)
    resumed = rollout(fresh)
    for i, (a, b, c) in enumerate(zip(first, again, resumed)):
        for x, y, z in zip(a, b, c):
            assert torch.equal(x, y) and torch.equal(x, z), f"step {i}"
