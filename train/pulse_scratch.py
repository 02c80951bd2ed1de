"""PULSE's networks trained from scratch with PPO, no teacher: the no-distillation ablation of
seed C.2 (Table 3).

    python -m train.pulse_scratch --motions motions.npz --out runs/pulse_rl [overrides]
    python -m train.pulse_scratch --motions M --out runs/pulse_rl --resume                # continue latest.pt
    python -m train.pulse_scratch --motions M --out runs/pulse_rl --time-limit 3500 --export pulse_rl.safetensors

The PPO actor is PULSE's encoder -> z -> decoder (train/pulse.py, latent "vae"): each rollout
step draws z = mu_e + sigma_e eps with the reparameterisation, so the action mean is itself
random (the seed names this mix of the bottleneck's sampling and RL's as what keeps it from
converging). The step's eps is stored with the rollout and the update re-evaluates the actor
with it (the public code's z_noise), so PPO's ratio compares the policy before and after the
update at the same z, not two z draws. Everything else is train.imitate's PPO: reward,
PPOConfig (its adaptive rate included), env, AMP, mining. Beside it each minibatch adds
beta KL(q || prior), with beta on the distillation's schedule in samples. PPO's minibatches are
shuffled single samples, not sequences, so L_regu has nothing to act on and is not used.
Evaluation and export read z = mu_e. The checkpoint is the runner's (actor_kind
"pulse-bottleneck" plus the networks' net_meta), and load_pulse, export_pulse, eval.imitation
and eval.generate read it as they read a distilled model. Run settings have no prefix; the
others are --net.*, --bottleneck.*, --ppo.*, --env.*, --amp.*, --mining.*; the critic is an MLP
of --critic-hidden. Several GPUs: torchrun, as train.imitate (the runner's path; each rank's KL
term is part of its loss, whose gradients are averaged).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Annotated

import torch
import tyro
from torch import nn

from train import distributed
from train.amp import AMPConfig
from train.config import MiningConfig, NetworkConfig, PPOConfig, RunConfig
from train.distill_pulse import BETA_END_SAMPLES, BETA_START_SAMPLES
from train.pulse import (BOTTLENECK_ACTOR_KIND, PulseNetConfig, PulseNets, _net_meta, annealed_beta, export_pulse,
                         gaussian_kl)
from train.runner import Runner, _to_plain
from warp_sim.envs.config import ImitationConfig



@dataclasses.dataclass
class BottleneckConfig:
    beta_start: float = 0.01
    beta_end: float = 0.001
    beta_anneal_start: int = BETA_START_SAMPLES  # samples, as DistillConfig
    beta_anneal_end: int = BETA_END_SAMPLES
    self_obs_key: str = "self"  # env.obs_layout entry of the self (proprioceptive) obs

    def __post_init__(self):
        if self.beta_start < 0.0 or self.beta_end < 0.0:
            raise ValueError(f"BottleneckConfig: beta_start and beta_end must be >= 0, got {self.beta_start}, "
                             f"{self.beta_end}")
        if self.beta_anneal_end < self.beta_anneal_start:
            raise ValueError(f"BottleneckConfig: beta_anneal_end ({self.beta_anneal_end}) < beta_anneal_start "
                             f"({self.beta_anneal_start})")

    def beta(self, samples: int) -> float:
        return annealed_beta(samples, self.beta_start, self.beta_end, self.beta_anneal_start, self.beta_anneal_end)


@dataclasses.dataclass
class PulseScratchConfig:
    motions: str = ""
    split: str = "train"  # clips trained on: "train" (the cache's training split) or "all"
    net: PulseNetConfig = dataclasses.field(default_factory=PulseNetConfig)
    bottleneck: BottleneckConfig = dataclasses.field(default_factory=BottleneckConfig)
    ppo: PPOConfig = dataclasses.field(default_factory=PPOConfig)
    critic_hidden: tuple[int, ...] = (2048, 1536, 1024, 1024, 512, 512)  # the imitator's critic
    run: RunConfig = dataclasses.field(default_factory=lambda: RunConfig(out="runs/pulse_rl"))
    env: ImitationConfig = dataclasses.field(default_factory=ImitationConfig)
    amp: AMPConfig = dataclasses.field(default_factory=AMPConfig)
    mining: MiningConfig = dataclasses.field(default_factory=MiningConfig)

    def __post_init__(self):
        if self.net.latent != "vae":
            raise ValueError(f"PulseScratchConfig.net.latent must be 'vae' (the seed's ablation), got {self.net.latent!r}")

    @property
    def network(self) -> NetworkConfig:
        """What the runner records and builds the critic from (the actor is BottleneckActor)."""
        return NetworkConfig(actor_hidden=self.net.decoder_hidden, critic_hidden=self.critic_hidden,
                             activation=self.net.activation)

    def to_dict(self) -> dict:
        return _to_plain(self)


class BottleneckActor(nn.Module):
    """Normalized obs -> action mean through PULSE's variational bottleneck."""

    kind = BOTTLENECK_ACTOR_KIND

    def __init__(self, nets: PulseNets):
        super().__init__()
        if nets.latent_form != "vae":
            raise ValueError(f"BottleneckActor: latent {nets.latent_form!r}; the ablation uses 'vae'")
        self.nets = nets
        self.noise_dim = nets.cfg.latent_dim  # PPO draws eps per step and stores it with the rollout
        self.sample_latent = True  # False: z = mu_e (evaluation)

    def forward(self, obs_n: torch.Tensor, eps: torch.Tensor | None = None) -> torch.Tensor:
        """z = mu_e + sigma_e eps (eps: PPO's stored draw; None: a fresh one), or mu_e when not
        sample_latent."""
        mu, log_var = self.nets.posterior(obs_n)
        if self.sample_latent:
            if eps is None:
                eps = torch.randn_like(mu)
            z = mu + torch.exp(0.5 * log_var) * eps.to(mu.dtype)
        else:
            z = mu
        return self.nets.decode(self.nets.self_part(obs_n), z)

    def kl(self, obs_n: torch.Tensor) -> torch.Tensor:
        """KL(q(z | obs) || p(z | self obs)) per sample, float32: (B,)."""
        mu_p, lv_p = self.nets.prior(self.nets.self_part(obs_n))
        mu_e, lv_e = self.nets.posterior(obs_n, prior_mu=mu_p)
        return gaussian_kl(mu_e.float(), lv_e.float(), mu_p.float(), lv_p.float())


class BottleneckRunner(Runner):
    """train.runner.Runner with the BottleneckActor and its KL term."""

    def __init__(self, env, cfg: PulseScratchConfig, **kwargs):
        layout = getattr(env, "obs_layout", None) or {}
        key = cfg.bottleneck.self_obs_key
        if key not in layout:
            raise ValueError(f"BottleneckConfig.self_obs_key {key!r} is not in env.obs_layout {sorted(layout)}")
        torch.manual_seed(cfg.run.seed)
        actor = BottleneckActor(PulseNets(env.obs_dim, env.act_dim, layout[key], cfg.net))
        super().__init__(env, cfg, actor=actor, **kwargs)

    @property
    def nets(self) -> PulseNets:
        return self.ppo.actor.nets

    @torch.no_grad()
    def act_deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        self.ppo.actor.sample_latent = False
        try:
            return super().act_deterministic(obs)
        finally:
            self.ppo.actor.sample_latent = True

    def extra_minibatch_loss(self):
        """beta KL(q || prior) of the minibatch's stored observations (beta of this iteration)."""
        self._beta = self.cfg.bottleneck.beta(self.samples)
        s = self.ppo.storage
        obs_norm = s.obs_norm.reshape(s.horizon * s.num_worlds, self.env.obs_dim)

        def kl_loss(idx):
            with self.ppo._autocast():
                kl = self.ppo.actor.kl(obs_norm[idx]).mean()
            return self._beta * kl, {"bottleneck/kl": kl.detach()}

        return kl_loss

    def update(self) -> dict[str, torch.Tensor]:
        losses = super().update()
        losses["bottleneck/beta"] = torch.tensor(self._beta, device=self.device)
        return losses

    def checkpoint(self) -> dict:
        return {**super().checkpoint(), "net_meta": _net_meta(self.nets)}

    def check_resume_checkpoint(self, path, ckpt: dict) -> None:
        if ckpt.get("net_meta") != _net_meta(self.nets):
            raise ValueError(f"{path}: field 'net_meta' is {ckpt.get('net_meta')}, this run's networks are "
                             f"{_net_meta(self.nets)}")

    def warm_start(self, path) -> None:
        raise ValueError(f"{path}: --init-from starts an MLP actor; the bottleneck ablation trains from scratch")


# ---------------------------------------------------------------------------- CLI
@dataclasses.dataclass
class PulseScratchArgs:
    motions: str  # motion-cache .npz path
    split: str = "train"  # clips trained on: "train" (the cache's training split) or "all"
    run: Annotated[RunConfig, tyro.conf.OmitArgPrefixes] = dataclasses.field(
        default_factory=lambda: RunConfig(out="runs/pulse_rl"))
    net: PulseNetConfig = dataclasses.field(default_factory=PulseNetConfig)
    bottleneck: BottleneckConfig = dataclasses.field(default_factory=BottleneckConfig)
    ppo: PPOConfig = dataclasses.field(default_factory=PPOConfig)
    critic_hidden: tuple[int, ...] = (2048, 1536, 1024, 1024, 512, 512)
    env: ImitationConfig = dataclasses.field(default_factory=ImitationConfig)
    amp: AMPConfig = dataclasses.field(default_factory=AMPConfig)
    mining: MiningConfig = dataclasses.field(default_factory=MiningConfig)
    export: str | None = None  # after training, write the PULSE model (.safetensors) here
    export_fp32: bool = False  # the export's networks in float32 instead of bf16

    def config(self) -> PulseScratchConfig:
        return PulseScratchConfig(motions=self.motions, split=self.split, net=self.net, bottleneck=self.bottleneck,
                                  ppo=self.ppo, critic_hidden=self.critic_hidden, run=self.run, env=self.env,
                                  amp=self.amp, mining=self.mining)


def train(cfg: PulseScratchConfig, export: str | None = None, export_dtype=torch.bfloat16,
          start_time: float | None = None, given: set[str] | None = None) -> dict:
    """Train (or resume); ``given``: the command line's flags, so that a resumed run keeps its
    checkpoint's env settings and world count for what the command does not set (train.imitate)."""
    from train.imitate import inherit_env_contract, join_ranks, make_rank_env, with_amp_observations

    cfg = with_amp_observations(cfg)
    cfg, rank = join_ranks(cfg)  # under torchrun: this rank's device
    try:
        cfg = inherit_env_contract(cfg, rank, given, who="pulse_scratch")
        env, evaluator = make_rank_env(cfg, rank)
        runner = BottleneckRunner(env, cfg, start_time=start_time, evaluator=evaluator)
        record = runner.learn()
        if export and rank == 0:
            path = export_pulse(runner.out_dir / "latest.pt", export, dtype=export_dtype)
            print(f"[pulse_scratch] wrote {path}")
    finally:
        distributed.shutdown()
    return record


def main(argv: list[str] | None = None) -> None:
    start_time = time.monotonic()
    args = tyro.cli(PulseScratchArgs, args=argv, description=__doc__)
    from train.cli import given_flags

    train(args.config(), export=args.export, export_dtype=torch.float32 if args.export_fp32 else torch.bfloat16,
          start_time=start_time, given=given_flags(argv))


if __name__ == "__main__":
    import sys

    from train.cli import run_main

    sys.exit(run_main(main))
