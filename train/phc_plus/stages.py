"""What the PHC+ stages share: the stages.json record, the per-stage configs, envs and clip
evaluators, and training one stage to its budget (resuming inside it after an interruption).

stages.json (written atomically after every change):
    {"version": 1, "num_primitives": K, "stages": [names in order],
     "completed": [{"name", "kind", "dir", "iteration", "samples", "train_seconds", "eval": {...},
                    "hard_set": [clip names] (imitation primitives), ...}, ...],
     "in_progress": {"name", "train_seconds"} or null, "export": file name or null}
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import pathlib
import time

import torch

from train import distributed
from train.config import ImitateConfig, MiningConfig
from train.phc_plus.config import PHCPlusConfig, StageBudget, stage_names
from train.policy import read_checkpoint
from train.runner import Runner
from warp_sim.envs.config import ImitationConfig, eval_config
from warp_sim.io_atomic import atomic_write_text

STAGES_FILE = "stages.json"
STAGES_VERSION = 1


class StagesRecord:
    """The run folder's stages.json: which stages are complete, and the seconds spent in the current one."""

    def __init__(self, out_dir: pathlib.Path, num_primitives: int):
        self.path = pathlib.Path(out_dir) / STAGES_FILE
        if self.path.exists():
            try:
                self.data = json.loads(self.path.read_text())
            except json.JSONDecodeError as e:
                raise ValueError(f"{self.path}: not valid JSON ({e})") from e
            if self.data.get("version") != STAGES_VERSION:
                raise ValueError(f"{self.path}: field 'version' is {self.data.get('version')!r}, "
                                 f"expected {STAGES_VERSION}")
            if self.data.get("num_primitives") != num_primitives:
                raise ValueError(f"{self.path}: field 'num_primitives' is {self.data.get('num_primitives')}, the "
                                 f"config asks for {num_primitives}: use a new --out folder for another K")
        else:
            self.data = {"version": STAGES_VERSION, "num_primitives": num_primitives,
                         "stages": stage_names(num_primitives), "completed": [], "in_progress": None,
                         "export": None}

    def save(self) -> None:
        if not distributed.is_main():  # every rank keeps the same record; rank 0 writes it
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.path, json.dumps(self.data, indent=1) + "\n")

    def completed(self, name: str) -> dict | None:
        return next((s for s in self.data["completed"] if s["name"] == name), None)

    def train_seconds(self, name: str) -> float:
        cur = self.data["in_progress"]
        return float(cur["train_seconds"]) if cur and cur["name"] == name else 0.0

    def add_train_seconds(self, name: str, seconds: float) -> None:
        self.data["in_progress"] = {"name": name, "train_seconds": self.train_seconds(name) + seconds}
        self.save()

    def complete(self, name: str, info: dict) -> None:
        info = {"name": name, "train_seconds": self.train_seconds(name),
                "finished_at": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"), **info}
        self.data["completed"] = [s for s in self.data["completed"] if s["name"] != name] + [info]
        self.data["in_progress"] = None
        self.save()


@dataclasses.dataclass
class StageContext:
    cfg: PHCPlusConfig
    out: pathlib.Path
    library: object  # warp_sim.data.library.MotionLibrary of the training clips
    record: StagesRecord
    process_start: float  # time.monotonic() when the command started (PHCPlusConfig.time_limit)

    @property
    def device(self) -> str:
        return self.cfg.run.device

    @property
    def num_clips(self) -> int:
        return self.library.num_clips

    # -- clips
    def clip_mask(self, names) -> torch.Tensor:
        index = {n: i for i, n in enumerate(self.library.clip_names)}
        mask = torch.zeros(self.num_clips, dtype=torch.bool)
        for n in names:
            if n not in index:
                raise ValueError(f"{self.record.path}: clip {n!r} is not in {self.cfg.motions}")
            mask[index[n]] = True
        return mask

    def clip_names_of(self, mask: torch.Tensor) -> list[str]:
        return [self.library.clip_names[i] for i in torch.nonzero(mask.cpu()).flatten().tolist()]

    # -- configs and envs
    def env_config(self, env_cfg: ImitationConfig) -> ImitationConfig:
        if self.cfg.amp.enabled:  # the discriminator reads the env's AMP observations
            env_cfg = dataclasses.replace(env_cfg, compute_amp_obs=True)
        return env_cfg

    def imitate_config(self, name: str, index: int, env_cfg: ImitationConfig, mining: MiningConfig,
                       time_limit: float) -> ImitateConfig:
        cfg = self.cfg
        budget: StageBudget = self.budget(name)
        run = dataclasses.replace(cfg.run, out=str(self.out / name), resume=(self.out / name / "latest.pt").exists(),
                                  max_iterations=budget.max_iterations, max_samples=budget.max_samples,
                                  time_limit=time_limit, seed=cfg.run.seed + index,
                                  eval_every=budget.eval_every or cfg.run.eval_every,
                                  init_from="")  # run.init_from starts P(0) alone (primitive.py)
        amp = dataclasses.replace(cfg.amp, getup_samples=budget.getup_samples) if cfg.amp.enabled else cfg.amp
        return ImitateConfig(motions=cfg.motions, ppo=cfg.ppo, network=cfg.network, run=run, env=env_cfg,
                             amp=amp, mining=mining)

    def budget(self, name: str) -> StageBudget:
        if name == "composer":
            return self.cfg.composer
        return self.cfg.recovery if name == f"primitive_{self.cfg.num_primitives - 1}" else self.cfg.primitive

    def make_env(self, env_cfg: ImitationConfig, seed: int):
        """The stage's training env; under torchrun each rank's own episodes (seed + rank)."""
        from warp_sim.envs import ImitationEnv

        return ImitationEnv(self.library, self.cfg.run.num_worlds, device=self.device, config=env_cfg,
                            seed=seed + distributed.rank(), step_layout=self.cfg.run.step_layout)

    def make_eval_env(self, env_cfg: ImitationConfig):
        """One world per training clip, in the evaluation protocol (train/clip_eval.py)."""
        from warp_sim.envs import ImitationEnv

        ev = eval_config(env_cfg)
        env = ImitationEnv(self.library, self.num_clips, device=self.device, config=ev, seed=self.cfg.run.seed,
                            step_layout=self.cfg.run.evaluation_step_layout)
        return env, self.library.clip_steps(ev.control_dt)  # float64: exact for long clips

    # -- time
    def time_left(self) -> float | None:
        """Seconds left for this run of the command (None: no limit); under torchrun rank 0's
        clock, so that every rank takes the same decision."""
        if not self.cfg.time_limit:
            return None
        return distributed.broadcast_object(self.cfg.time_limit - (time.monotonic() - self.process_start))

    def stage_time_limit(self, name: str) -> tuple[float, bool]:
        """(the runner's time limit, 0 = none; whether the stage's own budget is the binding one)."""
        budget = self.budget(name)
        stage_left = budget.time_limit - self.record.train_seconds(name) if budget.time_limit else None
        stage_left = distributed.broadcast_object(stage_left)  # rank 0's record (ranks' clocks differ)
        process_left = self.time_left()
        limits = [x for x in (stage_left, process_left) if x is not None]
        if not limits:
            return 0.0, False
        limit = max(min(limits), 1e-3)  # > 0: 0 would mean no limit
        return limit, stage_left is not None and (process_left is None or stage_left <= process_left)

    # -- one stage
    def train_stage(self, name: str, env, cfg: ImitateConfig, stage_limit_binds: bool, evaluator=None, actor=None,
                    support: torch.Tensor | None = None, init_fresh=None) -> tuple[Runner, bool]:
        """Train the stage until its budget (resuming from its latest.pt); returns the runner and
        whether the stage is complete (False: this run's time limit stopped it first)."""
        t0 = time.monotonic()
        # under torchrun rank 0 alone evaluates (the runner mines with its failures)
        evaluator = evaluator if cfg.run.eval_every and distributed.is_main() else None
        runner = Runner(env, cfg, start_time=t0, evaluator=evaluator, actor=actor, mining_support=support)
        if cfg.run.resume:
            if distributed.is_main():
                print(f"[phc_plus] {name}: resuming from {cfg.run.out}/latest.pt", flush=True)
        elif init_fresh is not None:
            init_fresh(runner)
        record = runner.learn()
        self.record.add_train_seconds(name, time.monotonic() - t0)
        reason = record["stop_reason"]
        complete = reason in ("max_iterations", "max_samples") or (reason == "time_limit" and stage_limit_binds)
        return runner, complete

    def previous_checkpoint(self, name: str) -> dict:
        return read_checkpoint(self.out / name / "latest.pt", map_location=self.device)


def copy_discriminator(runner: Runner, ckpt: dict) -> None:
    """A new stage's discriminator (and its input normalizer) starts from the previous stage's."""
    if runner.amp is not None and "amp" in ckpt:
        runner.amp.disc.load_state_dict(ckpt["amp"]["disc"])
