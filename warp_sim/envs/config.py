"""Configuration of the imitation environment. Defaults follow the public PHC+ code (the
paper's alternatives are options); see README "Choices where the paper and the public code
differ"."""

from __future__ import annotations

import dataclasses

# Bodies (simulation order) whose distance to the reference ends a training episode:
# all but the ankles and toes ("relaxed early termination": feet may deviate).
TERMINATION_EXCLUDE = ("L_Ankle", "L_Toe", "R_Ankle", "R_Toe")
# Bodies whose mean distance decides evaluation success (the 0.5 m rule): all but toes and hands.
EVAL_EXCLUDE = ("L_Toe", "R_Toe", "L_Hand", "R_Hand")


# the fields that say how an action becomes a PD target (a policy's actions mean something only
# under its own): train.policy's teacher contract, ImitationEnv.relabel_actions
ACTION_MAPPING_FIELDS = ("action_mode", "clip_actions", "residual_clamp")


@dataclasses.dataclass
class ImitationConfig:
    # timing: physics at 120 Hz, the policy at 30 Hz
    physics_dt: float = 1.0 / 120.0
    substeps: int = 4

    # actions -> PD targets. "phc": q* = pi * a (knee flexion 5 * a), a clipped to [-1, 1];
    # "direct": q* = a (the paper's writing); "residual": q* = q_ref(next step) + pi * a, clamped
    # below (the public code's res_action option: the policy starts out replaying the reference).
    action_mode: str = "phc"
    clip_actions: bool = True
    # "residual" only: the target is clamped to the current joint angle +- this (rad), as the
    # public code's res_action (pi / 2); 0 = no clamp. A config written before this field (the
    # shipped policy's) reads as 0, the behaviour it was trained with.
    residual_clamp: float = 1.5707963267948966
    self_collision: bool = True

    # goal observation: tracked bodies (None = all 24; e.g. ("Head", "L_Hand", "R_Hand") for
    # VR tracking) and the form: "full" (obs v6, 24 per body) or "keypoints" (obs v7, 9 per body)
    tracked_bodies: tuple[str, ...] | None = None
    goal_form: str = "full"

    # imitation reward r = sum_i w_i exp(-k_i * e_i). "mse": e = mean over bodies of the mean
    # squared component error (public code); "norm": e = mean over bodies of the error norm (paper).
    reward_form: str = "mse"
    w_pos: float = 0.5
    w_rot: float = 0.3
    w_vel: float = 0.1
    w_ang_vel: float = 0.1
    k_pos: float = 100.0
    k_rot: float = 10.0
    k_vel: float = 0.1
    k_ang_vel: float = 0.1
    # energy penalty: "abs_power" = -c * sum |tau * qdot| (code), "squared" = -c * sum (tau * qdot)^2 (paper)
    energy_form: str = "abs_power"
    energy_coef: float = 5.0e-4
    energy_skip_steps: int = 3  # no penalty in the first steps of an episode
    task_reward_weight: float = 1.0  # 0.5 when mixed with an AMP reward (PHC+ issue)

    # starts and ends
    random_heading: bool = True  # training clips turned about z at each reset
    termination_distance: float = 0.25  # m, any termination body farther ends the episode
    eval_distance: float = 0.5  # m, mean over the eval bodies (evaluation rule)
    use_eval_rule: bool = False  # terminate with the 0.5 m mean rule instead (evaluation)
    # 0: episodes end at the clip's end; >0: also truncate after this many steps (the public
    # code's max_episode_length L ends them at progress >= L - 1: pass L - 1 to match it)
    max_episode_steps: int = 0
    start_time_quantum: float = 1.0 / 30.0  # s, reference-init start times are floored to this

    # AMP observation history (discriminator issue trains on it)
    amp_steps: int = 10
    compute_amp_obs: bool = False

    # fail-state starts (PHC+ issue switches them on)
    recovery_episode_prob: float = 0.0
    fall_init_prob: float = 0.0
    recovery_steps: int = 90
    fall_pool_size: int = 0
    # far starts: a new episode starts (with prob far_init_prob) with the humanoid moved away from
    # its reference by a random horizontal offset, uniform over the annulus between the two
    # distances (0 to 5 m is the public code's zero_out_far_train, sqrt(U) * 5 m), with the
    # recovery grace of recovery_steps (termination off; unlike a fallen start's or a recovery
    # episode's, the reference moves on, as the public code's _cycle_counter)
    far_init_prob: float = 0.0
    far_init_min_distance: float = 0.0
    far_init_max_distance: float = 5.0
    far_init_hold_reference: bool = False  # True: far starts hold their reference too (eval.recovery's fixed target)
    # far reference (public code's zero_out_far): beyond close_distance of the root from the
    # reference root the goal keeps only the root target (clipped at far_distance) and the task
    # reward is the point-goal reward point_goal_scale * min(d_prev - d, point_goal_cap) for
    # closing that distance; within it, point-goal + near_imitation_weight * r_im
    zero_out_far: bool = False
    close_distance: float = 0.25
    far_distance: float = 3.0
    point_goal_scale: float = 9.0
    point_goal_cap: float = 1.0 / 3.0
    near_imitation_weight: float = 0.5

    def __post_init__(self):
        if not self.residual_clamp >= 0.0:
            raise ValueError(f"ImitationConfig.residual_clamp must be >= 0 (0: off), got {self.residual_clamp}")
        if self.action_mode not in ("phc", "direct", "residual"):
            raise ValueError("ImitationConfig.action_mode must be 'phc', 'direct' or 'residual', "
                             f"got {self.action_mode!r}")
        if self.goal_form not in ("full", "keypoints"):
            raise ValueError(f"ImitationConfig.goal_form must be 'full' or 'keypoints', got {self.goal_form!r}")
        if self.reward_form not in ("mse", "norm"):
            raise ValueError(f"ImitationConfig.reward_form must be 'mse' or 'norm', got {self.reward_form!r}")
        if self.energy_form not in ("abs_power", "squared"):
            raise ValueError(f"ImitationConfig.energy_form must be 'abs_power' or 'squared', got {self.energy_form!r}")
        if self.substeps < 1 or not self.physics_dt > 0:
            raise ValueError("ImitationConfig: physics_dt must be > 0 and substeps >= 1")
        for name in ("recovery_episode_prob", "fall_init_prob", "far_init_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"ImitationConfig.{name} must be in [0, 1], got {getattr(self, name)}")
        if not 0.0 <= self.far_init_min_distance <= self.far_init_max_distance:
            raise ValueError("ImitationConfig: far_init_min_distance must be in [0, far_init_max_distance], got "
                             f"{self.far_init_min_distance} and {self.far_init_max_distance}")

    @property
    def control_dt(self) -> float:
        return self.physics_dt * self.substeps

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ImitationConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"ImitationConfig: unknown fields {unknown}")
        d = {**RECORDED_BEFORE_FIELD_EXISTED, **d}
        # a recorded value of another type (a hand-edited file) would fail deep in a kernel launch
        defaults = {f.name: f.default for f in dataclasses.fields(cls)}
        for name, value in d.items():
            default = defaults[name]
            if isinstance(default, bool):
                ok = isinstance(value, bool)
            elif isinstance(default, (int, float)):
                ok = isinstance(value, (int, float)) and not isinstance(value, bool) \
                    and (isinstance(default, float) or float(value).is_integer())
            elif isinstance(default, str):
                ok = isinstance(value, str)
            else:
                ok = True  # None or a tuple: the constructor checks them
            if not ok:
                raise ValueError(f"ImitationConfig: field {name!r} is {value!r} ({type(value).__name__}), "
                                 f"expected a {type(default).__name__} like its default {default!r}")
            if type(default) is int:
                d[name] = int(value)  # 4.0 from a JSON writer that prints floats
        if d.get("tracked_bodies") is not None:
            d["tracked_bodies"] = tuple(d["tracked_bodies"])
        return cls(**d)


# How a recorded env config (a checkpoint's or a policy file's) reads a field it predates: the
# value the run was trained with, not today's default (before the clamp: none).
RECORDED_BEFORE_FIELD_EXISTED = {"residual_clamp": 0.0}


def eval_config(base: ImitationConfig | None = None) -> ImitationConfig:
    """The evaluation protocol: no heading randomisation, the 0.5 m mean rule, no fail-state starts."""
    base = base or ImitationConfig()
    return dataclasses.replace(base, random_heading=False, use_eval_rule=True, recovery_episode_prob=0.0,
                               fall_init_prob=0.0, far_init_prob=0.0, zero_out_far=False,
                               max_episode_steps=0)
