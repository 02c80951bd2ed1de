"""Online (DAgger-style) distillation of a frozen imitator into PULSE (train/pulse.py).

    python -m train.distill_pulse --teacher phc_plus.safetensors --motions motions.npz --out runs/pulse
    python -m train.distill_pulse --teacher T --motions M --out runs/pulse --resume        # continue latest.pt
    python -m train.distill_pulse --teacher T --motions M --out runs/pulse --time-limit 3500 --export pulse.safetensors

The student acts: every step z = mu_e + sigma_e eps (reparameterised) and the decoder's mean
action go to the env (no action noise); the teacher labels every visited obs. After each
horizon the student is fit on the rollout: L = L_action + beta KL(q || prior) + alpha L_regu,
minibatches of whole per-world sequences (L_regu needs consecutive steps). The ablation latents
(--net.latent sphere|vq, seed C.3) act with their deterministic code; "sphere" drops the KL,
"vq" replaces it with VQ-VAE's codebook + vq_commitment x commitment losses; L_regu then
smooths the encoder output e. Run settings have no
prefix (--num-worlds, --time-limit, --resume, ...); --net.*, --distill.*, --env.*, --mining.*.

Several GPUs, as train.imitate (docs/training.md): torchrun --standalone --nproc_per_node N -m
train.distill_pulse ... (--num-worlds is per rank; rank r uses cuda:LOCAL_RANK and seed + r; the
gradients are averaged and the normalizer merged over ranks; rank 0 evaluates, mines, and writes).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time
from typing import Annotated

import torch
import tyro

from train import distributed
from train.config import MiningConfig, RunConfig
from train.hard_negatives import HardNegativeMiner, mining_round
from train.normalizer import RunningNormalizer
from train.policy import action_mapping_differs
from train.ppo import configure_precision
from train.pulse import (PULSE_CHECKPOINT_KIND, PulseNetConfig, PulseNets, _net_meta, action_loss, annealed_beta,
                         export_pulse, gaussian_kl, latent_regu, quantize, read_pulse_checkpoint,
                         vq_losses)
from train.runner import (EpisodeStats, _to_plain, append_jsonl, eval_due_seconds, fresh_rank_envs, git_revision,
                          local_stop_reason, note_config_changes, note_step_layout_change, rank_state_path,
                          ranks_restore_together, read_rank_state, resume_metrics_log, save_atomic)
from warp_sim.envs.config import ACTION_MAPPING_FIELDS, ImitationConfig
from warp_sim.io_atomic import atomic_write_text

# beta's window in samples: the PULSE code anneals over epochs 2500..5000 of 98,304 samples
# (3072 envs x 32 steps); the seed's 2.5e9..5e9 is most likely an exponent typo (facts.md 7.2).
BETA_START_SAMPLES = 2500 * 98_304
BETA_END_SAMPLES = 5000 * 98_304
LOSS_TERMS = ("loss", "action", "kl", "regu", "vq")  # logged as loss/<term>


@dataclasses.dataclass
class DistillConfig:
    horizon: int = 32  # control steps per world per iteration
    minibatch_size: int = 16384  # samples per gradient step (whole horizon-long sequences)
    mini_epochs: int = 6
    learning_rate: float = 5e-4  # Adam (PULSE kin_lr, seed Table 1)
    max_grad_norm: float = 50.0
    # "l2" (PULSE code: ||a - a*||), "squared_l2" (paper/seed: ||a - a*||^2), "mse" (per-dim mean);
    # l2 by default: the code's, and on the humanoid it tracked better at fewer samples (docs/training.md)
    action_loss: str = "l2"
    beta_start: float = 0.01
    beta_end: float = 0.001
    beta_anneal_start: int = BETA_START_SAMPLES  # samples
    beta_anneal_end: int = BETA_END_SAMPLES
    alpha: float = 0.005  # weight of L_regu
    vq_commitment: float = 0.25  # latent "vq": weight of the commitment loss (VQ-VAE's beta)
    # latent "vq": a code that no minibatch of this many updates in a row picked restarts at a random
    # encoder output part (0: never), so that codes the encoder does not reach do not stay dead
    vq_restart_after: int = 2
    # "paper": ||mu_t - mu_{t-1}||^2; "code": ||mu_t - 0.99 mu_{t-1}|| (not in an episode's first 2 steps)
    regu_form: str = "paper"
    normalize_obs: bool = True
    self_obs_key: str = "self"  # env.obs_layout entry of the self (proprioceptive) obs

    def __post_init__(self):
        if self.horizon < 1 or self.minibatch_size < 1 or self.mini_epochs < 1:
            raise ValueError("DistillConfig: horizon, minibatch_size and mini_epochs must be >= 1")
        if self.action_loss not in ("squared_l2", "l2", "mse"):
            raise ValueError(f"DistillConfig.action_loss must be 'squared_l2', 'l2' or 'mse', got {self.action_loss!r}")
        if self.regu_form not in ("paper", "code"):
            raise ValueError(f"DistillConfig.regu_form must be 'paper' or 'code', got {self.regu_form!r}")
        if self.learning_rate <= 0.0:
            raise ValueError(f"DistillConfig.learning_rate must be > 0, got {self.learning_rate}")
        if self.vq_commitment < 0.0:
            raise ValueError(f"DistillConfig.vq_commitment must be >= 0, got {self.vq_commitment}")
        if self.vq_restart_after < 0:
            raise ValueError(f"DistillConfig.vq_restart_after must be >= 0, got {self.vq_restart_after}")
        if self.beta_anneal_end < self.beta_anneal_start:
            raise ValueError(f"DistillConfig: beta_anneal_end ({self.beta_anneal_end}) < beta_anneal_start "
                             f"({self.beta_anneal_start})")

    def beta(self, samples: int) -> float:
        """beta_start until beta_anneal_start samples, linear to beta_end at beta_anneal_end, then constant."""
        return annealed_beta(samples, self.beta_start, self.beta_end, self.beta_anneal_start, self.beta_anneal_end)


@dataclasses.dataclass
class PulseConfig:
    teacher: str = ""  # exported imitator (.safetensors) or training checkpoint, see train.policy.load_teacher
    motions: str = ""
    split: str = "train"  # clips distilled on: "train" (the cache's training split) or "all"
    net: PulseNetConfig = dataclasses.field(default_factory=PulseNetConfig)
    distill: DistillConfig = dataclasses.field(default_factory=DistillConfig)
    run: RunConfig = dataclasses.field(default_factory=lambda: RunConfig(out="runs/pulse"))
    env: ImitationConfig = dataclasses.field(default_factory=ImitationConfig)
    mining: MiningConfig = dataclasses.field(default_factory=MiningConfig)

    def to_dict(self) -> dict:
        return _to_plain(self)


class PulseDistiller:
    """Owns the distillation loop: rollout (student acts, teacher labels) -> supervised update ->
    logging -> checkpoint, with exact resume and a wall-clock limit (as train/runner.py)."""

    def __init__(self, env, teacher, cfg: PulseConfig, out_dir=None, start_time: float | None = None,
                 evaluator=None):
        self.start_time = time.monotonic() if start_time is None else start_time
        self.env, self.teacher, self.cfg = env, teacher, cfg
        self.dcfg, self.run_cfg = cfg.distill, cfg.run
        self.out_dir = pathlib.Path(out_dir if out_dir is not None else cfg.run.out)
        self.device = torch.device(cfg.run.device)
        # RunConfig is shared with train.imitate; these of its fields only the PPO runner reads
        for field, unused in (("init_from", bool(cfg.run.init_from)), ("compile", cfg.run.compile),
                              ("profile_iteration", bool(cfg.run.profile_iteration))):
            if unused:
                raise ValueError(f"RunConfig.{field} is {getattr(cfg.run, field)!r}: the PULSE distillation does not "
                                 "use it (--resume continues a distillation run)")
        layout = getattr(env, "obs_layout", None) or {}
        if self.dcfg.self_obs_key not in layout:
            raise ValueError(f"DistillConfig.self_obs_key {self.dcfg.self_obs_key!r} is not in env.obs_layout "
                             f"{sorted(layout)}")
        for name in ("obs_dim", "act_dim"):
            if int(getattr(teacher, name)) != int(getattr(env, name)):
                raise ValueError(f"teacher field {name!r} is {getattr(teacher, name)}, the env has {getattr(env, name)}")
        # A teacher that acted in another action mapping (the shipped imitator's "residual": targets
        # are offsets of the reference clip) labels in the student's own (ImitationConfig's "phc"
        # by default: absolute targets, which a decoder can act with where no reference exists,
        # as in random generation): the same PD targets, relabelled by the env each step.
        self.teacher_mapping = action_mapping_differs(getattr(teacher, "env_config", None), cfg.env)
        if self.teacher_mapping is not None and not hasattr(env, "relabel_actions"):
            raise ValueError(f"the teacher acts with {self.teacher_mapping}, the env with another action mapping, and "
                             "the env has no relabel_actions")
        # Under torchrun every rank builds the networks from the same seed and takes rank 0's to be
        # sure, then draws from seed + rank (train/distributed.py; a no-op in one process).
        self.rank, self.world_size = distributed.rank(), distributed.world_size()
        self.is_main = self.rank == 0
        torch.manual_seed(cfg.run.seed)
        self.nets = PulseNets(env.obs_dim, env.act_dim, layout[self.dcfg.self_obs_key], cfg.net).to(self.device)
        if self.world_size > 1:
            distributed.broadcast_module_(self.nets)
            torch.manual_seed(cfg.run.seed + self.rank)
        self.params = list(self.nets.parameters())
        self.obs_normalizer = RunningNormalizer(env.obs_dim, device=self.device)
        self.optimizer = torch.optim.Adam(self.params, lr=self.dcfg.learning_rate)
        self.use_bf16 = configure_precision(cfg.run.precision, self.device)
        self.evaluator = evaluator
        # the clips distilled on (the env's), in checkpoints and exports: eval.imitation tells a
        # held-out clip from a trained one by it
        motions = getattr(env, "motions", None)
        names = getattr(motions, "clip_names", None) or getattr(env, "clip_names", None)
        self.trained_clips = sorted(names) if names else None
        self.miner = None
        if cfg.mining.enabled:
            names = getattr(getattr(env, "motions", None), "clip_names", None) or getattr(env, "clip_names", None)
            # only rank 0 evaluates; every rank keeps a miner (rank 0's weights reach all)
            if not cfg.run.eval_every or (self.is_main and evaluator is None) or not names:
                raise ValueError("PulseConfig.mining.enabled needs run.eval_every > 0, a clip evaluator and an env "
                                 "with clip names")
            self.clip_names = list(names)
            self.miner = HardNegativeMiner(len(names), device=self.device, mode=cfg.mining.mode,
                                           uniform_mix=cfg.mining.uniform_mix)
        W, T = env.num_worlds, self.dcfg.horizon
        self.buf_obs = torch.zeros(T, W, env.obs_dim, device=self.device)
        self.buf_teacher = torch.zeros(T, W, env.act_dim, device=self.device)
        self.buf_first = torch.zeros(T, W, dtype=torch.bool, device=self.device)
        self.stats = EpisodeStats(W, self.device)
        self.iteration, self.samples = 0, 0
        self.samples_per_iteration = T * W * self.world_size  # all ranks
        self.iteration_seconds: list[float] = []
        self._save_seconds = 0.0
        self._eval_seconds = 0.0  # the slowest evaluation (and mining round) so far
        self.obs = None
        self.first = torch.ones(W, dtype=torch.bool, device=self.device)  # the next obs starts an episode
        # latent "vq": updates in a row in which no rank's minibatch picked each code (equal on all ranks)
        self.code_idle = (torch.zeros(cfg.net.vq_codebook_size, dtype=torch.int64, device=self.device)
                          if self.nets.latent_form == "vq" else None)

    # -- model
    def _autocast(self):
        return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16, enabled=self.use_bf16)

    def normalize(self, obs):
        return self.obs_normalizer.normalize(obs) if self.dcfg.normalize_obs else obs

    @torch.no_grad()
    def act(self, obs: torch.Tensor) -> torch.Tensor:
        """The student's training action: decoder mean for z sampled from q (the other latent
        forms: their deterministic code)."""
        with self._autocast():
            x = self.normalize(obs)
            if self.nets.latent_form != "vae":
                return self.nets.decode(self.nets.self_part(x), self.nets.latent_mean(x)).float()
            mu, log_var = self.nets.posterior(x)
            z = mu + torch.exp(0.5 * log_var) * torch.randn_like(mu)
            return self.nets.decode(self.nets.self_part(x), z).float()

    @torch.no_grad()
    def act_deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        """z = mu_e (evaluation), or the projected / quantised code."""
        with self._autocast():
            x = self.normalize(obs)
            return self.nets.decode(self.nets.self_part(x), self.nets.latent_mean(x)).float()

    def losses(self, obs: torch.Tensor, teacher: torch.Tensor, first: torch.Tensor, beta: float) -> dict:
        """obs (T, B, obs_dim) raw, teacher (T, B, act), first (T, B): the loss terms of whole
        sequences ("kl" is 0 for the latents without a prior, "vq" 0 for all but "vq")."""
        form = self.nets.latent_form
        with self._autocast():
            x = self.normalize(obs)
            s = self.nets.self_part(x)
            if form == "vae":
                mu_p, lv_p = self.nets.prior(s)
                mu_e, lv_e = self.nets.posterior(x, prior_mu=mu_p)
                z = mu_e + torch.exp(0.5 * lv_e) * torch.randn_like(mu_e)  # reparameterisation
            else:
                mu_e, z = self.nets.encode_point(x)  # mu_e: the encoder output e
            a = self.nets.decode(s, z)
        a, mu_e = a.float(), mu_e.float()
        l_act = action_loss(a, teacher, self.dcfg.action_loss)
        zero = l_act.new_zeros(())
        l_kl = gaussian_kl(mu_e, lv_e.float(), mu_p.float(), lv_p.float()).mean() if form == "vae" else zero
        l_vq, extra = zero, {}
        if form == "vq":
            codebook, commitment = vq_losses(mu_e, self.nets.codebook, self.nets.cfg.vq_partitions)
            l_vq = codebook + self.dcfg.vq_commitment * commitment
            extra["codes"] = quantize(mu_e.detach(), self.nets.codebook.detach(), self.nets.cfg.vq_partitions)[1]
        # the latent the decoder reads is smoothed: mu_e, the projected z of "sphere" (on e the term
        # could only shrink |e|, which the decoder never sees), and e of "vq" (the quantised z has
        # the straight-through gradient only)
        l_regu = latent_regu(z.float() if form == "sphere" else mu_e, first, self.dcfg.regu_form)
        total = l_act + beta * l_kl + l_vq + self.dcfg.alpha * l_regu
        return {"loss": total, "action": l_act, "kl": l_kl, "regu": l_regu, "vq": l_vq, **extra}

    # -- loop pieces
    def collect_rollout(self) -> None:
        obs = self.obs
        with torch.no_grad():
            for t in range(self.dcfg.horizon):
                self.buf_obs[t].copy_(obs)
                self.buf_first[t].copy_(self.first)
                label = self.teacher(obs).to(self.device)  # DAgger: label the visited state
                if self.teacher_mapping is not None:
                    label = self.env.relabel_actions(label, self.teacher_mapping)
                self.buf_teacher[t].copy_(label)
                obs, reward, done, info = self.env.step(self.act(obs))
                ended = done | info["diverged"] if "diverged" in info else done
                self.first = ended.clone()
                self.stats.add(reward, done, info)
        self.obs = obs

    def update(self) -> dict:
        if self.dcfg.normalize_obs:  # statistics frozen during the update; every rank's rollout merged
            self.obs_normalizer.update(self.buf_obs, across_ranks=True)
        beta = self.dcfg.beta(self.samples)
        T, W = self.dcfg.horizon, self.env.num_worlds
        per_mb = max(1, min(W, self.dcfg.minibatch_size // T))  # worlds per minibatch
        sums = {k: torch.zeros((), device=self.device) for k in LOSS_TERMS}
        usage = torch.zeros_like(self.code_idle) if self.code_idle is not None else None
        steps = 0
        for _ in range(self.dcfg.mini_epochs):
            perm = torch.randperm(W, device=self.device)
            for i in range(0, W, per_mb):
                idx = perm[i:i + per_mb]
                terms = self.losses(self.buf_obs[:, idx], self.buf_teacher[:, idx], self.buf_first[:, idx], beta)
                self.optimizer.zero_grad(set_to_none=True)
                terms["loss"].backward()
                distributed.average_gradients_(self.params)  # before clipping: every rank clips the same gradient
                torch.nn.utils.clip_grad_norm_(self.params, self.dcfg.max_grad_norm)
                self.optimizer.step()
                for k in sums:
                    sums[k] += terms[k].detach()
                if usage is not None:
                    usage += torch.bincount(terms["codes"].reshape(-1), minlength=usage.numel())
                steps += 1
        out = {k: v / steps for k, v in sums.items()}
        out["beta"] = torch.tensor(beta)
        if usage is not None:
            out.update(self._restart_dead_codes(usage))
        return out

    @torch.no_grad()
    def _restart_dead_codes(self, usage: torch.Tensor) -> dict:
        """Codebook upkeep of the "vq" latent (the random restarts of SoundStream and Jukebox): a
        code that no rank's minibatch picked in vq_restart_after updates in a row takes the value
        of one part of an encoder output of a random state in rank 0's rollout, and its Adam
        moments restart at zero. usage (K,) counts this update's picks on this rank."""
        distributed.all_reduce_sum_(usage)
        used = (usage > 0).float().mean()
        self.code_idle = (self.code_idle + 1) * (usage == 0)
        if not self.dcfg.vq_restart_after:
            return {"vq_used": used, "vq_restarted": torch.zeros(())}
        dead = (self.code_idle >= self.dcfg.vq_restart_after).nonzero().reshape(-1)  # the same on every rank
        n, book = int(dead.numel()), self.nets.codebook
        if n:
            P = self.nets.cfg.vq_partitions
            fresh = torch.zeros(n, book.shape[1], device=self.device)
            if self.is_main:
                states = self.buf_obs.reshape(-1, self.env.obs_dim)
                pick = torch.randint(0, states.shape[0], (n,), device=self.device)
                part = torch.randint(0, P, (n,), device=self.device)
                with self._autocast():
                    e = self.nets.encoder(self.normalize(states[pick])).float()
                fresh = e.reshape(n, P, -1)[torch.arange(n, device=self.device), part]
            book[dead] = distributed.broadcast_(fresh.contiguous()).to(book.dtype)
            for moment in self.optimizer.state.get(book, {}).values():
                if torch.is_tensor(moment) and moment.shape == book.shape:
                    moment[dead] = 0.0
            self.code_idle[dead] = 0
        return {"vq_used": used, "vq_restarted": torch.tensor(float(n))}

    # -- checkpoints
    def _rng_state(self) -> dict:
        return {"torch_cpu": torch.get_rng_state(),
                **({"torch_cuda": torch.cuda.get_rng_state_all()}
                   if torch.cuda.is_available() and torch.cuda.is_initialized() else {})}

    def rank_state(self) -> dict:
        """This rank's own part of a multi-process checkpoint (rank 0's is in the checkpoint)."""
        state = {"iteration": self.iteration, "world_size": self.world_size, "rank": self.rank,
                 "rng": self._rng_state(), "obs": self.obs.detach().clone() if self.obs is not None else None,
                 "first": self.first.clone(), "episode_return": self.stats.episode_return.clone(),
                 "stats_pending": self.stats.pending_state()}
        if hasattr(self.env, "state_dict"):
            state["env"] = self.env.state_dict()
        return state

    def checkpoint(self) -> dict:
        ckpt = {
            "kind": PULSE_CHECKPOINT_KIND, "version": 1,
            "iteration": self.iteration, "samples": self.samples,
            "world_size": self.world_size,  # the env state, obs and RNG below are rank 0's
            "obs_dim": self.env.obs_dim, "act_dim": self.env.act_dim,
            "nets": self.nets.state_dict(), "net_meta": _net_meta(self.nets),
            "optimizer": self.optimizer.state_dict(),
            "obs_normalizer": self.obs_normalizer.state_dict(), "normalize_obs": self.dcfg.normalize_obs,
            "config": self.cfg.to_dict(), "env_config": _to_plain(getattr(self.cfg, "env", {})),
            "rng": self._rng_state(),
            "obs": self.obs.detach().clone() if self.obs is not None else None,
            "first": self.first.clone(),
            "episode_return": self.stats.episode_return.clone(),
            "stats_pending": self.stats.pending_state(),  # rank 0's sums since the last log line
        }
        if hasattr(self.env, "state_dict"):
            ckpt["env"] = self.env.state_dict()
        if self.miner is not None:
            ckpt["mining"] = self.miner.state_dict()
        if self.code_idle is not None:
            ckpt["vq_code_idle"] = self.code_idle.clone()
        if self.trained_clips is not None:
            ckpt["trained_clips"] = list(self.trained_clips)
        return ckpt

    def save(self) -> pathlib.Path:
        path = self.out_dir / f"ckpt_{self.iteration:06d}.pt"
        if not self.is_main:  # latest.rank<r>.pt: what an exact resume with the same N needs of this rank
            save_atomic(rank_state_path(self.out_dir / "latest.pt", self.rank), self.rank_state())
            return path
        ckpt = self.checkpoint()
        save_atomic(path, ckpt)
        save_atomic(self.out_dir / "latest.pt", ckpt)
        return path

    def load(self, path) -> None:
        ckpt = read_pulse_checkpoint(path, map_location=self.device)
        for key in ("optimizer", "rng", "first", "episode_return"):
            if key not in ckpt:
                raise ValueError(f"{path}: field {key!r} missing: not a resumable distillation checkpoint")
        if ckpt["net_meta"] != _net_meta(self.nets):
            raise ValueError(f"{path}: field 'net_meta' is {ckpt['net_meta']}, this run's networks are "
                             f"{_net_meta(self.nets)}")
        if ("mining" in ckpt) != (self.miner is not None):
            raise ValueError(f"{path}: field 'mining' is {'present' if 'mining' in ckpt else 'missing'} but "
                             f"PulseConfig.mining.enabled is {self.miner is not None}")
        recorded = ckpt.get("env_config") or {}
        mine = _to_plain(getattr(self.cfg, "env", {})) or {}
        changed = [f"{k} is {recorded[k]!r} there, {mine[k]!r} here" for k in ACTION_MAPPING_FIELDS
                   if k in recorded and k in mine and recorded[k] != mine[k]]
        if changed:  # the decoder learned one action mapping: it must go on acting in it
            raise ValueError(f"{path}: field env_config: the run was distilled with another action mapping ("
                             + "; ".join(changed) + "); resume with the checkpoint's (--env.action-mode ...)")
        note_step_layout_change(path, ckpt, self.run_cfg, "pulse")
        if self.is_main:  # e.g. the action loss, whose default became "l2"
            note_config_changes(path, ckpt, "distill", self.dcfg, "pulse")
        self.nets.load_state_dict(ckpt["nets"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.obs_normalizer.load_state_dict(ckpt["obs_normalizer"])
        if self.miner is not None:
            self.miner.load_state_dict(ckpt["mining"])
        if self.code_idle is not None and "vq_code_idle" in ckpt:
            self.code_idle = ckpt["vq_code_idle"].to(self.device)
        self.iteration, self.samples = int(ckpt["iteration"]), int(ckpt["samples"])
        if self.world_size > 1:
            # the networks, optimizer and normalizer above are every rank's; the env state, obs and
            # RNG are per rank: rank 0's in the checkpoint, the others' in latest.rank<r>.pt. With the
            # same N (all files of this iteration) each rank restores its own, exactly; otherwise all
            # ranks start fresh envs, reseeded by the iteration (correct, not bitwise), as the runner.
            state = read_rank_state(path, self.rank, ckpt, self.device)
            if not ranks_restore_together(ckpt, state, self.world_size, self.iteration, self.device):
                if self.is_main:
                    print(f"[pulse] note: {path} is from {ckpt.get('world_size', 1)} process(es) (or a rank's "
                          f"state file is missing); {self.world_size} ranks start fresh envs")
                self.obs = fresh_rank_envs(self.env, self.miner, self.cfg.run.seed + self.rank + 1_000_003 * self.iteration)
                self.first.fill_(True)
                self.stats.episode_return.zero_()
                return
            ckpt = state
        self._restore_rank_state(ckpt, path)

    def _restore_rank_state(self, ckpt: dict, path) -> None:
        """Env state, observation, episode flags and returns, then the RNG (checkpoint or rank file)."""
        if "env" in ckpt and hasattr(self.env, "load_state_dict"):
            try:
                self.env.load_state_dict(ckpt["env"])
            except (RuntimeError, ValueError, KeyError) as e:
                raise ValueError(f"{path}: field 'env' does not fit this run's env (another --num-worlds or "
                                 f"motion set?): {e}") from e
        self.obs = ckpt["obs"].to(self.device) if ckpt.get("obs") is not None else self.env.reset()
        self.first = ckpt["first"].to(self.device)
        self.stats.episode_return.copy_(ckpt["episode_return"].to(self.device))
        if "stats_pending" in ckpt:  # absent in checkpoints written before it was kept
            self.stats.load_pending_state(ckpt["stats_pending"])
        torch.set_rng_state(ckpt["rng"]["torch_cpu"].cpu())  # last: the env restore may draw
        if "torch_cuda" in ckpt["rng"] and torch.cuda.is_available() \
                and len(ckpt["rng"]["torch_cuda"]) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all([s.cpu() for s in ckpt["rng"]["torch_cuda"]])

    # -- logging and the loop
    def _open_logs(self) -> None:
        if not self.is_main:
            return
        self.out_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.out_dir / "config.json", json.dumps(self.cfg.to_dict(), indent=2) + "\n")
        atomic_write_text(self.out_dir / "git.txt", git_revision() + "\n")

    _STOP_REASONS = (None, "max_iterations", "max_samples", "time_limit")

    def _stop_reason(self) -> str | None:
        reason = local_stop_reason(self.run_cfg, self.iteration, self.samples, self.iteration_seconds,
                                   self.start_time, self._save_seconds,
                                   eval_due_seconds(self.run_cfg, self.iteration, self._eval_seconds))
        if self.world_size > 1:  # the ranks' clocks differ: all stop together when any one would
            code = torch.tensor([self._STOP_REASONS.index(reason)], dtype=torch.int64, device=self.device)
            reason = self._STOP_REASONS[int(distributed.all_reduce_max_(code).item())]
        return reason

    def _mine(self, failed: torch.Tensor | None) -> dict:
        """One mining round after an evaluation (rank 0's failures; all ranks get its weights)."""
        return mining_round(self.miner, failed, self.env, self.clip_names, self.device)

    def _sync(self):
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def learn(self) -> dict:
        run = self.run_cfg
        latest = self.out_dir / "latest.pt"
        if run.resume:
            if not latest.exists():
                raise ValueError(f"{latest}: no checkpoint to resume from")
            self.env.reset()
            self.load(latest)
            if self.is_main:
                print(f"[pulse] resumed from {latest} at iteration {self.iteration}, {self.samples} samples")
                resume_metrics_log(self.out_dir, self.iteration, "pulse")
        else:
            if self.miner is not None:
                self.env.set_clip_weights(self.miner.weights().to(torch.float32))
            self.obs = self.env.reset()
            self.first.fill_(True)
        self._open_logs()
        record: dict = {}
        last_time, last_samples = time.perf_counter(), self.samples
        stop = self._stop_reason()
        while stop is None:
            t0 = time.perf_counter()
            self.collect_rollout()
            self._sync()
            t1 = time.perf_counter()
            losses = self.update()
            self._sync()
            t2 = time.perf_counter()
            self.iteration += 1
            self.samples += self.samples_per_iteration
            self.iteration_seconds.append(t2 - t0)
            extra = {}
            # the same on every rank (collectives follow); rank 0 alone holds an evaluator
            eval_now = bool(run.eval_every) and self.iteration % run.eval_every == 0
            result = None
            t_eval = time.perf_counter()
            if eval_now and self.evaluator is not None:
                result = self.evaluator(self.act_deterministic)
                extra = {f"eval/{k}": v for k, v in result.items() if isinstance(v, (int, float))}
            if eval_now and self.miner is not None:
                extra.update(self._mine(result["failed"] if self.is_main else None))
            if eval_now:
                self._eval_seconds = max(self._eval_seconds, time.perf_counter() - t_eval)
            stop = self._stop_reason()
            if self.iteration % run.log_every == 0 or stop is not None or eval_now:
                now = time.perf_counter()
                stacked = torch.stack([losses[k].float().to(self.device) for k in LOSS_TERMS])
                values = (distributed.all_reduce_sum_(stacked) / self.world_size).cpu().tolist()  # mean over ranks
                record = {"iteration": self.iteration, "samples": self.samples,
                          "samples_per_s": (self.samples - last_samples) / (now - last_time),
                          "rollout_s": t1 - t0, "update_s": t2 - t1, "wall_s": time.monotonic() - self.start_time,
                          "beta": float(losses["beta"]),
                          **{k: float(losses[k]) for k in ("vq_used", "vq_restarted") if k in losses},
                          **{f"loss/{k}": v for k, v in zip(LOSS_TERMS, values)},
                          **self.stats.read(), **extra}
                if self.is_main:
                    append_jsonl(self.out_dir / "metrics.jsonl", record)
                    print(f"it {self.iteration:6d} | samples {self.samples:.3e} | {record['samples_per_s']:9.0f} "
                          f"samples/s | action {record['loss/action']:.5f} | kl {record['loss/kl']:.4f} | regu "
                          f"{record['loss/regu']:.5f} | beta {record['beta']:.4g} | ep len "
                          f"{record['mean_episode_length']:.1f}", flush=True)
                self.stats.clear()
                last_time, last_samples = time.perf_counter(), self.samples
            if run.checkpoint_every and self.iteration % run.checkpoint_every == 0:
                ts = time.perf_counter()
                self.save()
                self._save_seconds = max(self._save_seconds, time.perf_counter() - ts)
                stop = self._stop_reason()
        if not (run.checkpoint_every and self.iteration % run.checkpoint_every == 0 and self.iteration_seconds):
            self.save()
        if self.is_main:
            print(f"[pulse] stopped ({stop}) at iteration {self.iteration}, {self.samples} samples")
        return {**record, "stop_reason": stop}


# ---------------------------------------------------------------------------- CLI
@dataclasses.dataclass
class DistillArgs:
    teacher: str  # frozen imitator: exported .safetensors (PPO actor or PHC+) or a training checkpoint
    motions: str  # motion-cache .npz path
    split: str = "train"  # clips distilled on: "train" (the cache's training split) or "all"
    run: Annotated[RunConfig, tyro.conf.OmitArgPrefixes] = dataclasses.field(
        default_factory=lambda: RunConfig(out="runs/pulse"))
    net: PulseNetConfig = dataclasses.field(default_factory=PulseNetConfig)
    distill: DistillConfig = dataclasses.field(default_factory=DistillConfig)
    env: ImitationConfig = dataclasses.field(default_factory=ImitationConfig)
    mining: MiningConfig = dataclasses.field(default_factory=MiningConfig)
    export: str | None = None  # after training, write the PULSE model (.safetensors) here
    export_fp32: bool = False  # the export's networks in float32 instead of bf16
    # > 0: the export in files of at most this many MB (10^6 bytes; a first file and its shards
    # beside it, for limits such as the 20 MB a file of checkpoints/); 0: one file
    export_max_file_mb: float = 0.0

    def config(self) -> PulseConfig:
        return PulseConfig(teacher=self.teacher, motions=self.motions, split=self.split, net=self.net,
                           distill=self.distill, run=self.run, env=self.env, mining=self.mining)


def train(cfg: PulseConfig, export: str | None = None, export_dtype=torch.bfloat16,
          start_time: float | None = None, given: set[str] | None = None, export_max_file_bytes: int = 0) -> dict:
    """Distil (or resume); ``given``: the command line's flags (train.cli.given_flags): the env
    fields it does not set are the teacher's."""
    from train.imitate import inherit_env_contract, join_ranks, make_rank_env
    from train.cli import given_env_fields
    from train.policy import TEACHER_ENV_FIELDS, adopt_teacher_env, check_teacher_env, load_teacher

    if not cfg.teacher:
        raise ValueError("PulseConfig.teacher: no teacher policy file given (--teacher)")
    cfg, rank = join_ranks(cfg)  # under torchrun: this rank's device
    try:
        # a resumed run keeps its checkpoint's env (its action mapping above all: the student's own,
        # not the teacher's) and --num-worlds where the command line does not set them
        cfg = inherit_env_contract(cfg, rank, given, who="pulse")
        teacher = load_teacher(cfg.teacher, cfg.run.device)
        # its labels mean something only in the physics and observations it was trained with: the
        # student's env takes the teacher's settings it left at their defaults, and must agree on
        # the rest. The action mapping is the student's own (PulseDistiller relabels).
        env_cfg, adopted = adopt_teacher_env(getattr(teacher, "env_config", None), cfg.env,
                                             given_env_fields(given, TEACHER_ENV_FIELDS), fields=TEACHER_ENV_FIELDS)
        if adopted:
            cfg = dataclasses.replace(cfg, env=env_cfg)
            if rank == 0:
                print("[pulse] the student's env takes the teacher's " + ", ".join(
                    f"{k} = {getattr(env_cfg, k)!r}" for k in adopted) + f" ({cfg.teacher})")
        check_teacher_env(cfg.teacher, getattr(teacher, "env_config", None), cfg.env, fields=TEACHER_ENV_FIELDS)
        mapping = action_mapping_differs(getattr(teacher, "env_config", None), cfg.env)
        if mapping is not None and rank == 0:
            print(f"[pulse] the teacher acts in action mode {mapping['action_mode']!r}, the student in "
                  f"{cfg.env.action_mode!r}: the teacher's actions are relabelled to the same PD targets")
        env, evaluator = make_rank_env(cfg, rank)
        distiller = PulseDistiller(env, teacher, cfg, start_time=start_time, evaluator=evaluator)
        record = distiller.learn()
        if export and rank == 0:
            path = export_pulse(distiller.out_dir / "latest.pt", export, dtype=export_dtype,
                                max_file_bytes=export_max_file_bytes)
            print(f"[pulse] wrote {path}")
    finally:
        distributed.shutdown()
    return record


def main(argv: list[str] | None = None) -> None:
    start_time = time.monotonic()
    args = tyro.cli(DistillArgs, args=argv, description=__doc__)
    from train.cli import given_flags

    if not 0 <= args.export_max_file_mb < float("inf"):  # NaN fails too
        raise SystemExit(f"--export-max-file-mb must be a number >= 0 (0: one file), got {args.export_max_file_mb}")
    train(args.config(), export=args.export, export_dtype=torch.float32 if args.export_fp32 else torch.bfloat16,
          start_time=start_time, given=given_flags(argv), export_max_file_bytes=int(args.export_max_file_mb * 1e6))


if __name__ == "__main__":
    import sys

    from train.cli import run_main

    sys.exit(run_main(main))
