"""Typed configuration of a training run. Defaults follow the public PHC+ code
(ZhengyiLuo/PHC phc/data/cfg/learning/im_big.yaml and phc/learning/common_agent.py) except where a field's comment says otherwise."""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Literal, get_args

from train.amp import AMPConfig

# the simulator's step layouts (warp_sim.simulator.STEP_LAYOUTS, which a test keeps equal to this),
# named here so that a bad --step-layout fails before anything loads, without importing warp
StepLayout = Literal["fused", "staged", "compact", "pairs", "tiled"]

if TYPE_CHECKING:  # imported lazily: PPO, the runner and the benches must not need warp_sim (nor warp)
    from warp_sim.envs.config import ImitationConfig


def _default_env_config() -> "ImitationConfig":
    from warp_sim.envs.config import ImitationConfig

    return ImitationConfig()


@dataclasses.dataclass
class PPOConfig:
    gamma: float = 0.99
    lam: float = 0.95  # GAE lambda ("tau" in rl_games)
    clip_ratio: float = 0.2
    # Clipped value loss: off, as in the PHC code (facts.md: "no value clipping"). With the running
    # value normaliser on, the stored values are re-normalised with the statistics updated after
    # the rollout while the critic still outputs in the old units, so the clip window starts off
    # centre and the clipped branch (no gradient) wins for most samples of the first updates.
    clip_value: bool = False
    value_clip: float = 0.2  # max change of the (normalized) value prediction per update
    horizon: int = 32  # control steps per world per iteration
    minibatch_size: int = 16384  # samples per gradient step
    mini_epochs: int = 6
    action_log_std: float = -2.9  # fixed, not learned (sigma ~ 0.055)
    critic_coef: float = 5.0
    bounds_loss_coef: float = 10.0
    bounds_soft_limit: float = 1.0  # penalty on |mu| beyond this
    entropy_coef: float = 0.0  # the std is fixed, so the entropy term has no gradient
    max_grad_norm: float = 50.0
    # 2e-5 as in the PHC code: the start of the adaptive schedule, or the rate of "constant".
    learning_rate: float = 2e-5
    # "adaptive" (rsl_rl's rule, not the PHC code's constant rate): after every minibatch the rate
    # shrinks by lr_factor when the policy's approximate KL exceeds 2 * desired_kl and grows by it
    # below desired_kl / 2, within [lr_min, lr_max]. With the fixed sigma of 0.055 a step of the mean
    # moves the log-ratio a lot: at 1e-4 a CPU run (64 worlds, 512-sample minibatches) measured
    # KL 0.07-0.2 and clip fractions over 0.5, at 3e-4 KL > 1 and the policy collapsed.
    lr_schedule: str = "adaptive"  # "adaptive" | "constant"
    desired_kl: float = 0.01
    lr_factor: float = 1.5
    lr_min: float = 1e-6
    lr_max: float = 1e-2
    adam_eps: float = 1e-8
    normalize_obs: bool = True
    normalize_value: bool = True
    normalize_advantage: bool = True  # per batch (mean/std over the whole rollout)

    def __post_init__(self):
        if self.horizon < 1 or self.minibatch_size < 1 or self.mini_epochs < 1:
            raise ValueError("PPOConfig: horizon, minibatch_size and mini_epochs must be >= 1")
        if not 0.0 < self.gamma <= 1.0 or not 0.0 <= self.lam <= 1.0:
            raise ValueError(f"PPOConfig: gamma must be in (0, 1] and lam in [0, 1], got {self.gamma}, {self.lam}")
        if self.lr_schedule not in ("adaptive", "constant"):
            raise ValueError(f"PPOConfig.lr_schedule must be 'adaptive' or 'constant', got {self.lr_schedule!r}")
        if self.learning_rate <= 0.0:
            raise ValueError(f"PPOConfig.learning_rate must be > 0, got {self.learning_rate}")
        if self.lr_schedule == "adaptive" and not 0.0 < self.lr_min <= self.learning_rate <= self.lr_max:
            raise ValueError(f"PPOConfig: need 0 < lr_min <= learning_rate <= lr_max, got {self.lr_min}, "
                             f"{self.learning_rate}, {self.lr_max}")
        if self.desired_kl <= 0.0 or self.lr_factor <= 1.0:
            raise ValueError(f"PPOConfig: desired_kl must be > 0 and lr_factor > 1, got {self.desired_kl}, {self.lr_factor}")


@dataclasses.dataclass
class NetworkConfig:
    actor_hidden: tuple[int, ...] = (2048, 1536, 1024, 1024, 512, 512)
    critic_hidden: tuple[int, ...] = (2048, 1536, 1024, 1024, 512, 512)
    activation: str = "silu"  # "silu" | "relu"

    def __post_init__(self):
        if self.activation not in ("silu", "relu"):
            raise ValueError(f"NetworkConfig.activation must be 'silu' or 'relu', got {self.activation!r}")
        self.actor_hidden = tuple(int(h) for h in self.actor_hidden)
        self.critic_hidden = tuple(int(h) for h in self.critic_hidden)


@dataclasses.dataclass
class RunConfig:
    num_worlds: int = 3072  # PHC+ (facts.md 5): 98,304 samples an iteration at horizon 32; per rank under torchrun
    device: str = "cuda:0"
    seed: int = 0
    max_iterations: int = 0  # 0: no limit
    max_samples: int = 0  # 0: no limit
    time_limit: float = 0.0  # seconds of wall clock for this process; 0: no limit
    checkpoint_every: int = 100  # iterations
    eval_every: int = 0  # iterations between evaluations over every clip (0: none)
    log_every: int = 1  # iterations
    out: str = "runs/imitate"
    resume: bool = False
    # a new run (not --resume) starts from the networks and normalisers of this warm-start file
    # (train/warm_start.py), continuing its iteration and sample counts with fresh Adam moments
    init_from: str = ""
    # after --init-from an act-only policy file (no critic): iterations in which only the fresh
    # critic learns, the actor frozen
    critic_warmup: int = 10
    precision: str = "bf16"  # "bf16" (autocast + TF32) | "tf32" | "fp32"
    # > 0: profile this iteration (of this process; rollout and update) with torch.profiler and
    # write the operator table, by device time, to <out>/profile.txt
    profile_iteration: int = 0
    compile: bool = False  # torch.compile of the networks (off: not needed for MLPs this size)
    # how the simulator's physics step is launched (Simulator(step_layout=...)): speed, not what is
    # computed (the CPU states agree bitwise; on a GPU the fused kernel may round differently)
    step_layout: StepLayout = "fused"
    # the layout of the periodic clip evaluation's env ("" = step_layout): one world per clip, a
    # small batch, where a layout with several threads per world ("tiled") shortens each step
    eval_step_layout: str = ""

    def __post_init__(self):
        if self.precision not in ("bf16", "fp32", "tf32"):
            raise ValueError(f"RunConfig.precision must be 'bf16', 'fp32' or 'tf32', got {self.precision!r}")
        if self.num_worlds < 1:
            raise ValueError("RunConfig.num_worlds must be >= 1")
        if self.critic_warmup < 0:
            raise ValueError(f"RunConfig.critic_warmup must be >= 0, got {self.critic_warmup}")
        if self.checkpoint_every < 0 or self.log_every < 1:
            raise ValueError("RunConfig: checkpoint_every must be >= 0 and log_every >= 1")
        for name in ("max_iterations", "max_samples", "time_limit"):  # -5 trained nothing and exited 0
            if not getattr(self, name) >= 0:
                raise ValueError(f"RunConfig.{name} must be >= 0 (0: no limit), got {getattr(self, name)}")
        if self.step_layout not in get_args(StepLayout):
            raise ValueError(f"RunConfig.step_layout must be one of {get_args(StepLayout)}, got {self.step_layout!r}")
        if self.eval_step_layout and self.eval_step_layout not in get_args(StepLayout):
            raise ValueError(f"RunConfig.eval_step_layout must be '' (the step_layout) or one of "
                             f"{get_args(StepLayout)}, got {self.eval_step_layout!r}")

    @property
    def evaluation_step_layout(self) -> str:
        """The step layout of the clip evaluation's env."""
        return self.eval_step_layout or self.step_layout


@dataclasses.dataclass
class MiningConfig:
    """Progressive hard-negative mining (train/hard_negatives.py): each clip evaluation of the
    runner (RunConfig.eval_every) updates the clip sampling weights."""
    enabled: bool = False
    mode: str = "soft"  # "soft": weights ~ cumulative failures (auto_pmcp_soft); "hard": latest failures
    # the fraction of the sampling mass kept uniform over the clips while mined weights are in use
    # (0: the released code, every sample on the hard clips)
    uniform_mix: float = 0.0

    def __post_init__(self):
        if self.mode not in ("soft", "hard"):
            raise ValueError(f"MiningConfig.mode must be 'soft' or 'hard', got {self.mode!r}")
        if not 0.0 <= self.uniform_mix <= 1.0:
            raise ValueError(f"MiningConfig.uniform_mix must be in [0, 1], got {self.uniform_mix}")


@dataclasses.dataclass
class ImitateConfig:
    motions: str = ""  # a motion-cache .npz path
    # the clips trained on (and evaluated during training): "train", the cache's training split
    # (its test clips stay unseen), or "all"
    split: str = "train"
    ppo: PPOConfig = dataclasses.field(default_factory=PPOConfig)
    network: NetworkConfig = dataclasses.field(default_factory=NetworkConfig)
    run: RunConfig = dataclasses.field(default_factory=RunConfig)
    env: ImitationConfig = dataclasses.field(default_factory=_default_env_config)
    amp: AMPConfig = dataclasses.field(default_factory=AMPConfig)
    mining: MiningConfig = dataclasses.field(default_factory=MiningConfig)

    def __post_init__(self):
        if self.split not in ("train", "all"):
            raise ValueError(f"ImitateConfig.split must be 'train' or 'all', got {self.split!r}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ImitateConfig":
        from warp_sim.envs.config import ImitationConfig

        def build(kind, values, where):
            names = {f.name for f in dataclasses.fields(kind)}
            unknown = sorted(set(values) - names)
            if unknown:
                raise ValueError(f"{where}: unknown fields {unknown}")
            return kind(**values)

        d = dict(d)
        unknown = sorted(set(d) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise ValueError(f"ImitateConfig: unknown fields {unknown}")
        return cls(
            motions=d.get("motions", ""),
            split=d.get("split", "train"),
            ppo=build(PPOConfig, d.get("ppo", {}), "ImitateConfig.ppo"),
            network=build(NetworkConfig, d.get("network", {}), "ImitateConfig.network"),
            run=build(RunConfig, d.get("run", {}), "ImitateConfig.run"),
            env=ImitationConfig.from_dict(d.get("env", {})),
            # configs written before AMP and mining existed have neither: both stay off
            amp=build(AMPConfig, d.get("amp", {}), "ImitateConfig.amp"),
            mining=build(MiningConfig, d.get("mining", {}), "ImitateConfig.mining"),
        )
