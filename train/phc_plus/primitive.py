"""A PHC+ primitive stage: P(k) trained with PPO (+ AMP), then frozen and evaluated.

- P(0): every clip, progressive hard-negative mining over all of them; with --run.init-from it
  starts from that file's networks (e.g. the first imitator), its counts at 0.
- P(k), 0 < k < K - 1: starts as a copy of P(k - 1) (actor, critic, normalizers, discriminator)
  and trains on P(k - 1)'s hard set: the clips it failed in its final evaluation or in the
  last `hard_set_rounds` evaluations of its training; sampling starts uniform over that set
  and mining goes on inside it.
- P(K - 1): the fail-state primitive, also a copy of its predecessor, on the `recovery_clips`
  with the `recovery_env` starts (fallen, far, recovery episodes); no mining.
"""

from __future__ import annotations

import torch

from train import distributed
from train.config import MiningConfig
from train.phc_plus.stages import StageContext, copy_discriminator
from train.policy import load_policy


def train_primitive(ctx: StageContext, k: int) -> bool:
    """Train (or resume) primitive k and record it in stages.json; False if the run's time limit
    stopped it first."""
    cfg, name = ctx.cfg, f"primitive_{k}"
    recovery = k == cfg.num_primitives - 1
    env_cfg = ctx.env_config(cfg.recovery_env.apply(cfg.env) if recovery else cfg.env)
    support, note = _clips(ctx, k, recovery)
    mining = MiningConfig(enabled=False) if recovery else cfg.mining
    time_limit, stage_binds = ctx.stage_time_limit(name)
    imitate_cfg = ctx.imitate_config(name, k, env_cfg, mining, time_limit)

    env = ctx.make_env(env_cfg, seed=imitate_cfg.run.seed)
    if not mining.enabled:  # uniform over the stage's clips (with mining the runner sets its weights)
        env.set_clip_weights(support.float() / support.sum())
    main = distributed.is_main()  # under torchrun rank 0 alone evaluates
    evaluator = None
    if main:
        from train.clip_eval import ClipEvaluator

        eval_env, steps = ctx.make_eval_env(env_cfg)
        evaluator = ClipEvaluator(eval_env, steps)
        print(f"[phc_plus] {name} ({'fail-state recovery' if recovery else 'imitation'}): "
              f"{int(support.sum())} of {ctx.num_clips} clips{note}", flush=True)

    def init_fresh(runner):
        if k == 0:
            if cfg.run.init_from:
                start_from_policy(runner, cfg.run.init_from)
            return
        prev = ctx.previous_checkpoint(f"primitive_{k - 1}")
        ppo = runner.ppo  # P(k) starts as a copy of P(k - 1), as the public PNN training does
        ppo.actor.load_state_dict(prev["ppo"]["actor"])
        ppo.critic.load_state_dict(prev["ppo"]["critic"])
        ppo.obs_normalizer.load_state_dict(prev["ppo"]["obs_normalizer"])
        ppo.value_normalizer.load_state_dict(prev["ppo"]["value_normalizer"])
        copy_discriminator(runner, prev)

    runner, complete = ctx.train_stage(name, env, imitate_cfg, stage_binds, evaluator=evaluator,
                                       support=support if mining.enabled else None, init_fresh=init_fresh)
    if not complete:
        return False

    info = None
    if main:  # frozen: the saved checkpoint, deterministic, every clip once
        policy = load_policy(ctx.out / name / "latest.pt", device=ctx.device)
        result = evaluator(policy)
        failed = result["failed"].cpu() & support
        info = {"kind": "recovery" if recovery else "imitation", "dir": name, "iteration": runner.iteration,
                "samples": runner.samples, "clips": int(support.sum()),
                "eval": {"succ": result["succ"], "mean_episode_fraction": result["mean_episode_fraction"],
                         "failed_clips": ctx.clip_names_of(result["failed"].cpu())}}
        if not recovery:
            hard = failed.clone()
            if runner.miner is not None:  # failures of the last evaluation rounds of the training too
                recent = runner.miner.failed_in_last(cfg.hard_set_rounds).cpu()
                hard[recent] = True
                hard &= support
            info["hard_set"] = ctx.clip_names_of(hard)
    # every rank records rank 0's result (the next stage's clips come from it); the broadcast also
    # waits for rank 0, whose checkpoint the next stage starts from
    info = distributed.broadcast_object(info)
    ctx.record.complete(name, info)
    if main:
        print(f"[phc_plus] {name} done: succ {info['eval']['succ']:.4f}"
              + (f", hard set {len(info['hard_set'])} clips" if not recovery else ""), flush=True)
    return True


def start_from_policy(runner, path) -> None:
    """P(0) from a warm start or policy file (--run.init-from, e.g. the first imitator): its
    networks and normalizers (a policy file: a fresh critic that learns alone for
    run.critic_warmup iterations), with the stage's own counts starting at 0, as P(k) starts from
    its copy of P(k - 1), so that the stage budget is this stage's training."""
    runner.warm_start(path)
    warmup_left = runner.actor_frozen_until - runner.iteration
    runner.iteration, runner.samples = 0, 0
    runner.actor_frozen_until = max(0, warmup_left)
    if distributed.is_main():
        print(f"[phc_plus] primitive_0 starts from {path}"
              + (f"; critic alone for {warmup_left} iterations" if warmup_left > 0 else ""), flush=True)


def _clips(ctx: StageContext, k: int, recovery: bool) -> tuple[torch.Tensor, str]:
    """(the stage's clips as a (clips,) bool mask, a note for the log)."""
    cfg = ctx.cfg
    everything = torch.ones(ctx.num_clips, dtype=torch.bool)
    if recovery:
        if not cfg.recovery_clips:
            return everything, ""
        mask = torch.tensor([any(s in n for s in cfg.recovery_clips) for n in ctx.library.clip_names])
        if not mask.any():
            raise ValueError(f"PHCPlusConfig.recovery_clips {list(cfg.recovery_clips)}: no clip name of "
                             f"{cfg.motions} contains any of them")
        return mask, f" (names with {list(cfg.recovery_clips)})"
    if k == 0:
        return everything, ""
    prev = ctx.record.completed(f"primitive_{k - 1}")
    if not prev["hard_set"]:  # P(k - 1) tracks every clip: nothing hard left, train on all of them
        return everything, f" (primitive_{k - 1} failed none: all clips)"
    return ctx.clip_mask(prev["hard_set"]), f" (primitive_{k - 1}'s hard set)"
