"""Train the PHC+ imitation policy with PPO.

    python -m train.imitate --motions motions.npz --out runs/NAME [overrides]
    python -m train.imitate --motions motions.npz --out runs/NAME --resume          # continue latest.pt
    python -m train.imitate --motions motions.npz --out runs/NAME --time-limit 3500 --export policy.safetensors
    python -m train.imitate --motions motions.npz --out runs/NEW --init-from warm.safetensors   # train/warm_start.py

Only the cache's training split is sampled (and evaluated during training) unless --split all.
Run settings (--num-worlds, --device, --seed, --max-iterations, --max-samples, --time-limit,
--checkpoint-every, --log-every, --out, --resume, --init-from, --precision, --compile) have no prefix; PPO,
network and env settings are --ppo.*, --network.*, --env.* (see --help).
AMP (--amp.enabled, off by default; switches the env's AMP observations on) and hard-negative
mining (--mining.enabled, with --eval-every N) are --amp.* and --mining.*.

Several GPUs (docs/training.md): torchrun --standalone --nproc_per_node N -m train.imitate ...
(--num-worlds is per rank; rank r uses cuda:LOCAL_RANK and seed + r).
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import time
from typing import Annotated

import torch
import tyro

from train.amp import AMPConfig
from train.config import ImitateConfig, MiningConfig, NetworkConfig, PPOConfig, RunConfig
from warp_sim.envs.config import ImitationConfig  # the config dataclass; the env is built only in train()


@dataclasses.dataclass
class ImitateArgs:
    motions: str  # motion-cache .npz path
    split: str = "train"  # clips trained on: "train" (the cache's training split; its test clips stay unseen) or "all"
    run: Annotated[RunConfig, tyro.conf.OmitArgPrefixes] = dataclasses.field(
        default_factory=RunConfig)  # worlds, device, limits, checkpoints, resume, warm start
    ppo: PPOConfig = dataclasses.field(default_factory=PPOConfig)  # PPO (facts.md 5)
    network: NetworkConfig = dataclasses.field(default_factory=NetworkConfig)  # actor and critic MLPs
    env: ImitationConfig = dataclasses.field(default_factory=ImitationConfig)  # the imitation env
    amp: AMPConfig = dataclasses.field(default_factory=AMPConfig)  # adversarial motion prior (off)
    mining: MiningConfig = dataclasses.field(default_factory=MiningConfig)  # hard-negative mining (off)
    export: str | None = None  # after training, write the act-only policy (.safetensors) here

    def config(self) -> ImitateConfig:
        return with_amp_observations(ImitateConfig(motions=self.motions, split=self.split, ppo=self.ppo,
                                                   network=self.network, run=self.run, env=self.env,
                                                   amp=self.amp, mining=self.mining))


def with_amp_observations(cfg: ImitateConfig) -> ImitateConfig:
    """AMP on -> the env computes its AMP observations (recorded so in config.json)."""
    if cfg.amp.enabled and not cfg.env.compute_amp_obs:
        cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, compute_amp_obs=True))
    return cfg


def train(cfg: ImitateConfig, export: str | None = None, start_time: float | None = None,
          given: set[str] | None = None) -> dict:
    """Train (or resume) one run; ``given``: the command line's flags (train.cli.given_flags), so
    that a run from a file takes that file's settings for what the command did not set."""
    from train import distributed
    from train.policy import export_policy
    from train.runner import Runner

    cfg = with_amp_observations(cfg)
    cfg, rank = join_ranks(cfg)
    try:
        cfg = inherit_env_contract(cfg, rank, given)
        env, evaluator = make_rank_env(cfg, rank)
        runner = Runner(env, cfg, start_time=start_time, evaluator=evaluator)
        record = runner.learn()
        if export and rank == 0:
            path = export_policy(runner.out_dir / "latest.pt", export)
            print(f"[imitate] wrote {path}")
    finally:
        distributed.shutdown()
    return record


def inherit_env_contract(cfg, rank: int = 0, given: set[str] | None = None, who: str = "imitate"):
    """A run that goes on from a policy (--init-from a warm start or policy file) takes that
    file's env settings its actions depend on (action mode, residual clamp, physics, goal form:
    train.policy.TEACHER_CONTRACT_FIELDS), so that it acts as the policy was trained; a run that
    goes on from its own checkpoint (--resume) takes every env setting of that checkpoint (rewards,
    fail-state starts and termination too), so that every call of a resumed run builds the same
    env. Either only where the command did not set them (``given``, the command line's flags;
    None: where they are at the ImitationConfig default); a value given is kept (a different
    action mode is then refused by the runner's warm start), and a resume says which given ones
    differ from the checkpoint's. A resumed run also keeps its checkpoint's --num-worlds unless
    given. ``cfg``: any trainer config with ``run`` and ``env`` (train.pulse_scratch's too)."""
    from train.cli import given_env_fields
    from train.policy import TEACHER_CONTRACT_FIELDS, adopt_teacher_env
    from train.runner import note_config_changes

    run = cfg.run
    recorded, source, worlds = None, None, None
    latest = pathlib.Path(run.out) / "latest.pt"
    if run.resume and latest.is_file():
        try:
            ckpt = torch.load(latest, map_location="cpu", weights_only=True, mmap=True)
        except Exception as e:  # noqa: BLE001 - torch raises many types for a truncated or foreign file
            numbered = sorted(latest.parent.glob("ckpt_*.pt"))
            hint = (f"; the run's numbered checkpoints ({numbered[-1].name} the last) can replace it"
                    if numbered else "")
            raise ValueError(f"{latest}: not a readable training checkpoint ({type(e).__name__}: {e}){hint}") from e
        if isinstance(ckpt, dict):
            recorded, source = ckpt.get("env_config"), latest
            worlds = ((ckpt.get("config") or {}).get("run") or {}).get("num_worlds")
    elif run.init_from and not run.resume:
        from train.warm_start import read_init_source

        recorded, source = read_init_source(run.init_from)[0].get("env_config"), run.init_from
    notes = []
    if worlds is not None and given is not None and "num-worlds" not in given and int(worlds) != run.num_worlds:
        cfg = dataclasses.replace(cfg, run=dataclasses.replace(run, num_worlds=int(worlds)))
        notes.append(f"num_worlds = {int(worlds)}")
    if recorded:
        fields = TEACHER_CONTRACT_FIELDS
        if source == latest:  # the run's own env, whole
            fields = tuple(f.name for f in dataclasses.fields(cfg.env))
        env, adopted = adopt_teacher_env(recorded, cfg.env, given_env_fields(given, fields), fields=fields)
        if source == latest and rank == 0:
            note_config_changes(latest, {"config": {"env": recorded}}, "env", env, who)
        if adopted:
            cfg = dataclasses.replace(cfg, env=env)
            notes += [f"{k} = {getattr(env, k)!r}" for k in adopted]
    if notes and rank == 0:
        print(f"[{who}] the run takes " + ", ".join(notes) + f" from {source}")
    return cfg


def join_ranks(cfg):
    """Under torchrun with several processes: join the process group and take this rank's device
    (a no-op in one process). Returns (cfg with that device, rank); call distributed.shutdown()
    when done."""
    from train import distributed

    from train.cli import check_device

    several = int(os.environ.get("WORLD_SIZE", "1")) > 1  # then distributed.init gives each rank its GPU
    check_device(cfg.run.device.split(":")[0] if several else cfg.run.device)
    device = distributed.init(cfg.run.device)
    if device != cfg.run.device:
        cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, device=device))
    return cfg, distributed.rank()


def make_rank_env(cfg, rank: int):
    """This rank's training env on the cache's clips of cfg.split, seeded seed + rank (each rank
    its own episodes; the trainers start the networks identical), and on rank 0 the clip
    evaluator when cfg.run.eval_every > 0 (rank 0 alone evaluates). Returns (env, evaluator)."""
    from warp_sim.envs import ImitationEnv

    env_seed = cfg.run.seed + rank
    torch.manual_seed(env_seed)
    motions = load_training_motions(cfg.motions, cfg.split, cfg.run.device)
    env = ImitationEnv(motions, cfg.run.num_worlds, device=cfg.run.device, config=cfg.env, seed=env_seed,
                       step_layout=cfg.run.step_layout)
    evaluator = make_clip_evaluator(env.motions, cfg) if cfg.run.eval_every and rank == 0 else None
    return env, evaluator


def load_training_motions(path: str, split: str, device: str):
    """The motion library a run trains on: the cache's training split (split "train") or all of it."""
    from warp_sim.data.library import SPLIT_TRAIN, MotionData, MotionLibrary

    if split not in ("train", "all"):
        raise ValueError(f"split must be 'train' or 'all', got {split!r}")
    data = MotionData.load(path)  # read once: checked, then subset
    if split == "train":
        keep = data.clip_split == SPLIT_TRAIN
        if not keep.any():
            raise ValueError(f"{path}: no clip in the training split (field 'clip_split'); "
                             "pass --split all to train on its clips anyway")
        data = data.subset(keep)
    return MotionLibrary(data, device=device)


def make_clip_evaluator(motions, cfg: ImitateConfig):
    """Every training clip once from frame 0 in the evaluation protocol (one world per clip)."""
    from warp_sim.envs import ImitationEnv, eval_config

    from train.clip_eval import ClipEvaluator

    eval_cfg = eval_config(cfg.env)
    env = ImitationEnv(motions, motions.num_clips, device=cfg.run.device, config=eval_cfg, seed=cfg.run.seed,
                       step_layout=cfg.run.evaluation_step_layout)
    return ClipEvaluator(env, motions.clip_steps(eval_cfg.control_dt))  # float64: exact for long clips


def main(argv: list[str] | None = None) -> None:
    start_time = time.monotonic()  # --time-limit counts from here (env construction included)
    args = tyro.cli(ImitateArgs, args=argv, description=__doc__)
    from train.cli import given_flags

    train(args.config(), export=args.export, start_time=start_time, given=given_flags(argv))


if __name__ == "__main__":
    import sys

    from train.cli import run_main

    sys.exit(run_main(main))
