"""The motion-imitation environment: the humanoid tracks reference clips of a motion library.

One control step (30 Hz) is: actions -> PD targets, ``substeps`` physics steps, the reference
at the current time (reward, episode ends), masked resets of the worlds that ended, the
reference of the next control step, observations. Every stage is a Warp kernel or a torch op on
the device; nothing synchronises with the host, so the step can be captured in a CUDA graph.
The contract with the trainers is ``warp_sim/envs/protocol.py``; the observation and reward
formulas are in ``kernels/observations.py`` and ``kernels/rewards.py``.
"""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np
import torch
import warp as wp

from kernels.episodes import (action_to_target_kernel, begin_episodes_kernel, place_reference_kernel,
                              relabel_actions_kernel, reset_to_reference_kernel)
from kernels.motion import motion_state_kernel
from kernels.observations import GOAL_FULL, GOAL_KEYPOINTS, amp_features_kernel, goal_obs_kernel, self_obs_kernel
from kernels.rewards import (ENERGY_ABS_POWER, ENERGY_SQUARED, NUM_TERMS, REWARD_MSE, REWARD_NORM, EndParams,
                             RewardParams, imitation_reward_kernel)
from warp_sim.envs.config import ACTION_MAPPING_FIELDS, EVAL_EXCLUDE, TERMINATION_EXCLUDE, ImitationConfig

DEMO_CHUNK = 32768  # demo rows per library query in sample_amp_demo (bounds its scratch)
DEMO_SEED_OFFSET = 0x5EED  # the demo stream's seed is the env's seed plus this

REWARD_TERM_NAMES = ("pos", "rot", "vel", "ang_vel", "imitation", "energy", "point_goal")
# AMP features: joints without hands and toes, and four key bodies (public PHC code)
AMP_EXCLUDE = ("Pelvis", "L_Hand", "R_Hand", "L_Toe", "R_Toe")
AMP_KEY_BODIES = ("R_Ankle", "L_Ankle", "R_Wrist", "L_Wrist")
KNEE_FLEXION_SCALE = 5.0  # the public code's "stronger knee": knee y targets are 5 a, not pi a


def action_scale(model, action_mode: str) -> np.ndarray:
    """(nu,) float32: the PD target per unit action, pi on every hinge (knee flexion 5) in the "phc"
    and "residual" modes, 1 in "direct"."""
    scale = np.ones(model.nu, np.float32)
    if action_mode in ("phc", "residual"):
        scale[:] = math.pi
        for knee in ("L_Knee_y", "R_Knee_y"):
            if knee in model.actuator_name:
                scale[model.actuator_name.index(knee)] = KNEE_FLEXION_SCALE
    return scale


def _has_ground_plane(model) -> bool:
    """Whether some body of ``model`` collides with a plane (a heightfield may replace the floor)."""
    from warp_sim.simulator import collision_pairs

    return len(collision_pairs(model, self_collision=False)[1]) > 0


class _Reference:
    """Device buffers of one reference query (clip frame and placed in the world)."""

    def __init__(self, W: int, nb: int, nd: int, dev):
        z = lambda *shape, dtype=float: wp.zeros(shape, dtype=dtype, device=dev)  # noqa: E731
        self.clip = dict(root_pos=z(W, dtype=wp.vec3), root_quat=z(W, dtype=wp.quat),
                         root_lin_vel=z(W, dtype=wp.vec3), root_ang_vel=z(W, dtype=wp.vec3),
                         dof_pos=z(W, nd), dof_vel=z(W, nd), body_pos=z(W, nb, dtype=wp.vec3),
                         body_quat=z(W, nb, dtype=wp.quat), body_lin_vel=z(W, nb, dtype=wp.vec3),
                         body_ang_vel=z(W, nb, dtype=wp.vec3))
        self.pos = z(W, nb, dtype=wp.vec3)
        self.quat = z(W, nb, dtype=wp.quat)
        self.lin_vel = z(W, nb, dtype=wp.vec3)
        self.ang_vel = z(W, nb, dtype=wp.vec3)


class ImitationEnv:
    """Batched motion imitation on the Simulator (see the module docstring and protocol.py).

    ``motions``: a motion-cache path or a ``MotionLibrary`` (on the same device).
    ``config.tracked_bodies`` picks the goal bodies; ``config.goal_form`` the goal variant.
    """

    def __init__(self, motions, num_worlds: int, device: str | None = None,
                 config: ImitationConfig | None = None, seed: int = 0, model=None,
                 auto_reset: bool | None = None, **sim_options):
        import warp_sim
        from warp_sim.data.library import MotionLibrary

        self.config = cfg = config or ImitationConfig()
        if num_worlds < 1:
            raise ValueError(f"num_worlds must be >= 1, got {num_worlds}")
        self.model = model if model is not None else warp_sim.smpl_humanoid()
        # the fall pool's simulator gets the same physics on flat ground: its poses are placed
        # under any reference root keeping their height, and the per-world terrain map is sized
        # for this env's worlds. A model without a floor plane (a heightfield replaces it) gets
        # a flat heightfield there, else its poses would fall forever.
        self._sim_options = {k: v for k, v in sim_options.items() if k not in ("terrain", "world_terrain")}
        if sim_options.get("terrain") is not None and not _has_ground_plane(self.model):
            from warp_sim import terrain

            self._sim_options["terrain"] = terrain.flat(size=8.0, spacing=0.5)
        self.sim = warp_sim.Simulator(self.model, num_worlds, device=device, dt=cfg.physics_dt,
                                      substeps=cfg.substeps, self_collision=cfg.self_collision, **sim_options)
        sim = self.sim
        self.wp_device = sim.device
        self.device = sim.qpos.device
        if isinstance(motions, (str, os.PathLike)):
            motions = MotionLibrary.load(motions, device=str(sim.device))
        self.motions = motions
        if str(wp.get_device(motions.device)) != str(sim.device):
            raise ValueError(f"motion library is on {motions.device}, the env on {sim.device}")
        m = self.model
        if motions.num_bodies != m.nbody or motions.num_dofs != m.nv - 6:
            raise ValueError(f"{getattr(motions, 'source', 'motion library')}: {motions.num_bodies} bodies / "
                             f"{motions.num_dofs} dofs, the model {m.nbody} / {m.nv - 6} (a cache built for "
                             "another humanoid?)")
        self.num_worlds = W = int(num_worlds)
        self.auto_reset = (not cfg.use_eval_rule) if auto_reset is None else bool(auto_reset)
        nb, nd, dev = m.nbody, m.nv - 6, self.wp_device
        self.num_bodies = nb
        self.act_dim = m.nu
        self._gen = torch.Generator(device=self.device)
        self._gen.manual_seed(int(seed))

        # --- layout -------------------------------------------------------------------------
        names = list(m.body_name)
        if cfg.tracked_bodies is None:
            tracked = list(range(nb))
        else:
            unknown = [b for b in cfg.tracked_bodies if b not in names]
            if unknown:
                raise ValueError(f"ImitationConfig.tracked_bodies: unknown bodies {unknown}; bodies are {names}")
            tracked = [names.index(b) for b in cfg.tracked_bodies]
        self.tracked_bodies = tracked
        per_body = 24 if cfg.goal_form == "full" else 9
        self.self_obs_dim = 1 + 3 * (nb - 1) + 12 * nb
        self.goal_obs_dim = per_body * len(tracked)
        self.obs_dim = self.self_obs_dim + self.goal_obs_dim
        self.obs_layout = {"self": slice(0, self.self_obs_dim), "goal": slice(self.self_obs_dim, self.obs_dim)}
        if cfg.tracked_bodies is None:
            term_mask = [0 if n in TERMINATION_EXCLUDE else 1 for n in names]
        else:
            term_mask = [1 if b in tracked else 0 for b in range(nb)]
        eval_mask = [0 if n in EVAL_EXCLUDE else 1 for n in names]
        i32 = lambda a: wp.array(np.asarray(a, np.int32), dtype=int, device=dev)  # noqa: E731
        self._tracked = i32(tracked)
        self._term_mask = i32(term_mask)
        self._eval_mask = i32(eval_mask)

        self._action_scale = wp.array(action_scale(m, cfg.action_mode), dtype=float, device=dev)
        self._relabeled = None  # relabel_actions' output (W, nu), made on first use
        self._mode_scales = {cfg.action_mode: self._action_scale}  # action scale per mode, for relabel_actions

        # --- per-world episode state -----------------------------------------------------------
        z = lambda *shape, dtype=float: wp.zeros(shape, dtype=dtype, device=dev)  # noqa: E731
        self._clip_id = z(W, dtype=int)
        self._start_time = z(W)
        self._progress = z(W, dtype=int)
        self._turn_angle = z(W)
        self._ref_turn = wp.array(np.tile([0.0, 0.0, 0.0, 1.0], (W, 1)).astype(np.float32), dtype=wp.quat, device=dev)
        self._ref_shift = z(W, dtype=wp.vec3)
        self._recovery_left = z(W, dtype=int)
        self._goal_distance = z(W)  # root to the goal's reference root, of the last observation
        self._query_clip = z(W, dtype=wp.int32)
        self._query_time = z(W, dtype=wp.float32)
        self._ref_now = _Reference(W, nb, nd, dev)  # reference of the current time (reward)
        self._ref_start = _Reference(W, nb, nd, dev)  # reference at new episodes' start
        self._ref_next = _Reference(W, nb, nd, dev)  # reference of the next step (goal)
        self._clip_duration = wp.from_torch(motions.clip_durations.to(torch.float32).contiguous())
        # --- outputs ----------------------------------------------------------------------------
        self._obs = z(W, self.obs_dim)
        self._reward = z(W)
        self._terms = z(W, NUM_TERMS)
        self._terminated = z(W, dtype=wp.bool)
        self._truncated = z(W, dtype=wp.bool)
        self._done = z(W, dtype=wp.bool)
        self._reset_mask = z(W, dtype=wp.bool)
        self._new_clip = z(W, dtype=int)
        self._u_time = z(W)
        self._new_turn = z(W)
        t = wp.to_torch
        self.obs = t(self._obs)
        self._t = dict(clip_id=t(self._clip_id), start_time=t(self._start_time), progress=t(self._progress),
                       turn_angle=t(self._turn_angle), ref_turn=t(self._ref_turn), ref_shift=t(self._ref_shift),
                       recovery_left=t(self._recovery_left), goal_distance=t(self._goal_distance),
                       # a recovery episode or fallen start holds its reference still during its
                       # grace; a far start's moves on (the public code's _cycle_counter)
                       hold_ref=torch.zeros(W, dtype=torch.bool, device=self.device),
                       # control steps since the episode began, held steps included (progress,
                       # the reference clock, stops during a held grace): info["episode_length"]
                       episode_steps=torch.zeros(W, dtype=torch.int32, device=self.device),
                       query_clip=t(self._query_clip),
                       query_time=t(self._query_time), reward=t(self._reward), terms=t(self._terms),
                       terminated=t(self._terminated), truncated=t(self._truncated), done=t(self._done),
                       reset=t(self._reset_mask), new_clip=t(self._new_clip), u_time=t(self._u_time),
                       new_turn=t(self._new_turn))
        self._body_pos_before_reset = torch.zeros(W, nb, 3, device=self.device)
        self._clip_id_before_reset = torch.zeros(W, dtype=torch.long, device=self.device)
        self._episode_length = torch.zeros(W, dtype=torch.int32, device=self.device)
        self._diverged_out = torch.zeros(W, dtype=torch.bool, device=self.device)
        self._overflow_out = torch.zeros(W, dtype=torch.bool, device=self.device)
        self._last_ref = self._ref_start

        rp = RewardParams()
        rp.form = REWARD_MSE if cfg.reward_form == "mse" else REWARD_NORM
        rp.w_pos, rp.w_rot, rp.w_vel, rp.w_ang_vel = cfg.w_pos, cfg.w_rot, cfg.w_vel, cfg.w_ang_vel
        rp.k_pos, rp.k_rot, rp.k_vel, rp.k_ang_vel = cfg.k_pos, cfg.k_rot, cfg.k_vel, cfg.k_ang_vel
        rp.energy_form = ENERGY_ABS_POWER if cfg.energy_form == "abs_power" else ENERGY_SQUARED
        rp.energy_coef = float(cfg.energy_coef)
        rp.energy_skip_steps = int(cfg.energy_skip_steps)
        rp.task_weight = float(cfg.task_reward_weight)
        rp.dof_start = 6
        rp.point_goal = int(cfg.zero_out_far)
        rp.close_distance = float(cfg.close_distance)
        rp.point_goal_scale = float(cfg.point_goal_scale)
        rp.point_goal_cap = float(cfg.point_goal_cap)
        rp.near_imitation_weight = float(cfg.near_imitation_weight)
        self._reward_params = rp
        ep = EndParams()
        ep.termination_distance = float(cfg.termination_distance)
        ep.eval_distance = float(cfg.eval_distance)
        ep.use_eval_rule = int(cfg.use_eval_rule)
        ep.max_episode_steps = int(cfg.max_episode_steps)
        ep.control_dt = float(cfg.control_dt)
        self._end_params = ep

        # --- AMP history (newest frame first after `amp_obs`) ----------------------------------
        self.amp_obs_dim = 0  # features per frame (196); info["amp_obs"] holds amp_steps frames
        self.amp_steps = cfg.amp_steps
        if cfg.compute_amp_obs:
            self._amp_joints = i32([b for b in range(nb) if names[b] not in AMP_EXCLUDE])
            self._amp_keys = i32([names.index(n) for n in AMP_KEY_BODIES])
            J, K = self._amp_joints.shape[0], self._amp_keys.shape[0]
            self.amp_obs_dim = 13 + 9 * J + 3 * K
            self._amp_ring = z(W, cfg.amp_steps * self.amp_obs_dim)
            self._amp_ref_ring = z(W, cfg.amp_steps * self.amp_obs_dim)
            self._amp_frame = z(W, self.amp_obs_dim)  # one frame, written where an episode starts
            self._amp_ref_frame = z(W, self.amp_obs_dim)
            self._amp_slot = z(W, dtype=int)
            self._body_parent = i32(m.body_parent)
            # the ring's newest slot, a device scalar: a captured step() replays with the moving head
            self._amp_head = torch.zeros((), dtype=torch.long, device=self.device)
            self._amp_back = torch.arange(cfg.amp_steps, device=self.device)  # frames back from the newest
            # the discriminator's real side drawn from the library (sample_amp_demo): its own
            # stream, so that asking for demo rows does not change the episodes
            self._demo_gen = torch.Generator(device=self.device)
            self._demo_gen.manual_seed(int(seed) + DEMO_SEED_OFFSET)
            self._demo_out: dict[int, tuple] = {}  # rows per chunk -> (features, slot)
        self._fall_pool = None
        self._fall_pool_seed = int(seed)
        if cfg.fall_init_prob > 0.0:
            self.build_fall_pool(cfg.fall_pool_size or min(1024, 4 * W), seed=seed)
        self._started = False

    # --- protocol ----------------------------------------------------------------------------
    def reset(self) -> torch.Tensor:
        """Every world starts a new episode (reference state init); returns the observations."""
        self._t["reset"].fill_(True)
        self._begin_episodes(random=True)
        self._observe()
        self._started = True
        return self.obs

    def start_clips(self, clip_ids) -> torch.Tensor:
        """Evaluation start: world i at frame 0 of clip clip_ids[i], no heading turn."""
        ids = torch.as_tensor(clip_ids, device=self.device).reshape(-1)
        if ids.numel() != self.num_worlds:
            raise ValueError(f"start_clips needs {self.num_worlds} clip ids, got {ids.numel()}")
        if ids.dtype.is_floating_point:
            raise ValueError("start_clips: clip ids must be integers")
        if int(ids.min()) < 0 or int(ids.max()) >= self.motions.num_clips:
            raise ValueError(f"start_clips: clip ids must be in [0, {self.motions.num_clips})")
        self._t["reset"].fill_(True)
        self._t["new_clip"].copy_(ids.to(torch.int32))
        self._t["new_turn"].zero_()
        self._t["recovery_left"].zero_()  # a training env's recovery hold must not outlive it
        self._t["hold_ref"].zero_()
        self._t["episode_steps"].zero_()
        self._launch_begin(random_start=0)
        self._reset_state()
        if self.config.compute_amp_obs:
            self._fill_amp_history()
        self._observe()
        self._started = True
        return self.obs

    def step(self, actions: torch.Tensor):
        if not self._started:
            raise RuntimeError("call env.reset() (or env.start_clips) before env.step()")
        if actions.shape != (self.num_worlds, self.act_dim):
            raise ValueError(f"actions must be ({self.num_worlds}, {self.act_dim}), got {tuple(actions.shape)}")
        self.step_physics(actions)
        self.step_rewards()
        amp = self.config.compute_amp_obs
        if amp:
            # the histories of this step's transition, taken before resets refill the worlds that
            # start a new episode: what a discriminator must score for this step
            amp_obs, amp_obs_ref = self.amp_obs, self.amp_obs_ref
        self.step_resets()
        self._observe()
        t = self._t
        info = {
            "terminated": t["terminated"], "truncated": t["truncated"], "diverged": self._diverged_out,
            "reward_terms": {n: t["terms"][:, i] for i, n in enumerate(REWARD_TERM_NAMES)},
            "clip_id": self._clip_id_before_reset, "episode_length": self._episode_length,
            "body_pos": self._body_pos_before_reset, "ref_body_pos": wp.to_torch(self._ref_now.pos),
            # contact candidates dropped for lack of slots in the last physics step (a sprawled
            # humanoid can overflow ContactParams.max_contacts): that world's contacts are incomplete
            "contact_overflow": self._overflow_out,
        }
        if amp:
            # a diverged world's last frame may hold non-finite values: it gets its new episode's
            # history instead (AMP observations are never NaN, like the observations)
            info["amp_obs"] = torch.where(self._diverged_out[:, None], self.amp_obs, amp_obs)
            info["amp_obs_ref"] = amp_obs_ref
        return self.obs, t["reward"], t["done"], info

    # the stages of a step, separately callable so that the benchmark can time each
    def step_physics(self, actions: torch.Tensor) -> None:
        """Actions -> PD targets, then ``substeps`` physics steps."""
        sim = self.sim
        actions = actions.detach().to(device=self.device, dtype=torch.float32).contiguous()
        wp.launch(action_to_target_kernel, dim=(self.num_worlds, self.act_dim),
                  inputs=[wp.from_torch(actions), self._action_scale, int(self.config.clip_actions),
                          int(self.config.action_mode == "residual"), self._ref_next.clip["dof_pos"],
                          float(self.config.residual_clamp), sim._s.qpos],
                  outputs=[sim._s.ctrl], device=self.wp_device)
        sim.step()

    def relabel_actions(self, actions: torch.Tensor, mapping: dict) -> torch.Tensor:
        """The actions in this env's action mapping that give, at the current state, the PD targets
        that ``actions`` give under ``mapping`` (a dict with ImitationConfig's ``action_mode``,
        ``clip_actions`` and ``residual_clamp``; missing keys are this env's), clipped to this
        env's action range where it clips. For a teacher trained with other actions, e.g. a
        residual teacher's labels for a student acting in "phc" mode (train/distill_pulse.py).
        Call it on the observation's state, before step(); the result (W, act_dim) is a buffer
        that the next call overwrites."""
        cfg = self.config
        src = {name: mapping.get(name, getattr(cfg, name)) for name in ACTION_MAPPING_FIELDS}
        if src["action_mode"] not in ("phc", "direct", "residual"):
            raise ValueError(f"relabel_actions: unknown action_mode {src['action_mode']!r}")
        if self._relabeled is None:
            self._relabeled = torch.zeros(self.num_worlds, self.act_dim, device=self.device)
        actions = actions.detach().to(device=self.device, dtype=torch.float32).contiguous()
        if tuple(actions.shape) != (self.num_worlds, self.act_dim):
            raise ValueError(f"relabel_actions: actions of shape {tuple(actions.shape)}, expected "
                             f"{(self.num_worlds, self.act_dim)}")
        src_scale = self._mode_scales.get(src["action_mode"])
        if src_scale is None:  # once per mode, not per step (no host copy in the loop)
            src_scale = wp.array(action_scale(self.sim.model, src["action_mode"]), dtype=float, device=self.wp_device)
            self._mode_scales[src["action_mode"]] = src_scale
        wp.launch(relabel_actions_kernel, dim=(self.num_worlds, self.act_dim),
                  inputs=[wp.from_torch(actions), src_scale, int(bool(src["clip_actions"])),
                          int(src["action_mode"] == "residual"), float(src["residual_clamp"]), self._action_scale,
                          int(cfg.clip_actions), int(cfg.action_mode == "residual"), self._ref_next.clip["dof_pos"],
                          self.sim._s.qpos],
                  outputs=[wp.from_torch(self._relabeled)], device=self.wp_device)
        return self._relabeled

    def step_rewards(self) -> None:
        """The reference of the current time, rewards and episode ends."""
        sim, t = self.sim, self._t
        # while termination is off, a recovery episode or fallen start holds its reference still
        t["progress"].add_(~(t["hold_ref"] & (t["recovery_left"] > 0)))
        t["recovery_left"].sub_(1).clamp_(min=0)
        self._query(self._ref_now, 0)
        rn, s = self._ref_now, sim._s
        wp.launch(imitation_reward_kernel, dim=self.num_worlds,
                  inputs=[s.body_pos, s.body_quat, s.body_lin_vel, s.body_ang_vel, s.qvel, s.qfrc_actuator,
                          s.diverged, rn.pos, rn.quat, rn.lin_vel, rn.ang_vel, self._progress, self._query_time,
                          self._clip_id, self._clip_duration, self._recovery_left, self._term_mask,
                          self._eval_mask, self._reward_params, self._end_params, self._goal_distance],
                  outputs=[self._reward, self._terms, self._terminated, self._truncated, self._done],
                  device=self.wp_device)
        # what evaluation and the trainer read of this step, before resets overwrite it
        self._body_pos_before_reset.copy_(sim.body_pos)
        self._clip_id_before_reset.copy_(t["clip_id"])
        done = t["done"]
        t["episode_steps"].add_(1)
        torch.mul(t["episode_steps"], done, out=self._episode_length)
        # an ended episode's successor starts counting, whether reset or a recovery episode
        t["episode_steps"].masked_fill_(done, 0)
        self._diverged_out.copy_(sim.diverged)
        torch.gt(sim.contact_overflow, 0, out=self._overflow_out)
        self._last_ref = self._ref_now
        if self.config.compute_amp_obs:
            self._record_amp()

    def step_resets(self) -> None:
        """New episodes (reference state init) in the worlds that ended."""
        if not self.auto_reset:
            return
        t, cfg = self._t, self.config
        t["reset"].copy_(t["done"])
        if cfg.recovery_episode_prob > 0.0:
            # some failed worlds go on from where they fell, with termination off for a while
            u = torch.rand(self.num_worlds, device=self.device, generator=self._gen)
            recover = t["terminated"] & ~self._diverged_out & (u < cfg.recovery_episode_prob)
            t["reset"].logical_and_(~recover)
            t["recovery_left"].masked_fill_(recover, cfg.recovery_steps)
            t["hold_ref"].masked_fill_(recover, True)
        self._begin_episodes(random=True)

    # --- views for evaluation and inspection -----------------------------------------------
    @property
    def current_body_pos(self) -> torch.Tensor:
        """(W, nbody, 3) simulated body positions now."""
        return self.sim.body_pos

    @property
    def current_ref_body_pos(self) -> torch.Tensor:
        """(W, nbody, 3) reference body positions at the current time (after a start: the start
        frame; after a step: that step's time, before any reset)."""
        return wp.to_torch(self._last_ref.pos)

    @property
    def current_ref_body_quat(self) -> torch.Tensor:
        """(W, nbody, 4) xyzw reference body orientations of the same time as current_ref_body_pos."""
        return wp.to_torch(self._last_ref.quat)

    @property
    def clip_id(self) -> torch.Tensor:
        return self._t["clip_id"]

    @property
    def motion_time(self) -> torch.Tensor:
        """(W,) reference time of the current step (s)."""
        t = self._t
        return t["start_time"] + t["progress"].float() * self.config.control_dt

    def set_clip_weights(self, weights: torch.Tensor) -> None:
        """Sampling weights of the clips for new episodes (hard-negative mining)."""
        w = torch.as_tensor(weights, dtype=torch.float32, device=self.device)
        if w.shape != (self.motions.num_clips,):
            raise ValueError(f"clip weights must be ({self.motions.num_clips},), got {tuple(w.shape)}")
        self.motions.weights.copy_(w)

    # --- AMP -------------------------------------------------------------------------------
    @property
    def amp_obs(self) -> torch.Tensor:
        """(W, amp_steps * amp_obs_dim): the humanoid's last frames, newest first."""
        return self._amp_ordered(self._amp_ring)

    @property
    def amp_obs_ref(self) -> torch.Tensor:
        """The same features of the reference motion over the same times (the discriminator's real side)."""
        return self._amp_ordered(self._amp_ref_ring)

    @torch.no_grad()
    def sample_amp_demo(self, n: int) -> torch.Tensor:
        """(n, amp_steps * amp_obs_dim): AMP histories of the reference motion itself, newest frame
        first, at random times: clips by the sampling weights (``set_clip_weights``), the newest
        frame uniform in [(amp_steps - 1) * control_dt, duration] so the whole history lies in the
        clip, frames control_dt apart. The discriminator's real side as PHC / ASE draw it from
        their motion library; unlike ``amp_obs_ref`` it never holds a frozen recovery reference.
        Raw clip frames: the features are heading-invariant and take the root height as stored."""
        if not self.config.compute_amp_obs:
            raise ValueError("sample_amp_demo needs ImitationConfig.compute_amp_obs = True")
        steps, d, dt = self.config.amp_steps, self.amp_obs_dim, float(self.config.control_dt)
        lib, span = self.motions, (steps - 1) * dt
        out = torch.empty(n, steps * d, device=self.device)
        for lo in range(0, n, DEMO_CHUNK):
            m = min(DEMO_CHUNK, n - lo)
            if m not in self._demo_out:
                self._demo_out[m] = (wp.zeros((m, steps * d), dtype=float, device=self.wp_device),
                                     wp.zeros(m, dtype=int, device=self.wp_device))
            feats, slot = self._demo_out[m]
            clips = lib.sample_clips(m, generator=self._demo_gen)
            newest = lib.sample_times(clips, generator=self._demo_gen, truncate=span, quantum=None) + span
            for k in range(steps):
                st = lib.get_state(clips, newest - k * dt)
                wp.to_torch(slot).fill_(k)
                body = [wp.from_torch(st.body_pos, dtype=wp.vec3), wp.from_torch(st.body_quat, dtype=wp.quat),
                        wp.from_torch(st.body_lin_vel, dtype=wp.vec3), wp.from_torch(st.body_ang_vel, dtype=wp.vec3)]
                wp.launch(amp_features_kernel, dim=m,
                          inputs=[*body, wp.from_torch(st.dof_vel), 0, self._body_parent, self._amp_joints,
                                  self._amp_keys, slot, d],
                          outputs=[feats], device=self.wp_device)
            out[lo:lo + m].copy_(wp.to_torch(feats))
        return out

    def _amp_ordered(self, ring):
        n, d = self.config.amp_steps, self.amp_obs_dim
        r = wp.to_torch(ring).view(self.num_worlds, n, d)
        idx = (self._amp_head - self._amp_back) % n
        return r[:, idx].reshape(self.num_worlds, n * d)

    def _amp_launch(self, body, dof_vel, dof_offset, out):
        common = [self._body_parent, self._amp_joints, self._amp_keys, self._amp_slot, self.amp_obs_dim]
        wp.launch(amp_features_kernel, dim=self.num_worlds, inputs=[*body, dof_vel, dof_offset] + common,
                  outputs=[out], device=self.wp_device)

    def _record_amp(self):
        """This step's frame of the humanoid and of its reference into the AMP histories."""
        s, rn = self.sim._s, self._ref_now
        self._amp_head.add_(1).remainder_(self.config.amp_steps)
        wp.to_torch(self._amp_slot).copy_(self._amp_head.expand(self.num_worlds))
        self._amp_launch((s.body_pos, s.body_quat, s.body_lin_vel, s.body_ang_vel), s.qvel, 6, self._amp_ring)
        self._amp_launch((rn.pos, rn.quat, rn.lin_vel, rn.ang_vel), rn.clip["dof_vel"], 0, self._amp_ref_ring)

    def _fill_amp_history(self):
        """Worlds that start an episode: every frame of their AMP histories is the start frame."""
        s, r = self.sim._s, self._ref_start
        wp.to_torch(self._amp_slot).zero_()
        self._amp_launch((s.body_pos, s.body_quat, s.body_lin_vel, s.body_ang_vel), s.qvel, 6, self._amp_frame)
        self._amp_launch((r.pos, r.quat, r.lin_vel, r.ang_vel), r.clip["dof_vel"], 0, self._amp_ref_frame)
        W, n, d = self.num_worlds, self.config.amp_steps, self.amp_obs_dim
        reset = self._t["reset"][:, None, None]
        for ring, frame in ((self._amp_ring, self._amp_frame), (self._amp_ref_ring, self._amp_ref_frame)):
            rt = wp.to_torch(ring).view(W, n, d)
            rt.copy_(torch.where(reset, wp.to_torch(frame)[:, None, :], rt))

    # --- internals ---------------------------------------------------------------------------
    def _query(self, ref: _Reference, steps_ahead: int) -> None:
        """Reference of every world at start_time + (progress + steps_ahead) * control_dt."""
        t = self._t
        t["query_clip"].copy_(t["clip_id"])
        torch.add(t["start_time"], (t["progress"] + steps_ahead).float(), alpha=self.config.control_dt,
                  out=t["query_time"])
        lib, W, dev = self.motions, self.num_worlds, self.wp_device
        c = ref.clip
        wp.launch(motion_state_kernel, dim=(W, max(lib.num_dofs, lib.num_bodies)),
                  inputs=[lib._clip_start, lib._clip_len, lib._clip_fps, lib._dof_pos, lib._dof_vel,
                          lib._body_pos, lib._body_quat, lib._body_lin_vel, lib._body_ang_vel,
                          self._query_clip, self._query_time],
                  outputs=[c["root_pos"], c["root_quat"], c["root_lin_vel"], c["root_ang_vel"], c["dof_pos"],
                           c["dof_vel"], c["body_pos"], c["body_quat"], c["body_lin_vel"], c["body_ang_vel"]],
                  device=dev)
        wp.launch(place_reference_kernel, dim=(W, self.num_bodies),
                  inputs=[c["body_pos"], c["body_quat"], c["body_lin_vel"], c["body_ang_vel"], self._ref_turn,
                          self._ref_shift],
                  outputs=[ref.pos, ref.quat, ref.lin_vel, ref.ang_vel], device=dev)

    def _begin_episodes(self, random: bool) -> None:
        """New episodes in the worlds of the reset mask: clip by weight, start time, heading."""
        t, W = self._t, self.num_worlds
        t["new_clip"].copy_(torch.multinomial(self.motions.weights, W, replacement=True, generator=self._gen))
        t["u_time"].copy_(torch.rand(W, device=self.device, generator=self._gen))
        turn = torch.rand(W, device=self.device, generator=self._gen) * (2.0 * math.pi) - math.pi
        if not self.config.random_heading:
            turn.zero_()
        t["new_turn"].copy_(turn)
        self._launch_begin(random_start=1 if random else 0)
        self._reset_state()
        t["recovery_left"].masked_fill_(t["reset"], 0)
        t["hold_ref"].masked_fill_(t["reset"], False)
        t["episode_steps"].masked_fill_(t["reset"], 0)
        fallen = None
        if self.config.fall_init_prob > 0.0 and self._fall_pool is not None:
            fallen = self._start_fallen()
        if self.config.far_init_prob > 0.0:
            self._start_far(fallen)
        if self.config.compute_amp_obs:
            self._fill_amp_history()

    # --- fail-state starts -------------------------------------------------------------------
    def set_fail_state_starts(self, recovery_episode_prob: float, fall_init_prob: float,
                              far_init_prob: float) -> None:
        """Other probabilities of the fail-state starts (ImitationConfig's fields of the same
        names) from the next new episode on: a training schedule's phases (train/runner.py's
        get-up phase). Episodes under way go on as they started. The fall pool is built the first
        time fallen starts are asked for, as the constructor builds it."""
        cfg = dataclasses.replace(self.config, recovery_episode_prob=float(recovery_episode_prob),
                                  fall_init_prob=float(fall_init_prob), far_init_prob=float(far_init_prob))
        if cfg.fall_init_prob > 0.0 and self._fall_pool is None:
            self.build_fall_pool(cfg.fall_pool_size or min(1024, 4 * self.num_worlds), seed=self._fall_pool_seed)
        self.config = cfg

    def build_fall_pool(self, size: int, seed: int = 0, hold_steps: int = 150) -> torch.Tensor:
        """Fallen poses made in the simulator (as the public PHC code makes them): a random root
        orientation 1 m up, zero joint angles, a random action in [-0.5, 0.5] held for
        ``hold_steps`` physics steps; velocities are zeroed. Returns the (size, nq) pool."""
        import warp_sim

        sim = warp_sim.Simulator(self.model, size, device=str(self.wp_device), dt=self.config.physics_dt,
                                 substeps=self.config.substeps, self_collision=self.config.self_collision,
                                 **self._sim_options)
        g = torch.Generator(device=self.device)
        g.manual_seed(seed)
        q = sim.qpos.clone()
        quat = torch.randn(size, 4, device=self.device, generator=g)
        q[:, 3:7] = quat / quat.norm(dim=1, keepdim=True)
        q[:, 2] = 1.0
        q[:, 7:] = 0.0
        sim.qpos.copy_(q)
        sim.qvel.zero_()
        scale = wp.to_torch(self._action_scale)
        sim.ctrl.copy_((torch.rand(size, self.act_dim, device=self.device, generator=g) - 0.5) * scale)
        sim.kinematics()
        for _ in range(max(1, round(hold_steps / self.config.substeps))):
            sim.step()
        ok = ~sim.diverged.bool() & torch.isfinite(sim.qpos).all(dim=1)
        pool = sim.qpos[ok].clone()
        if pool.shape[0] == 0:
            raise RuntimeError("build_fall_pool: every fallen pose diverged")
        self._fall_pool = pool
        return pool

    def _start_fallen(self) -> torch.Tensor:
        """Some new episodes start from a pooled fallen pose under the reference's root; returns
        which (W,) bool."""
        t, W, cfg = self._t, self.num_worlds, self.config
        u = torch.rand(W, device=self.device, generator=self._gen)
        pick = torch.randint(0, self._fall_pool.shape[0], (W,), device=self.device, generator=self._gen)
        fallen = t["reset"] & (u < cfg.fall_init_prob)
        q = self._fall_pool[pick]
        ref_root = wp.to_torch(self._ref_start.pos)[:, 0]
        q[:, 0:2] = q[:, 0:2] + ref_root[:, 0:2]
        sim = self.sim
        sim.qpos.copy_(torch.where(fallen[:, None], q, sim.qpos))
        sim.qvel.masked_fill_(fallen[:, None], 0.0)
        sim.qacc.masked_fill_(fallen[:, None], 0.0)  # as a reset: no warm start from the old episode
        t["recovery_left"].masked_fill_(fallen, cfg.recovery_steps)
        t["hold_ref"].masked_fill_(fallen, True)
        sim.kinematics()
        return fallen

    def _start_far(self, fallen: torch.Tensor | None = None) -> None:
        """Some new episodes start with the humanoid moved horizontally away from its reference
        (uniform over the annulus between far_init_min_distance and far_init_max_distance). Only
        episodes with a reference-state start (not ``fallen`` ones): the public code moves the
        reference of its reference-state resets, and a fallen start is not one of them
        (humanoid_im_getup.py ``_reset_actors``)."""
        t, W, cfg = self._t, self.num_worlds, self.config
        u = torch.rand(W, device=self.device, generator=self._gen)
        u_radius = torch.rand(W, device=self.device, generator=self._gen)
        angle = torch.rand(W, device=self.device, generator=self._gen) * (2.0 * math.pi)
        far = t["reset"] & (u < cfg.far_init_prob)
        if fallen is not None:
            far = far & ~fallen
        lo, hi = cfg.far_init_min_distance, cfg.far_init_max_distance
        radius = torch.sqrt(lo * lo + u_radius * (hi * hi - lo * lo))  # uniform over the annulus area
        offset = radius[:, None] * torch.stack([torch.cos(angle), torch.sin(angle)], dim=1)
        sim = self.sim
        q = sim.qpos.clone()
        q[:, 0:2] += offset
        sim.qpos.copy_(torch.where(far[:, None], q, sim.qpos))
        t["recovery_left"].masked_fill_(far, cfg.recovery_steps)
        if cfg.far_init_hold_reference:
            t["hold_ref"].masked_fill_(far, True)
        sim.kinematics()

    def _launch_begin(self, random_start: int) -> None:
        wp.launch(begin_episodes_kernel, dim=self.num_worlds,
                  inputs=[self._reset_mask, self._new_clip, self._u_time, self._new_turn, self._clip_duration,
                          float(self.config.start_time_quantum), int(random_start)],
                  outputs=[self._clip_id, self._start_time, self._progress, self._turn_angle],
                  device=self.wp_device)

    def _reset_state(self) -> None:
        self._last_ref = self._ref_start
        self._query(self._ref_start, 0)
        c = self._ref_start.clip
        wp.launch(reset_to_reference_kernel, dim=self.num_worlds,
                  inputs=[self.sim._m, self._reset_mask, c["root_pos"], c["root_quat"], c["root_lin_vel"],
                          c["root_ang_vel"], c["dof_pos"], c["dof_vel"], self._turn_angle],
                  outputs=[self._ref_turn, self._ref_shift, self.sim._s], device=self.wp_device)
        # the start reference placed with the new turns (evaluation reads it at frame 0)
        wp.launch(place_reference_kernel, dim=(self.num_worlds, self.num_bodies),
                  inputs=[c["body_pos"], c["body_quat"], c["body_lin_vel"], c["body_ang_vel"], self._ref_turn,
                          self._ref_shift],
                  outputs=[self._ref_start.pos, self._ref_start.quat, self._ref_start.lin_vel,
                           self._ref_start.ang_vel], device=self.wp_device)

    def step_observations(self) -> None:
        """Observations of the current state against the reference of the next step."""
        self._observe()

    def _observe(self) -> None:
        s, W, dev = self.sim._s, self.num_worlds, self.wp_device
        self._query(self._ref_next, 1)
        rn = self._ref_next
        cfg = self.config
        wp.launch(self_obs_kernel, dim=(W, self.num_bodies),
                  inputs=[s.body_pos, s.body_quat, s.body_lin_vel, s.body_ang_vel], outputs=[self._obs], device=dev)
        wp.launch(goal_obs_kernel, dim=(W, len(self.tracked_bodies)),
                  inputs=[s.body_pos, s.body_quat, s.body_lin_vel, s.body_ang_vel, rn.pos, rn.quat, rn.lin_vel,
                          rn.ang_vel, self._tracked, GOAL_FULL if cfg.goal_form == "full" else GOAL_KEYPOINTS,
                          self.self_obs_dim, int(cfg.zero_out_far), float(cfg.close_distance),
                          float(cfg.far_distance)],
                  outputs=[self._obs, self._goal_distance], device=dev)

    # --- checkpointing -----------------------------------------------------------------------
    _STATE_KEYS = ("clip_id", "start_time", "progress", "turn_angle", "ref_turn", "ref_shift", "recovery_left",
                   "goal_distance", "hold_ref", "episode_steps")
    # absent from older checkpoints: derived in load_state_dict
    _STATE_KEYS_SINCE = ("goal_distance", "hold_ref", "episode_steps")

    def state_dict(self) -> dict:
        """Every per-world state a resumed run needs to continue to the same numbers."""
        d = {k: self._t[k].clone() for k in self._STATE_KEYS}
        sim = self.sim
        # qacc too: the step warm-starts its friction from the previous step's qacc
        d.update(qpos=sim.qpos.clone(), qvel=sim.qvel.clone(), qacc=sim.qacc.clone(), ctrl=sim.ctrl.clone(),
                 diverged=sim.diverged.clone(), obs=self.obs.clone(), generator=self._gen.get_state(),
                 clip_weights=self.motions.weights.clone(), started=self._started)
        if self.config.compute_amp_obs:
            d.update(amp_ring=wp.to_torch(self._amp_ring).clone(), amp_ref_ring=wp.to_torch(self._amp_ref_ring).clone(),
                     amp_head=self._amp_head.clone(), demo_generator=self._demo_gen.get_state())
        return d

    def load_state_dict(self, d: dict) -> None:
        for k in self._STATE_KEYS:
            if k not in d and k in self._STATE_KEYS_SINCE:
                continue
            if tuple(d[k].shape) != tuple(self._t[k].shape):
                raise ValueError(f"env state {k!r}: shape {tuple(d[k].shape)} != {tuple(self._t[k].shape)} "
                                 "(a different num_worlds?)")
            self._t[k].copy_(d[k])
        sim = self.sim
        sim.qpos.copy_(d["qpos"])
        sim.qvel.copy_(d["qvel"])
        if "qacc" in d:
            sim.qacc.copy_(d["qacc"])
        else:  # a checkpoint from before qacc was saved: start from rest accelerations
            sim.qacc.zero_()
        sim.ctrl.copy_(d["ctrl"])
        sim.diverged.copy_(d["diverged"])
        sim.kinematics()
        self.obs.copy_(d["obs"])
        self._gen.set_state(d["generator"].cpu() if hasattr(d["generator"], "cpu") else d["generator"])
        self.motions.weights.copy_(d["clip_weights"])
        self._started = bool(d["started"])
        if self.config.compute_amp_obs and "amp_ring" in d:
            wp.to_torch(self._amp_ring).copy_(d["amp_ring"])
            wp.to_torch(self._amp_ref_ring).copy_(d["amp_ref_ring"])
            self._amp_head.fill_(int(d["amp_head"]))  # an int in checkpoints before the device head
            if "demo_generator" in d:  # absent before sample_amp_demo: the stream starts from its seed
                self._demo_gen.set_state(d["demo_generator"].cpu())
        # the references derived from the restored clocks: the next step's is the residual action
        # mode's PD base (a resume would act on the discarded reset's episodes otherwise), the
        # current one what current_ref_body_pos reads (after a step: the reference at the clocks
        # after its resets, which is what a query at the restored clocks gives)
        self._query(self._ref_now, 0)
        self._query(self._ref_next, 1)
        self._last_ref = self._ref_now  # the reference at the restored clocks, as a step leaves it
        if "goal_distance" not in d:  # the distance the restored observation shows, as _observe leaves it
            ref_root = wp.to_torch(self._ref_next.pos)[:, 0]
            self._t["goal_distance"].copy_((ref_root - sim.body_pos[:, 0]).norm(dim=1))
        if "hold_ref" not in d:  # before far starts moved their reference on, every grace held it
            torch.gt(self._t["recovery_left"], 0, out=self._t["hold_ref"])
        if "episode_steps" not in d:  # counted as these checkpoints' episode lengths were: the clock's steps
            self._t["episode_steps"].copy_(self._t["progress"])
