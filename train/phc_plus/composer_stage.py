"""The PHC+ composer stage: the K frozen primitives mixed by a composer trained with PPO (+ AMP)
on every clip, with the composer env's fail-state starts. PPO acts in weight space
(train/composer.py ComposedActionEnv); the composer starts as P(0) (weights ~ e_0) and its
discriminator as the fail-state primitive's. At the end the composed policy (primitives,
composer, normalizers) is exported to one safetensors file and evaluated as loaded."""

from __future__ import annotations

import torch

from train import distributed
from train.clip_eval import ClipEvaluator
from train.composer import ComposedActionEnv, Composer
from train.phc_plus.stages import StageContext, copy_discriminator
from train.policy import export_phc_plus, load_primitive_stack, load_teacher

EXPORT_NAME = "phc_plus.safetensors"


def primitive_checkpoints(ctx: StageContext) -> list:
    return [ctx.out / f"primitive_{k}" / "latest.pt" for k in range(ctx.cfg.num_primitives)]


def train_composer(ctx: StageContext) -> bool:
    """Train (or resume) the composer, export and record it; False if the run's time limit stopped it first."""
    cfg, name, K = ctx.cfg, "composer", ctx.cfg.num_primitives
    index = K  # the stage's index (seeds)
    env_cfg = ctx.env_config(cfg.composer_env.apply(cfg.env))
    time_limit, stage_binds = ctx.stage_time_limit(name)
    imitate_cfg = ctx.imitate_config(name, index, env_cfg, cfg.mining, time_limit)

    stack = load_primitive_stack(primitive_checkpoints(ctx), device=ctx.device)
    base_env = ctx.make_env(env_cfg, seed=imitate_cfg.run.seed)
    if not cfg.mining.enabled:
        # every clip, uniformly: the stages share one motion library, whose sampling weights the
        # fail-state primitive left on its own clip subset
        base_env.set_clip_weights(torch.full((ctx.num_clips,), 1.0 / ctx.num_clips))
    env = ComposedActionEnv(base_env, stack)
    main = distributed.is_main()  # under torchrun rank 0 alone evaluates and exports
    evaluator = None
    if main:
        eval_env, steps = ctx.make_eval_env(env_cfg)
        evaluator = ClipEvaluator(ComposedActionEnv(eval_env, stack), steps)  # the runner's policy gives weights
    torch.manual_seed(imitate_cfg.run.seed)  # the composer's initial weights (a resumed run loads them)
    composer = Composer(env.obs_dim, K, cfg.network.actor_hidden, cfg.network.activation)
    composer.start_as_primitive(0)
    if main:
        print(f"[phc_plus] composer over {K} primitives: {ctx.num_clips} clips", flush=True)

    def init_fresh(runner):
        copy_discriminator(runner, ctx.previous_checkpoint(f"primitive_{K - 1}"))

    runner, complete = ctx.train_stage(name, env, imitate_cfg, stage_binds, evaluator=evaluator, actor=composer,
                                       init_fresh=init_fresh)
    if not complete:
        return False
    info = None
    if main:
        path = export(ctx)
        # the exported teacher, as loaded, on the plain evaluation env
        teacher = load_teacher(path, device=ctx.device)
        result = ClipEvaluator(eval_env, steps)(teacher)
        info = {"kind": "composer", "dir": name, "iteration": runner.iteration, "samples": runner.samples,
                "clips": ctx.num_clips, "export": path.name,
                "eval": {"succ": result["succ"], "mean_episode_fraction": result["mean_episode_fraction"],
                         "failed_clips": ctx.clip_names_of(result["failed"].cpu())}}
    info = distributed.broadcast_object(info)  # every rank records rank 0's result
    ctx.record.data["export"] = info["export"]
    ctx.record.complete(name, info)
    if main:
        print(f"[phc_plus] composer done: succ {info['eval']['succ']:.4f}; wrote {path}", flush=True)
    return True


def export(ctx: StageContext):
    dtype = torch.bfloat16 if ctx.cfg.export_dtype == "bf16" else torch.float32
    path = export_phc_plus(primitive_checkpoints(ctx), ctx.out / "composer" / "latest.pt", ctx.out / EXPORT_NAME,
                           dtype=dtype)
    ctx.record.data["export"] = path.name
    ctx.record.save()
    return path
