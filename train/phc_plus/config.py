"""Configuration of the staged PHC+ training (train/phc_plus/__main__.py).

One file (TOML, YAML or JSON; tables / keys named as the fields below) or tyro flags, or a file
then flags that override it. Stage budgets are per stage; the PPO, network, run, env, AMP and
mining sections apply to every stage (each stage's own env changes are in `recovery_env` and
`composer_env`)."""

from __future__ import annotations

import dataclasses
import json
import pathlib

from train.amp import AMPConfig
from train.config import MiningConfig, NetworkConfig, PPOConfig, RunConfig
from warp_sim.envs.config import ImitationConfig


@dataclasses.dataclass
class StageBudget:
    """When a stage is done: the first limit reached (0 = that limit is off; at least one must be set)."""
    max_iterations: int = 0
    max_samples: int = 0
    # seconds of training of this stage, summed over the runs of the command that trained it
    # (a run killed from outside loses the seconds since its last clean stop)
    time_limit: float = 0.0
    # iterations between whole-training-set evaluations (and mining rounds) in this stage; 0: the
    # run's eval_every
    eval_every: int = 0
    # the stage's first samples in the get-up phase (AMPConfig.getup_samples: every new episode
    # starts fallen, the reward the style reward and amp.getup_task_reward_w times the task's); 0: none
    getup_samples: int = 0

    def check(self, where: str) -> None:
        for name in ("eval_every", "getup_samples"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{where}.{name} must be an integer >= 0, got {value!r}")
        for name in ("max_iterations", "max_samples", "time_limit"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or value < 0:
                raise ValueError(f"{where}.{name} must be a number >= 0, got {value!r}")
        if not (self.max_iterations or self.max_samples or self.time_limit):
            raise ValueError(f"{where}: set max_iterations, max_samples or time_limit (every stage needs a budget)")


@dataclasses.dataclass
class FailStateConfig:
    """Fail-state starts of a stage: the ImitationConfig fields of the same names."""
    recovery_episode_prob: float = 0.5
    fall_init_prob: float = 0.3
    far_init_prob: float = 0.0
    recovery_steps: int = 90
    zero_out_far: bool = True
    energy_coef: float = 5.0e-4

    def apply(self, env: ImitationConfig) -> ImitationConfig:
        return dataclasses.replace(env, **dataclasses.asdict(self))


def _recovery_env() -> FailStateConfig:
    # the fail-state primitive: fallen and far starts (our split of the public code's getup and
    # zero_out_far_train runs), recovery episodes after failures, far goals masked
    return FailStateConfig(recovery_episode_prob=0.5, fall_init_prob=0.5, far_init_prob=0.5)


def _composer_env() -> FailStateConfig:
    # the public code's composer env (env_im_getup_mcp): 0.5 / 0.3, zero_out_far, energy 5e-5
    return FailStateConfig(recovery_episode_prob=0.5, fall_init_prob=0.3, far_init_prob=0.0, energy_coef=5.0e-5)


def _run() -> RunConfig:
    return RunConfig(eval_every=1500)  # whole-training-set evaluation every 1500 iterations (im_pnn_big)


@dataclasses.dataclass
class PHCPlusConfig:
    motions: str = ""  # motion-cache .npz
    out: str = "runs/phc_plus"  # the run folder: one subfolder per stage, stages.json, the export
    split: str = "train"  # clips used: "train" (the cache's training split) or "all"
    num_primitives: int = 3  # K: K - 1 imitation primitives, then the fail-state primitive
    hard_set_rounds: int = 5  # the next primitive's clips: failures of the last rounds (+ the final evaluation)
    recovery_clips: tuple[str, ...] = ()  # name substrings of the recovery primitive's clips (empty: all)
    export_dtype: str = "bf16"  # weights of the exported composed policy: "bf16" | "fp32"
    time_limit: float = 0.0  # seconds for this run of the command (all stages); 0 = none
    stop_after: str = ""  # stop after this stage (e.g. "primitive_0"); "" = go on to the end
    primitive: StageBudget = dataclasses.field(default_factory=lambda: StageBudget(max_samples=3_000_000_000))
    # the fail-state primitive starts with the public code's getup_schedule: its 1000 epochs of
    # 1024 envs x 32 steps (env_im_getup_mcp), 32,768,000 samples
    recovery: StageBudget = dataclasses.field(default_factory=lambda: StageBudget(max_samples=1_000_000_000,
                                                                                  getup_samples=32_768_000))
    # the composer evaluates every 500 iterations (im_mcp_big's save_frequency)
    composer: StageBudget = dataclasses.field(default_factory=lambda: StageBudget(max_samples=1_000_000_000,
                                                                                  eval_every=500))
    recovery_env: FailStateConfig = dataclasses.field(default_factory=_recovery_env)
    composer_env: FailStateConfig = dataclasses.field(default_factory=_composer_env)
    ppo: PPOConfig = dataclasses.field(default_factory=PPOConfig)
    network: NetworkConfig = dataclasses.field(default_factory=NetworkConfig)
    run: RunConfig = dataclasses.field(default_factory=_run)
    env: ImitationConfig = dataclasses.field(default_factory=ImitationConfig)
    amp: AMPConfig = dataclasses.field(default_factory=lambda: AMPConfig(enabled=True))  # seed Eq. 1
    mining: MiningConfig = dataclasses.field(default_factory=lambda: MiningConfig(enabled=True))

    def __post_init__(self):
        if isinstance(self.recovery_clips, str):  # tuple("walk") would be its letters
            raise ValueError(f"PHCPlusConfig.recovery_clips must be a list of clip-name parts, got the string "
                             f"{self.recovery_clips!r} (write [{self.recovery_clips!r}])")
        self.recovery_clips = tuple(str(c) for c in self.recovery_clips)

    def check(self) -> None:
        """Every problem a ValueError naming the field (run before any training)."""
        if not self.motions:
            raise ValueError("PHCPlusConfig.motions: a motion-cache .npz path is required")
        if not isinstance(self.num_primitives, int) or self.num_primitives < 2:
            raise ValueError(f"PHCPlusConfig.num_primitives must be an integer >= 2 (imitation primitives, then the "
                             f"fail-state one), got {self.num_primitives!r}")
        if self.hard_set_rounds < 1:
            raise ValueError(f"PHCPlusConfig.hard_set_rounds must be >= 1, got {self.hard_set_rounds}")
        if self.split not in ("train", "all"):
            raise ValueError(f"PHCPlusConfig.split must be 'train' or 'all', got {self.split!r}")
        if self.export_dtype not in ("bf16", "fp32"):
            raise ValueError(f"PHCPlusConfig.export_dtype must be 'bf16' or 'fp32', got {self.export_dtype!r}")
        if self.time_limit < 0:
            raise ValueError(f"PHCPlusConfig.time_limit must be >= 0, got {self.time_limit}")
        if self.stop_after and self.stop_after not in stage_names(self.num_primitives):
            raise ValueError(f"PHCPlusConfig.stop_after is {self.stop_after!r}; the stages are "
                             f"{stage_names(self.num_primitives)}")
        if self.amp.getup_samples:
            raise ValueError(f"PHCPlusConfig.amp.getup_samples is {self.amp.getup_samples}: the get-up phase is set per "
                             "stage (PHCPlusConfig.primitive / recovery / composer .getup_samples, e.g. "
                             "--recovery.getup-samples N); leave amp.getup_samples at 0")
        names = stage_names(self.num_primitives)
        runs = names[:names.index(self.stop_after) + 1] if self.stop_after else names
        budget_of = {n: ("composer" if n == "composer" else "recovery" if n == names[-2] else "primitive")
                     for n in runs}  # the budgets of the stages this run reaches
        for name in ("primitive", "recovery", "composer"):
            getattr(self, name).check(f"PHCPlusConfig.{name}")
            if getattr(self, name).getup_samples and not self.amp.enabled and name in budget_of.values():
                raise ValueError(f"PHCPlusConfig.{name}.getup_samples is {getattr(self, name).getup_samples}, and the "
                                 "get-up phase's reward is the style reward: it needs PHCPlusConfig.amp.enabled "
                                 f"(or --{name}.getup-samples 0)")
        run = self.run
        if run.max_iterations or run.max_samples or run.time_limit or run.resume:
            raise ValueError("PHCPlusConfig.run: max_iterations / max_samples / time_limit / resume are set per stage "
                             "(PHCPlusConfig.primitive / recovery / composer, time_limit) and by re-running; leave "
                             "them at their defaults")
        if self.mining.enabled and not run.eval_every:
            raise ValueError("PHCPlusConfig.mining.enabled needs PHCPlusConfig.run.eval_every > 0")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict, where: str = "PHCPlusConfig") -> "PHCPlusConfig":
        if not isinstance(d, dict):
            raise ValueError(f"{where}: expected a table of fields, got {type(d).__name__}")
        nested = {"primitive": StageBudget, "recovery": StageBudget, "composer": StageBudget,
                  "recovery_env": FailStateConfig, "composer_env": FailStateConfig, "ppo": PPOConfig,
                  "network": NetworkConfig, "run": RunConfig, "amp": AMPConfig, "mining": MiningConfig}
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"{where}: unknown fields {unknown}")
        defaults = cls()
        values = {}
        for key, value in d.items():
            if key == "env":
                # a table of overrides on PHC+'s env, field by field, as the other tables (not
                # ImitationConfig.from_dict, whose missing-field rules are those of recorded configs)
                table = _table(value, f"{where}.env")
                bad = sorted(set(table) - {f.name for f in dataclasses.fields(ImitationConfig)})
                if bad:
                    raise ValueError(f"{where}.env: unknown fields {bad}")
                base = defaults.env
                table = {k: _checked(f"{where}.env.{k}", v, getattr(base, k)) for k, v in table.items()}
                if table.get("tracked_bodies") is not None:
                    table["tracked_bodies"] = tuple(table["tracked_bodies"])
                values[key] = dataclasses.replace(base, **table)
            elif key in nested:
                kind = nested[key]
                table = _table(value, f"{where}.{key}")
                fields = {f.name for f in dataclasses.fields(kind)}
                bad = sorted(set(table) - fields)
                if bad:
                    raise ValueError(f"{where}.{key}: unknown fields {bad}")
                base = getattr(defaults, key)
                table = {k: _checked(f"{where}.{key}.{k}", v, getattr(base, k)) for k, v in table.items()}
                # a table overrides the defaults of PHC+ (e.g. AMP on), field by field
                values[key] = dataclasses.replace(base, **table)
            else:
                values[key] = _checked(f"{where}.{key}", value, getattr(defaults, key))
        return cls(**values)


def _checked(where: str, value, default):
    """``value`` of a config file for a field whose default is ``default``, of the default's type
    (an int field takes a whole float such as 3e9, a float field an int, a tuple field a list);
    a ValueError naming the field otherwise. A field whose default is None takes any value."""
    if default is None or value is None:
        return value
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif isinstance(default, str):
        ok = isinstance(value, str)
    elif isinstance(default, (tuple, list)):
        ok = isinstance(value, (tuple, list))
        value = type(default)(value) if ok else value
    else:
        return value
    if not ok:
        kind = {"bool": "true/false", "int": "an integer", "float": "a number", "str": "a string"}.get(
            type(default).__name__, "a list")
        raise ValueError(f"{where} is {value!r} ({type(value).__name__}); expected {kind} (the default is {default!r})")
    return value


def _table(value, where: str) -> dict:
    if not isinstance(value, dict):
        raise ValueError(f"{where}: expected a table of fields, got {type(value).__name__}")
    return value


def stage_names(num_primitives: int) -> list[str]:
    """primitive_0 .. primitive_{K-1} (the last is the fail-state primitive), then composer."""
    return [f"primitive_{k}" for k in range(num_primitives)] + ["composer"]


def load_config_file(path: str | pathlib.Path) -> PHCPlusConfig:
    """A PHCPlusConfig from a .toml, .yaml / .yml or .json file; errors name the file."""
    path = pathlib.Path(path)
    data = read_config_table(path)
    try:
        return PHCPlusConfig.from_dict(data)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: {e}") from e


def config_file_env_fields(path: str | pathlib.Path) -> set[str]:
    """The ImitationConfig fields that a config file's env table sets (values equal to the
    default included): settings given, as a command line's --env flags are."""
    table = read_config_table(pathlib.Path(path)).get("env") or {}
    return set(table) if isinstance(table, dict) else set()


def read_config_table(path: pathlib.Path) -> dict:
    """The parsed table of a .toml, .yaml / .yml or .json config file; errors name the file."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such config file")
    suffix = path.suffix.lower()
    if suffix not in (".toml", ".yaml", ".yml", ".json"):
        raise ValueError(f"{path}: unsupported config extension {suffix or '(none)'!r}; use .toml, .yaml or .json")
    if suffix in (".yaml", ".yml"):
        try:
            import yaml
        except ImportError as e:
            raise ValueError(f"{path}: YAML configs need PyYAML (not installed); use .toml or .json") from e
    try:
        text = path.read_text()
        if suffix == ".toml":
            import tomllib

            data = tomllib.loads(text)
        elif suffix == ".json":
            data = json.loads(text)
        else:
            data = yaml.safe_load(text) or {}
    except Exception as e:  # noqa: BLE001 - each parser raises its own error types
        raise ValueError(f"{path}: not a readable config ({type(e).__name__}: {e})") from e
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a table of fields, got {type(data).__name__}")
    return data
