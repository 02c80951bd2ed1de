"""Actions -> PD targets in the three action modes, and fail-state starts."""

import math

import numpy as np
import pytest
import torch
import warp as wp

from tests.warp_sim.envs.test_imitation import make_env, motions_path  # noqa: F401 (fixture)


def _knee_columns(env):
    names = env.model.actuator_name
    return [names.index("L_Knee_y"), names.index("R_Knee_y")]


@pytest.mark.parametrize("mode, residual_clamp", [("phc", None), ("direct", None), ("residual", None),
                                                   ("residual", 0.0)])
def test_action_modes_give_the_documented_targets(motions_path, mode, residual_clamp):  # noqa: F811
    extra = {} if residual_clamp is None else {"residual_clamp": residual_clamp}
    env = make_env(motions_path, num_worlds=3, action_mode=mode, **extra)
    env.reset()
    g = torch.Generator().manual_seed(3)
    a = torch.rand(3, env.act_dim, generator=g) * 3.0 - 1.5  # some beyond [-1, 1]: clipped
    ref_next = wp.to_torch(env._ref_next.clip["dof_pos"]).clone()  # the goal of this step
    q_now = env.sim.qpos[:, 7:].clone()  # the joint angles the step starts from
    env.step_physics(a)
    clipped = a.clamp(-1.0, 1.0)
    if mode == "direct":
        want = clipped
    else:
        scale = torch.full((env.act_dim,), math.pi)
        scale[_knee_columns(env)] = 5.0
        want = scale * clipped + (ref_next if mode == "residual" else 0.0)
        if mode == "residual" and residual_clamp is None:  # the default: within q +- pi / 2
            assert env.config.residual_clamp == pytest.approx(math.pi / 2)
            binding = ((want - q_now).abs() > math.pi / 2).float().mean()
            assert binding > 0.2, "the case exercises the clamp"
            want = torch.minimum(torch.maximum(want, q_now - math.pi / 2), q_now + math.pi / 2)
    torch.testing.assert_close(env.sim.ctrl, want, atol=1e-5, rtol=1e-6)


def _scale(env, mode):
    scale = torch.ones(env.act_dim)
    if mode != "direct":
        scale[:] = math.pi
        scale[_knee_columns(env)] = 5.0
    return scale


@pytest.mark.parametrize("src, src_clamp, dst", [("residual", 0.0, "phc"), ("residual", math.pi / 2, "phc"),
                                                 ("residual", 0.0, "direct"), ("phc", 0.0, "residual")])
def test_relabelled_actions_give_the_other_mappings_targets(motions_path, src, src_clamp, dst):  # noqa: F811
    """relabel_actions (a residual teacher's labels for a student acting in "phc" mode): the env's
    actions that drive its PD targets to those of the other mapping, by hand: q* = s a (+ q_ref,
    clamped to q +- c), then clipped to what the env's own action range reaches."""
    env = make_env(motions_path, num_worlds=3, action_mode=dst, residual_clamp=0.0)
    env.reset()
    g = torch.Generator().manual_seed(4)
    a = torch.rand(3, env.act_dim, generator=g) * 2.4 - 1.2  # some beyond [-1, 1]: the source clips them
    ref_next = wp.to_torch(env._ref_next.clip["dof_pos"]).clone()
    q_now = env.sim.qpos[:, 7:].clone()
    src_scale, dst_scale = _scale(env, src), _scale(env, dst)
    target = src_scale * a.clamp(-1.0, 1.0) + (ref_next if src == "residual" else 0.0)
    if src == "residual" and src_clamp > 0.0:
        target = torch.minimum(torch.maximum(target, q_now - src_clamp), q_now + src_clamp)
    relabelled = env.relabel_actions(a, {"action_mode": src, "clip_actions": True, "residual_clamp": src_clamp}).clone()
    assert relabelled.abs().max() <= 1.0
    env.step_physics(relabelled)
    base = ref_next if dst == "residual" else 0.0
    reachable = ((target - base).abs() <= dst_scale).float().mean()
    assert 0.1 < reachable < 1.0, "the case has targets the env's actions reach and some they do not"
    want = base + torch.minimum(torch.maximum(target - base, -dst_scale), dst_scale)  # the nearest reachable
    torch.testing.assert_close(env.sim.ctrl, want, atol=2e-5, rtol=1e-6)


def test_relabel_actions_refuses_bad_input(motions_path):  # noqa: F811
    env = make_env(motions_path, num_worlds=2)
    env.reset()
    with pytest.raises(ValueError, match="unknown action_mode 'absolute'"):
        env.relabel_actions(torch.zeros(2, env.act_dim), {"action_mode": "absolute"})
    with pytest.raises(ValueError, match=r"actions of shape \(2, 3\)"):
        env.relabel_actions(torch.zeros(2, 3), {"action_mode": "residual"})


def test_configs_from_before_the_residual_clamp_read_as_unclamped():
    from warp_sim.envs import ImitationConfig

    old = ImitationConfig(action_mode="residual").to_dict()
    del old["residual_clamp"]
    assert ImitationConfig.from_dict(old).residual_clamp == 0.0
    with pytest.raises(ValueError, match="residual_clamp must be >= 0"):
        ImitationConfig(residual_clamp=-1.0)


def test_non_finite_actions_become_zero_targets(motions_path):  # noqa: F811
    env = make_env(motions_path, num_worlds=2, action_mode="phc")
    env.reset()
    a = torch.zeros(2, env.act_dim)
    a[0, 5] = float("nan")
    a[1, 7] = float("inf")
    env.step_physics(a)
    assert torch.isfinite(env.sim.ctrl).all()
    assert env.sim.ctrl[0, 5] == 0.0 and env.sim.ctrl[1, 7] == 0.0


def test_fallen_starts_lie_on_the_ground_with_termination_off(motions_path):  # noqa: F811
    env = make_env(motions_path, num_worlds=6, fall_init_prob=1.0, fall_pool_size=6, recovery_steps=30)
    pool = env._fall_pool
    assert pool.shape[0] >= 1 and torch.isfinite(pool).all()
    assert (pool[:, 2] < 0.6).all(), "the pooled poses are fallen (root below 0.6 m)"
    env.reset()
    assert (env.sim.qpos[:, 2] < 0.6).all()
    assert (env._t["recovery_left"] == 30).all()
    # far from the reference, yet nothing terminates during the grace period
    for _ in range(10):
        _, _, _, info = env.step(torch.zeros(6, env.act_dim))
        assert not info["terminated"].any()
    assert (env._t["progress"] == 0).all(), "the reference is held still during recovery"


def test_episode_length_counts_the_held_steps_of_a_grace(motions_path):  # noqa: F811
    """info["episode_length"] counts every control step of the episode; the reference clock
    (progress) stops while a fallen start's grace holds the reference. A fallen humanoid far from
    its reference terminates within two steps of the grace's end."""
    hold = 5
    env = make_env(motions_path, num_worlds=3, fall_init_prob=1.0, fall_pool_size=3, recovery_steps=hold)
    env.reset()
    zeros = torch.zeros(3, env.act_dim)
    for k in range(1, hold + 3):
        _, _, done, info = env.step(zeros)
        if done.any():
            break
    assert done.all(), "a lying humanoid ends its episode soon after the grace"
    assert info["terminated"].all()
    assert info["episode_length"].tolist() == [k] * 3 and k > hold
    assert (env._t["episode_steps"] == 0).all()  # the next episodes count from 0
    # a state_dict without the counter (a checkpoint from before it) takes the clock's steps
    state = env.state_dict()
    assert "episode_steps" in state
    env.step(zeros)
    state = env.state_dict()
    del state["episode_steps"]
    env.load_state_dict(state)
    assert torch.equal(env._t["episode_steps"], env._t["progress"])


def test_fail_state_starts_switch_from_the_next_episode_on(motions_path):  # noqa: F811
    """set_fail_state_starts (the runner's get-up phase): an env built without fallen starts
    builds its pool when they are first asked for; new episodes follow the new probabilities."""
    env = make_env(motions_path, num_worlds=4, recovery_steps=30, fall_pool_size=4)
    assert env._fall_pool is None
    env.reset()
    assert (env._t["recovery_left"] == 0).all() and (env.sim.qpos[:, 2] > 0.8).all()  # reference starts
    env.set_fail_state_starts(0.0, 1.0, 0.0)
    assert env._fall_pool is not None and env.config.fall_init_prob == 1.0
    assert env.config.recovery_steps == 30  # the other fields stay
    env.reset()
    assert (env.sim.qpos[:, 2] < 0.6).all() and (env._t["recovery_left"] == 30).all()
    env.set_fail_state_starts(0.0, 0.0, 0.0)
    env.reset()
    assert (env._t["recovery_left"] == 0).all() and (env.sim.qpos[:, 2] > 0.8).all()
    with pytest.raises(ValueError, match="fall_init_prob"):
        env.set_fail_state_starts(0.0, 1.5, 0.0)
    assert env.config.fall_init_prob == 0.0  # a refused setting changes nothing


def test_amp_histories_start_filled_with_the_start_frame(motions_path):  # noqa: F811
    env = make_env(motions_path, num_worlds=3, compute_amp_obs=True, random_heading=False)
    env.reset()
    assert env.amp_obs_dim == 196  # 1 + 6 + 3 + 3 + 19 * (6 + 3) + 4 * 3
    sim = env.amp_obs.view(3, 10, 196)
    ref = env.amp_obs_ref.view(3, 10, 196)
    assert torch.equal(sim, sim[:, :1].expand_as(sim)), "every frame of a new history is the start frame"
    # a reference start: the humanoid's features are the reference's (float16 library velocities)
    torch.testing.assert_close(sim[:, 0], ref[:, 0], atol=5e-3, rtol=0)
    _, _, done, info = env.step(torch.zeros(3, env.act_dim))
    new = info["amp_obs"].view(3, 10, 196)
    keep = ~done
    assert torch.equal(new[keep, 1:], sim[keep, :9]), "the history shifts by one frame per step"


def test_step_info_holds_the_transition_amp_history_before_reset(motions_path):  # noqa: F811
    # every episode is cut after 2 steps: at step 2 all worlds are reset inside step()
    env = make_env(motions_path, num_worlds=3, compute_amp_obs=True, random_heading=False, max_episode_steps=2)
    env.reset()
    _, _, done, info1 = env.step(torch.zeros(3, env.act_dim))
    assert not done.any()
    before = info1["amp_obs"].clone().view(3, 10, 196)
    before_ref = info1["amp_obs_ref"].clone().view(3, 10, 196)
    _, _, done, info2 = env.step(torch.zeros(3, env.act_dim))
    assert done.all()
    new = info2["amp_obs"].view(3, 10, 196)
    new_ref = info2["amp_obs_ref"].view(3, 10, 196)
    # the transition's history: shifted by one frame, not the new episode's start frame
    assert torch.equal(new[:, 1:], before[:, :9]) and torch.equal(new_ref[:, 1:], before_ref[:, :9])
    after = env.amp_obs.view(3, 10, 196)  # the new episodes' histories: their start frame everywhere
    assert torch.equal(after, after[:, :1].expand_as(after))
    assert not torch.equal(after[:, 0], new[:, 0])


def test_far_starts_move_the_humanoid_within_the_annulus(motions_path):  # noqa: F811
    env = make_env(motions_path, num_worlds=8, far_init_prob=1.0, far_init_min_distance=1.0,
                   far_init_max_distance=3.0, recovery_steps=20, random_heading=False)
    env.reset()
    ref_root = env.current_ref_body_pos[:, 0]
    offset = (env.sim.body_pos[:, 0, :2] - ref_root[:, :2]).norm(dim=1)
    assert ((offset > 1.0 - 1e-4) & (offset < 3.0 + 1e-4)).all(), offset
    assert offset.std() > 0.05  # random radii, not one value
    assert (env._t["recovery_left"] == 20).all()
    ended = torch.zeros(8, dtype=torch.bool)
    for _ in range(5):  # the grace period: no termination although every body is > 1 m off
        _, _, done, info = env.step(torch.zeros(8, env.act_dim))
        assert not info["terminated"].any()
        ended |= done  # a start near its clip's end reaches it (truncated) and starts again
    # unlike a fallen start's, a far start's reference moves on (the public code's zero_out_far_train)
    assert int((~ended).sum()) >= 4
    assert (env._t["progress"][~ended] == 5).all()


def test_a_fallen_start_is_not_also_moved_away(motions_path):  # noqa: F811
    """Fallen and far starts are exclusive, as the public code chains them: a far start moves a
    reference-state start only (humanoid_im_getup.py _reset_actors), so with both at 1 every
    world starts fallen under its reference root."""
    env = make_env(motions_path, num_worlds=6, fall_init_prob=1.0, fall_pool_size=6, far_init_prob=1.0,
                   far_init_min_distance=2.0, far_init_max_distance=3.0, recovery_steps=30)
    env.reset()
    assert (env.sim.qpos[:, 2] < 0.6).all()
    # a pooled pose lies where it fell while the pool was made, within a metre of its start
    offset = (env.sim.qpos[:, :2] - env.current_ref_body_pos[:, 0, :2]).norm(dim=1)
    assert (offset < 2.0).all(), offset  # none moved 2-3 m further away


def test_fail_state_probabilities_are_checked():
    from warp_sim.envs import ImitationConfig

    with pytest.raises(ValueError, match="far_init_prob"):
        ImitationConfig(far_init_prob=1.5)
    with pytest.raises(ValueError, match="far_init_min_distance"):
        ImitationConfig(far_init_min_distance=4.0, far_init_max_distance=2.0)


def test_fall_pool_is_made_with_the_envs_physics_options(motions_path, monkeypatch):  # noqa: F811
    import warp_sim
    from warp_sim.envs.imitation import ImitationConfig, ImitationEnv

    made = []
    real = warp_sim.Simulator

    def recording(*args, **kwargs):
        made.append(kwargs)
        return real(*args, **kwargs)

    monkeypatch.setattr(warp_sim, "Simulator", recording)
    from warp_sim.simulator import ContactParams

    from warp_sim import terrain

    params = ContactParams(max_contacts=96)
    flat = terrain.flat(size=8.0, spacing=0.5)
    ImitationEnv(str(motions_path), 3, device="cpu", config=ImitationConfig(fall_init_prob=1.0, fall_pool_size=3),
                 contact_params=params, step_layout="staged", terrain=flat, world_terrain=[0, 0, 0])
    assert len(made) == 2, "the env's simulator and the fall pool's"
    for kwargs in made:
        assert kwargs["contact_params"] is params and kwargs["step_layout"] == "staged"
    # the pool's poses lie on flat ground: no terrain, and no per-world map sized for the env
    assert made[0]["terrain"] is flat and "terrain" not in made[1] and "world_terrain" not in made[1]
    # with the model's floor switched off (the heightfield replaces it), the pool gets a flat
    # heightfield of its own, and its fallen poses lie on it
    made.clear()
    model = warp_sim.smpl_humanoid()
    floor = model.geom_index("floor")
    model.geom_contype[floor] = model.geom_conaffinity[floor] = 0
    env = ImitationEnv(str(motions_path), 3, device="cpu", model=model, terrain=flat, world_terrain=[0, 0, 0],
                       config=ImitationConfig(fall_init_prob=1.0, fall_pool_size=3))
    assert made[1]["terrain"] is not flat and float(np.abs(made[1]["terrain"].heights).max()) == 0.0
    assert float(env._fall_pool[:, 2].min()) > 0.05, "a fallen root lies on the ground, not below it"


def test_library_demo_rows_are_the_reference_history_at_the_drawn_times(motions_path, monkeypatch):  # noqa: F811
    from warp_sim.envs.config import eval_config

    env = make_env(motions_path, num_worlds=3, compute_amp_obs=True, random_heading=False, use_eval_rule=True)
    assert env.config == eval_config(env.config)
    env.start_clips([0, 2, 5])
    for _ in range(12):  # the reference plays on whatever the humanoid does (no resets in evaluation)
        env.step(torch.zeros(3, env.act_dim))
    lib, dt = env.motions, env.config.control_dt
    # the demo draws its clips and newest times from the library; pin them to the worlds' references
    monkeypatch.setattr(lib, "sample_clips", lambda n, generator=None: torch.tensor([0, 2, 5]))
    monkeypatch.setattr(lib, "sample_times", lambda c, generator=None, truncate=0.0, quantum=None:
                        torch.full((3,), 12 * dt - truncate))
    demo = env.sample_amp_demo(3)
    assert demo.shape == env.amp_obs_ref.shape
    # the same ten frames as the worlds' reference histories (placed, where the demo is raw: the
    # features are heading-invariant; float32 rounding of the placement)
    torch.testing.assert_close(demo, env.amp_obs_ref, atol=2e-4, rtol=0)
    monkeypatch.undo()
    # the real draws: finite, different rows, the episodes' random stream untouched, and a
    # stream that resumes with the env's state
    state = env.state_dict()
    episodes = env._gen.get_state()
    a = env.sample_amp_demo(40)
    assert torch.equal(env._gen.get_state(), episodes)
    assert torch.isfinite(a).all() and (a[1:] - a[:1]).abs().amax(1).min() > 0
    env.load_state_dict(state)
    assert torch.equal(env.sample_amp_demo(40), a)
    with pytest.raises(ValueError, match="compute_amp_obs"):
        make_env(motions_path, num_worlds=1).sample_amp_demo(1)
