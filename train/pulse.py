"""PULSE (arXiv 2310.04582): a latent space of motion distilled from an imitator.

    encoder  q(z | s_p, s_g) = N(mu_e, sigma_e)    (normalized self + goal obs)
    prior    p(z | s_p)      = N(mu_p, sigma_p)    (normalized self obs)
    decoder  a = D(s_p, z)                          (action mean)

Losses (train/distill_pulse.py): L = L_action + beta KL(q || p) + alpha L_regu.

The latent form is ``PulseNetConfig.latent`` (seed C.3 compares the three):

* "vae" (PULSE): the Gaussian posterior and the learned conditional prior above;
* "sphere" (as ASE): z = e / ||e|| for the encoder output e, no prior, no KL; random samples
  are uniform on the sphere;
* "vq" (product quantisation, as the seed's NCP-like variant): e is cut into
  ``vq_partitions`` parts, each replaced by its nearest entry of one shared codebook of
  ``vq_codebook_size`` vectors (straight-through gradient; codebook and commitment losses of
  VQ-VAE replace the KL); random samples draw each part's code uniformly.

Export / load:

    export_pulse("runs/pulse/latest.pt", "pulse.safetensors")   # bf16 nets + f32 normalizer
    model = load_pulse("pulse.safetensors", device)              # frozen
    mu_e, log_var_e = model.encode(obs)          # obs: raw self + goal obs
    actions = model.decode(self_obs, z)          # self_obs: raw self obs
    mu_p, log_var_p = model.prior(self_obs)
    actions = model.sample_action(self_obs, generator, noise_scale=1.0)   # z ~ N(mu_p, (s sigma_p)^2)
    actions = model(obs)                         # deterministic: decode(self, mu_e), for evaluation

A safetensors export holds "encoder.<name>", "prior.<name>", "decoder.<name>", the observation
normalizer "obs_mean" / "obs_var" (float32, over the whole obs) and one metadata entry "pulse":
a JSON object with kind "pulse", obs_dim, act_dim, self_start, self_stop, latent_dim,
encoder_hidden, prior_hidden, decoder_hidden, activation, encoder_residual, log_var_min,
log_var_max, normalize_obs, obs_eps, obs_clip, env_config, samples, iteration and, where the
run recorded them, trained_clips / trained_clips_partial.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib

import torch
from torch import nn

from train.networks import mlp
from train.policy import (check_env_config, check_finite, load_checked_checkpoint, read_safetensors_with_meta,
                          write_safetensors)

PULSE_KIND = "pulse"
PULSE_CHECKPOINT_KIND = "warp-humanoid-pulse-checkpoint"
LATENT_FORMS = ("vae", "sphere", "vq")
# the actor_kind of a PPO training checkpoint whose actor is PULSE's networks (train/pulse_scratch.py)
BOTTLENECK_ACTOR_KIND = "pulse-bottleneck"


@dataclasses.dataclass
class PulseNetConfig:
    latent_dim: int = 32
    # encoder and prior as PULSE:phc/learning/amp_network_z_builder.py (facts.md 7.1)
    encoder_hidden: tuple[int, ...] = (1536, 1024, 512)
    prior_hidden: tuple[int, ...] = (1536, 1024, 512)
    # the paper's 6-layer SiLU MLP (PHC+'s primitive); the PULSE code's is (3096, 2048, 1024)
    decoder_hidden: tuple[int, ...] = (2048, 1536, 1024, 1024, 512, 512)
    activation: str = "silu"
    # False (the PULSE code, facts.md 7.1 / table row 10): mu_e is absolute, the prior enters
    # only through the KL. True: mu_e is an offset, z ~ N(mu_p + mu_e, sigma_e).
    encoder_residual: bool = False
    # the code clamps both log-variances to [-5, 2]
    log_var_min: float = -5.0
    log_var_max: float = 2.0
    # "vae" (PULSE), "sphere" (unit-normalised, as ASE) or "vq" (product-quantised); the seed's
    # C.3 variants are latent_dim 32 "sphere" and latent_dim 64 "vq" with 8 parts, 64 codes
    latent: str = "vae"
    vq_partitions: int = 8
    vq_codebook_size: int = 64

    def __post_init__(self):
        if self.latent_dim < 1:
            raise ValueError(f"PulseNetConfig.latent_dim must be >= 1, got {self.latent_dim}")
        if self.latent not in LATENT_FORMS:
            raise ValueError(f"PulseNetConfig.latent must be one of {LATENT_FORMS}, got {self.latent!r}")
        if self.latent == "vq":
            if self.vq_partitions < 1 or self.latent_dim % self.vq_partitions:
                raise ValueError(f"PulseNetConfig.vq_partitions ({self.vq_partitions}) must divide latent_dim "
                                 f"({self.latent_dim})")
            if self.vq_codebook_size < 2:
                raise ValueError(f"PulseNetConfig.vq_codebook_size must be >= 2, got {self.vq_codebook_size}")
        if self.encoder_residual and self.latent != "vae":
            raise ValueError(f"PulseNetConfig.encoder_residual needs the prior of latent 'vae', not {self.latent!r}")
        if self.activation not in ("silu", "relu"):
            raise ValueError(f"PulseNetConfig.activation must be 'silu' or 'relu', got {self.activation!r}")
        if not self.log_var_min < self.log_var_max:
            raise ValueError(f"PulseNetConfig: need log_var_min < log_var_max, got {self.log_var_min}, {self.log_var_max}")
        for name in ("encoder_hidden", "prior_hidden", "decoder_hidden"):
            setattr(self, name, tuple(int(h) for h in getattr(self, name)))


class GaussianHead(nn.Module):
    """MLP -> (mu, log_var), each (B, latent); log_var clamped."""

    def __init__(self, in_dim: int, hidden: tuple[int, ...], latent: int, activation: str,
                 log_var_min: float, log_var_max: float):
        super().__init__()
        self.net = mlp(in_dim, hidden, 2 * latent, activation)
        self.latent, self.log_var_min, self.log_var_max = latent, log_var_min, log_var_max

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, log_var = self.net(x).split(self.latent, dim=-1)
        return mu, log_var.clamp(self.log_var_min, self.log_var_max)


class PointHead(nn.Module):
    """MLP -> e (B, latent): the encoder of the "sphere" and "vq" latents."""

    def __init__(self, in_dim: int, hidden: tuple[int, ...], latent: int, activation: str):
        super().__init__()
        self.net = mlp(in_dim, hidden, latent, activation)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def quantize(e: torch.Tensor, codebook: torch.Tensor, partitions: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Product quantisation: e (..., L) cut into ``partitions`` parts of L / partitions, each
    replaced by its nearest (L2) row of codebook (K, L / partitions); ties go to the lower index.
    Returns (e_q with e's shape, codes (..., partitions) int64). No gradient flows to e.
    The distances are float32 whatever the autocast, so that a bf16 run picks the same codes."""
    parts = e.float().reshape(*e.shape[:-1], partitions, -1)
    with torch.autocast(device_type=e.device.type, enabled=False):
        # ||p||^2 - 2 p.c + ||c||^2: (..., P, K) without a (..., P, K, D) difference tensor
        book = codebook.float()
        d2 = parts.pow(2).sum(-1, keepdim=True) - 2.0 * parts @ book.T + book.pow(2).sum(-1)
    codes = d2.argmin(-1)
    return codebook[codes].reshape(e.shape), codes


def sphere_project(e: torch.Tensor) -> torch.Tensor:
    """e / ||e|| over the last dim (a zero vector stays finite)."""
    return e / e.norm(dim=-1, keepdim=True).clamp_min(1e-8)


class PulseNets(nn.Module):
    """Encoder, prior (latent "vae" only) and decoder on *normalized* observations."""

    def __init__(self, obs_dim: int, act_dim: int, self_slice: slice, cfg: PulseNetConfig):
        super().__init__()
        start, stop = self_slice.start or 0, self_slice.stop
        if not 0 <= start < stop <= obs_dim:
            raise ValueError(f"PulseNets: self obs slice {start}:{stop} is not inside the {obs_dim}-D obs")
        self.obs_dim, self.act_dim, self.cfg = obs_dim, act_dim, cfg
        self.self_start, self.self_stop = start, stop
        self.self_dim = stop - start
        L = cfg.latent_dim
        self.latent_form = cfg.latent
        if cfg.latent == "vae":
            self.encoder = GaussianHead(obs_dim, cfg.encoder_hidden, L, cfg.activation, cfg.log_var_min,
                                        cfg.log_var_max)
            self.prior = GaussianHead(self.self_dim, cfg.prior_hidden, L, cfg.activation, cfg.log_var_min,
                                      cfg.log_var_max)
        else:
            self.encoder = PointHead(obs_dim, cfg.encoder_hidden, L, cfg.activation)
            self.prior = None
        if cfg.latent == "vq":
            # VQ-VAE's initialisation, uniform in +-1/K
            k = cfg.vq_codebook_size
            self.codebook = nn.Parameter(torch.empty(k, L // cfg.vq_partitions).uniform_(-1.0 / k, 1.0 / k))
        self.decoder = mlp(self.self_dim + L, cfg.decoder_hidden, act_dim, cfg.activation)

    def self_part(self, obs: torch.Tensor) -> torch.Tensor:
        return obs[..., self.self_start:self.self_stop]

    def posterior(self, obs_n: torch.Tensor, prior_mu: torch.Tensor | None = None):
        """(mu_e, log_var_e) of q; with the residual form mu_e includes the prior mean. Latent
        "vae" only (the others have ``encode_point``)."""
        if self.latent_form != "vae":
            raise ValueError(f"PulseNets.posterior: latent {self.latent_form!r} has no Gaussian posterior")
        mu, log_var = self.encoder(obs_n)
        if self.cfg.encoder_residual:
            if prior_mu is None:
                prior_mu = self.prior(self.self_part(obs_n))[0]
            mu = mu + prior_mu
        return mu, log_var

    def encode_point(self, obs_n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Latents "sphere" and "vq": (e, z) with e the encoder output and z the latent the
        decoder reads (e projected on the sphere; e quantised, with the straight-through gradient)."""
        e = self.encoder(obs_n)
        if self.latent_form == "sphere":
            return e, sphere_project(e)
        if self.latent_form == "vq":
            e_q, _ = quantize(e.float(), self.codebook, self.cfg.vq_partitions)
            return e, e + (e_q.to(e.dtype) - e).detach()
        raise ValueError("PulseNets.encode_point: latent 'vae' has a Gaussian posterior (posterior())")

    def latent_mean(self, obs_n: torch.Tensor) -> torch.Tensor:
        """The deterministic latent of evaluation: mu_e ("vae"), or encode_point's z."""
        if self.latent_form == "vae":
            return self.posterior(obs_n)[0]
        return self.encode_point(obs_n)[1]

    def sample_prior_latent(self, self_n: torch.Tensor, generator: torch.Generator | None = None,
                            noise_scale: float = 1.0) -> torch.Tensor:
        """Random generation's z for normalized self obs (B, self_dim): mu_p + s sigma_p eps
        ("vae"); uniform on the sphere ("sphere"; s is not used); a uniform code per part ("vq")."""
        batch, L = self_n.shape[:-1], self.cfg.latent_dim
        if self.latent_form == "vae":
            mu, log_var = self.prior(self_n)
            eps = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
            return mu + noise_scale * torch.exp(0.5 * log_var) * eps
        if self.latent_form == "sphere":
            return sphere_project(torch.randn(*batch, L, generator=generator, device=self_n.device))
        codes = torch.randint(0, self.cfg.vq_codebook_size, (*batch, self.cfg.vq_partitions), generator=generator,
                              device=self_n.device)
        return self.codebook[codes].reshape(*batch, L)

    def decode(self, self_n: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return self.decoder(torch.cat([self_n, z.to(self_n.dtype)], dim=-1))


# ---------------------------------------------------------------------------- losses
def gaussian_kl(mu_q, log_var_q, mu_p, log_var_p) -> torch.Tensor:
    """KL(N(mu_q, var_q) || N(mu_p, var_p)) of diagonal Gaussians, summed over the last dim: (B,)."""
    return 0.5 * (log_var_p - log_var_q + (log_var_q.exp() + (mu_q - mu_p) ** 2) / log_var_p.exp() - 1.0).sum(-1)


def vq_losses(e: torch.Tensor, codebook: torch.Tensor, partitions: int) -> tuple[torch.Tensor, torch.Tensor]:
    """VQ-VAE's (codebook, commitment) losses, each the batch mean of a squared L2 norm over the
    latent: ||sg(e) - e_q||^2 moves the codes, ||e - sg(e_q)||^2 the encoder."""
    e = e.float()
    e_q, _ = quantize(e.detach(), codebook, partitions)
    return (e.detach() - e_q).pow(2).sum(-1).mean(), (e - e_q.detach()).pow(2).sum(-1).mean()


def annealed_beta(samples: int, start: float, end: float, anneal_start: int, anneal_end: int) -> float:
    """start until anneal_start samples, linear to end at anneal_end, then constant."""
    if samples <= anneal_start:
        return start
    if samples >= anneal_end:
        return end
    return start + (samples - anneal_start) / (anneal_end - anneal_start) * (end - start)


def action_loss(student: torch.Tensor, teacher: torch.Tensor, form: str) -> torch.Tensor:
    """Batch mean of "squared_l2" ||a - a*||^2 (paper), "l2" ||a - a*|| (PULSE code) or "mse" (per-dim mean)."""
    diff = student - teacher
    if form == "squared_l2":
        return (diff**2).sum(-1).mean()
    if form == "l2":
        return diff.norm(dim=-1).mean()
    if form == "mse":
        return (diff**2).mean()
    raise ValueError(f"action_loss: unknown form {form!r}")


def latent_regu(mu: torch.Tensor, first: torch.Tensor, form: str = "paper") -> torch.Tensor:
    """Smoothness of consecutive posterior means. mu (T, B, L) in time order, first (T, B) bool:
    step t starts an episode (no pair (t-1, t) across the boundary).
    "paper": mean over valid pairs of ||mu_t - mu_{t-1}||^2.
    "code" (PULSE code, _optimize_kin): ||mu_t - 0.99 mu_{t-1}||, zero for pairs whose step t is an
    episode's first or second step, averaged over all T - 1 pairs of each sequence (the code zeroes
    the masked errors and takes the mean)."""
    if mu.shape[0] < 2:
        return mu.sum() * 0.0
    valid = ~first[1:]
    if form == "paper":
        term = ((mu[1:] - mu[:-1]) ** 2).sum(-1)
    elif form == "code":
        term = (mu[1:] - 0.99 * mu[:-1]).norm(dim=-1)
        valid = valid & ~first[:-1]  # also not the episode's second step
    else:
        raise ValueError(f"latent_regu: unknown form {form!r}")
    w = valid.to(term.dtype)
    if form == "code":
        return (term * w).mean()
    return (term * w).sum() / w.sum().clamp_min(1.0)


# ---------------------------------------------------------------------------- export / load
def _net_meta(nets: PulseNets) -> dict:
    c = nets.cfg
    return {"obs_dim": nets.obs_dim, "act_dim": nets.act_dim, "self_start": nets.self_start,
            "self_stop": nets.self_stop, "latent_dim": c.latent_dim, "encoder_hidden": list(c.encoder_hidden),
            "prior_hidden": list(c.prior_hidden), "decoder_hidden": list(c.decoder_hidden),
            "activation": c.activation, "encoder_residual": c.encoder_residual,
            "log_var_min": c.log_var_min, "log_var_max": c.log_var_max, "latent": c.latent,
            "vq_partitions": c.vq_partitions, "vq_codebook_size": c.vq_codebook_size}


def _nets_from_meta(path, meta: dict) -> PulseNets:
    keys = ("obs_dim", "act_dim", "self_start", "self_stop", "latent_dim", "encoder_hidden", "prior_hidden",
            "decoder_hidden", "activation", "encoder_residual", "log_var_min", "log_var_max")
    for key in keys:
        if key not in meta:
            raise ValueError(f"{path}: metadata field {key!r} missing")
    try:
        cfg = PulseNetConfig(latent_dim=int(meta["latent_dim"]), encoder_hidden=tuple(meta["encoder_hidden"]),
                             prior_hidden=tuple(meta["prior_hidden"]), decoder_hidden=tuple(meta["decoder_hidden"]),
                             activation=meta["activation"], encoder_residual=bool(meta["encoder_residual"]),
                             log_var_min=float(meta["log_var_min"]), log_var_max=float(meta["log_var_max"]),
                             # files written before the latent forms hold a "vae"
                             latent=str(meta.get("latent", "vae")),
                             vq_partitions=int(meta.get("vq_partitions", 8)),
                             vq_codebook_size=int(meta.get("vq_codebook_size", 64)))
        return PulseNets(int(meta["obs_dim"]), int(meta["act_dim"]),
                         slice(int(meta["self_start"]), int(meta["self_stop"])), cfg)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: PULSE metadata is invalid ({e})") from e


def read_pulse_checkpoint(path, map_location="cpu") -> dict:
    """A distillation checkpoint, or a PPO training checkpoint of PULSE's networks
    (train/pulse_scratch.py) presented with the same fields (nets, net_meta, obs_normalizer,
    normalize_obs, iteration, samples, env_config)."""
    from train.runner import CHECKPOINT_KIND

    ckpt = load_checked_checkpoint(path, (PULSE_CHECKPOINT_KIND, CHECKPOINT_KIND), ("iteration", "samples"),
                                   "PULSE checkpoint", map_location)
    if ckpt["kind"] == CHECKPOINT_KIND:
        if ckpt.get("actor_kind") != BOTTLENECK_ACTOR_KIND:
            raise ValueError(f"{path}: field 'actor_kind' is {ckpt.get('actor_kind', 'mlp')!r}, expected "
                             f"{BOTTLENECK_ACTOR_KIND!r}: a training checkpoint of another policy, not PULSE's")
        for key in ("ppo", "net_meta", "ppo_config"):
            if key not in ckpt:
                raise ValueError(f"{path}: field {key!r} missing")
        ppo = ckpt["ppo"]
        for key in ("actor", "obs_normalizer"):
            if key not in ppo:
                raise ValueError(f"{path}: field 'ppo.{key}' missing")
        prefix = "nets."
        ckpt = {**ckpt, "nets": {k[len(prefix):]: v for k, v in ppo["actor"].items() if k.startswith(prefix)},
                "obs_normalizer": ppo["obs_normalizer"],
                "normalize_obs": bool(ckpt["ppo_config"].get("normalize_obs", True))}
    for key in ("nets", "net_meta", "obs_normalizer", "normalize_obs"):
        if key not in ckpt:
            raise ValueError(f"{path}: field {key!r} missing")
    norm = ckpt["obs_normalizer"]
    for key in ("mean", "var"):
        if not isinstance(norm, dict) or not torch.is_tensor(norm.get(key)):
            raise ValueError(f"{path}: field 'obs_normalizer.{key}' missing or not a tensor")
    return ckpt


def _checkpoint_meta(ckpt: dict) -> dict:
    """An export's metadata from a read_pulse_checkpoint dict (the training record included)."""
    meta = {"kind": PULSE_KIND, **ckpt["net_meta"], "normalize_obs": bool(ckpt["normalize_obs"]),
            "obs_eps": 1e-5, "obs_clip": 5.0, "env_config": ckpt.get("env_config") or {},
            "samples": int(ckpt["samples"]), "iteration": int(ckpt["iteration"])}
    if "trained_clips" in ckpt:  # eval.imitation tells trained from held-out clips by it
        meta["trained_clips"] = list(ckpt["trained_clips"])
        meta["trained_clips_partial"] = bool(ckpt.get("trained_clips_partial", False))
    return meta


def export_pulse(checkpoint_path, out_path, dtype: torch.dtype = torch.bfloat16,
                 max_file_bytes: int = 0) -> pathlib.Path:
    """Write encoder, prior, decoder (in dtype) and the f32 normalizer of a distillation
    checkpoint as safetensors, atomically; max_file_bytes > 0: in files of at most that size
    (train.policy.write_safetensors' shards; load_pulse takes the first)."""
    ckpt = read_pulse_checkpoint(checkpoint_path)
    nets = _nets_from_meta(checkpoint_path, ckpt["net_meta"])
    _load_nets(checkpoint_path, nets, ckpt["nets"])  # validates names and shapes
    tensors = {k: v.detach().to(dtype).contiguous() for k, v in nets.state_dict().items()}
    norm = ckpt["obs_normalizer"]
    tensors["obs_mean"] = norm["mean"].to(torch.float32).contiguous()
    tensors["obs_var"] = norm["var"].to(torch.float32).contiguous()
    meta = _checkpoint_meta(ckpt)
    return write_safetensors(out_path, tensors, {"pulse": json.dumps(meta)}, max_file_bytes=max_file_bytes)


def _load_nets(path, nets: PulseNets, state: dict) -> None:
    expected = nets.state_dict()
    for name, t in expected.items():
        if name not in state:
            raise ValueError(f"{path}: field {name!r} missing")
        if tuple(state[name].shape) != tuple(t.shape):
            raise ValueError(f"{path}: field {name!r} has shape {tuple(state[name].shape)}, expected {tuple(t.shape)}")
        check_finite(path, name, state[name])
    extra = sorted(set(state) - set(expected))
    if extra:
        raise ValueError(f"{path}: unexpected fields {extra}")
    nets.load_state_dict({k: v.float() for k, v in state.items()})


class PulseModel:
    """A frozen PULSE model on raw observations (normalized inside); float32 outputs."""

    def __init__(self, nets: PulseNets, obs_mean: torch.Tensor, obs_var: torch.Tensor, meta: dict, device="cpu"):
        self.device = torch.device(device)
        self.nets = nets.float().to(self.device).eval()
        for p in self.nets.parameters():
            p.requires_grad_(False)
        self.meta = meta
        self.obs_dim, self.act_dim, self.latent_dim = nets.obs_dim, nets.act_dim, nets.cfg.latent_dim
        self.self_dim = nets.self_dim
        self.env_config = dict(meta.get("env_config") or {})
        self.normalize_obs = bool(meta.get("normalize_obs", True))
        eps, self.obs_clip = float(meta.get("obs_eps", 1e-5)), float(meta.get("obs_clip", 5.0))
        self.obs_mean = obs_mean.to(self.device, torch.float32)
        self.obs_std = torch.sqrt(obs_var.to(self.device, torch.float64) + eps).to(torch.float32)
        s = slice(nets.self_start, nets.self_stop)
        self.self_mean, self.self_std = self.obs_mean[s], self.obs_std[s]

    def _norm(self, x, mean, std, dim, what):
        if x.shape[-1] != dim:
            raise ValueError(f"PulseModel: {what} has {x.shape[-1]} features, the model expects {dim}")
        x = x.to(self.device, torch.float32)
        if self.normalize_obs:
            x = ((x - mean) / std).clamp(-self.obs_clip, self.obs_clip)
        return x

    @torch.no_grad()
    def encode(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mu_e, log_var_e) of q(z | self, goal) for raw obs (B, obs_dim); latent "vae" only
        (``latent(obs)`` is the z of any form)."""
        return self.nets.posterior(self._norm(obs, self.obs_mean, self.obs_std, self.obs_dim, "obs"))

    @torch.no_grad()
    def latent(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic z the imitator decodes: mu_e, or the projected / quantised code."""
        return self.nets.latent_mean(self._norm(obs, self.obs_mean, self.obs_std, self.obs_dim, "obs"))

    @torch.no_grad()
    def prior(self, self_obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mu_p, log_var_p) for raw self obs (B, self_dim); latent "vae" only."""
        if self.nets.prior is None:
            raise ValueError(f"PulseModel.prior: latent {self.nets.latent_form!r} has no learned prior")
        return self.nets.prior(self._norm(self_obs, self.self_mean, self.self_std, self.self_dim, "self_obs"))

    @torch.no_grad()
    def decode(self, self_obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        if z.shape[-1] != self.latent_dim:
            raise ValueError(f"PulseModel: z has {z.shape[-1]} features, the latent has {self.latent_dim}")
        s = self._norm(self_obs, self.self_mean, self.self_std, self.self_dim, "self_obs")
        return self.nets.decode(s, z.to(self.device, torch.float32)).float()

    @torch.no_grad()
    def decode_prior_residual(self, self_obs: torch.Tensor, residual: torch.Tensor) -> torch.Tensor:
        """D(s, mu_p(s) + residual) for raw self obs (B, self_dim): the downstream tasks' action
        (train/pulse_tasks.py); latent "vae" only."""
        if self.nets.prior is None:
            raise ValueError(f"PulseModel: latent {self.nets.latent_form!r} has no learned prior")
        s = self._norm(self_obs, self.self_mean, self.self_std, self.self_dim, "self_obs")
        mu_p, _ = self.nets.prior(s)
        return self.nets.decode(s, mu_p + residual.to(self.device, mu_p.dtype)).float()

    @torch.no_grad()
    def sample_action(self, self_obs: torch.Tensor, generator: torch.Generator | None = None,
                      noise_scale: float = 1.0) -> torch.Tensor:
        """Random generation, a = D(self, z): z = mu_p + noise_scale * sigma_p * eps ("vae"),
        uniform on the sphere ("sphere"), a uniform code per part ("vq")."""
        s = self._norm(self_obs, self.self_mean, self.self_std, self.self_dim, "self_obs")
        z = self.nets.sample_prior_latent(s, generator, noise_scale)
        return self.nets.decode(s, z.to(torch.float32)).float()

    @torch.no_grad()
    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic imitator: a = D(self, z) with z = mu_e (evaluation), or the
        projected / quantised code."""
        return self.decode(obs[..., self.nets.self_start:self.nets.self_stop], self.latent(obs))


def is_pulse_file(path: str | os.PathLike) -> bool:
    """Whether path is a PULSE export (its safetensors metadata has a "pulse" entry), a
    distillation checkpoint (kind PULSE_CHECKPOINT_KIND) or a PPO checkpoint of PULSE's networks
    (actor_kind BOTTLENECK_ACTOR_KIND); False for anything else or unreadable."""
    path = pathlib.Path(path)
    if not path.is_file():
        return False
    try:
        if path.suffix == ".safetensors":
            from safetensors import safe_open

            with safe_open(str(path), framework="pt") as f:
                return "pulse" in (f.metadata() or {})
        from train.runner import CHECKPOINT_KIND

        ckpt = torch.load(path, map_location="cpu", weights_only=True, mmap=True)  # mmap: reads the kind only
        if not isinstance(ckpt, dict):
            return False
        return ckpt.get("kind") == PULSE_CHECKPOINT_KIND or (
            ckpt.get("kind") == CHECKPOINT_KIND and ckpt.get("actor_kind") == BOTTLENECK_ACTOR_KIND)
    except Exception:  # noqa: BLE001 - not ours to diagnose: the policy loader names the problem
        return False


def load_pulse(path: str | os.PathLike, device="cpu") -> PulseModel:
    """A frozen PulseModel from an export (.safetensors) or a distillation checkpoint (.pt)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such PULSE file")
    if path.suffix == ".safetensors":
        if not is_pulse_file(path):  # e.g. an imitator's policy file: say what it is
            try:
                other = read_safetensors_with_meta(path, "policy")[0].get("kind")
            except ValueError:
                other = None
            if other is not None:
                raise ValueError(f"{path}: not a PULSE model but a {other!r} policy (metadata field 'pulse' "
                                 "missing); eval.imitation evaluates it, eval.generate needs a PULSE model")
        meta, tensors = read_safetensors_with_meta(path, "pulse")
        if meta.get("kind") != PULSE_KIND:
            raise ValueError(f"{path}: metadata field 'kind' is not {PULSE_KIND!r}")
        for key in ("obs_mean", "obs_var"):
            if key not in tensors:
                raise ValueError(f"{path}: field {key!r} missing")
        obs_mean, obs_var = tensors.pop("obs_mean"), tensors.pop("obs_var")
        state = tensors
    else:
        ckpt = read_pulse_checkpoint(path)
        meta = _checkpoint_meta(ckpt)
        state = ckpt["nets"]
        obs_mean, obs_var = ckpt["obs_normalizer"]["mean"], ckpt["obs_normalizer"]["var"]
    nets = _nets_from_meta(path, meta)
    _load_nets(path, nets, state)
    for name, t in (("obs_mean", obs_mean), ("obs_var", obs_var)):
        if tuple(t.shape) != (nets.obs_dim,):
            raise ValueError(f"{path}: field {name!r} has shape {tuple(t.shape)}, expected ({nets.obs_dim},)")
        check_finite(path, name, t, nonnegative=name == "obs_var")
    check_env_config(path, meta.get("env_config"))
    return PulseModel(nets, obs_mean, obs_var, meta, device=device)
