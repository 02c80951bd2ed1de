"""Act-only policies for evaluation and the demo.

    export_policy("runs/x/latest.pt", "policy.safetensors")     # bf16 actor + f32 normalizer
    policy = load_policy("policy.safetensors")                    # or a training .pt checkpoint
    actions = policy(obs)                                         # (B, act_dim) float32, mean action

A safetensors export holds the actor's tensors under "actor.<name>", the observation normalizer
as "obs_mean" / "obs_var" (float32), and one metadata entry "policy": a JSON string with
kind "ppo-mlp", obs_dim, act_dim, actor_hidden, activation, normalize_obs, obs_eps, obs_clip,
env_config, samples, iteration.
"""

from __future__ import annotations

import json
import os
import pathlib

import torch

from train.networks import Actor
from train.runner import CHECKPOINT_KIND
from warp_sim.io_atomic import atomic_write_bytes

POLICY_KIND = "ppo-mlp"


def read_checkpoint(path: str | os.PathLike, map_location="cpu") -> dict:
    """Load and check a training checkpoint; every problem is a ValueError naming file and field."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint file")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises many types for a truncated or foreign file
        raise ValueError(f"{path}: not a readable training checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(ckpt, dict):
        raise ValueError(f"{path}: not a training checkpoint (holds a {type(ckpt).__name__}, not a dict)")
    if ckpt.get("kind") != CHECKPOINT_KIND:
        raise ValueError(f"{path}: field 'kind' is {ckpt.get('kind')!r}, expected {CHECKPOINT_KIND!r}")
    for key in ("obs_dim", "act_dim", "ppo", "network", "ppo_config", "iteration", "samples"):
        if key not in ckpt:
            raise ValueError(f"{path}: field {key!r} missing")
    for key in ("actor", "obs_normalizer"):
        if key not in ckpt["ppo"]:
            raise ValueError(f"{path}: field 'ppo.{key}' missing")
    for key in ("mean", "var"):
        if key not in ckpt["ppo"]["obs_normalizer"]:
            raise ValueError(f"{path}: field 'ppo.obs_normalizer.{key}' missing")
    return ckpt


class Policy:
    """Deterministic act-only policy: obs (B, obs_dim) -> action means (B, act_dim), float32."""

    def __init__(self, actor: Actor, obs_mean: torch.Tensor, obs_var: torch.Tensor, meta: dict, device="cpu"):
        self.device = torch.device(device)
        self.actor = actor.float().to(self.device).eval()
        self.meta = meta
        self.obs_dim, self.act_dim = int(meta["obs_dim"]), int(meta["act_dim"])
        self.env_config = dict(meta.get("env_config") or {})
        self.normalize_obs = bool(meta.get("normalize_obs", True))
        eps, self.obs_clip = float(meta.get("obs_eps", 1e-5)), float(meta.get("obs_clip", 5.0))
        self.obs_mean = obs_mean.to(self.device, torch.float32)
        self.obs_std = torch.sqrt(obs_var.to(self.device, torch.float64) + eps).to(torch.float32)

    @torch.no_grad()
    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        if obs.shape[-1] != self.obs_dim:
            raise ValueError(f"Policy: obs has {obs.shape[-1]} features, the policy expects {self.obs_dim}")
        x = obs.to(self.device, torch.float32)
        if self.normalize_obs:
            x = ((x - self.obs_mean) / self.obs_std).clamp(-self.obs_clip, self.obs_clip)
        return self.actor(x).float()


def _meta_from_checkpoint(ckpt: dict) -> dict:
    net, ppo_cfg = ckpt["network"], ckpt["ppo_config"]
    return {
        "kind": POLICY_KIND,
        "obs_dim": int(ckpt["obs_dim"]),
        "act_dim": int(ckpt["act_dim"]),
        "actor_hidden": [int(h) for h in net["actor_hidden"]],
        "activation": net["activation"],
        "normalize_obs": bool(ppo_cfg.get("normalize_obs", True)),
        "obs_eps": 1e-5,
        "obs_clip": 5.0,
        "env_config": ckpt.get("env_config") or {},
        "samples": int(ckpt["samples"]),
        "iteration": int(ckpt["iteration"]),
    }


def _build_actor(path, meta: dict, actor_state: dict) -> Actor:
    for key in ("obs_dim", "act_dim", "actor_hidden", "activation"):
        if key not in meta:
            raise ValueError(f"{path}: metadata field {key!r} missing")
    try:
        actor = Actor(int(meta["obs_dim"]), int(meta["act_dim"]), tuple(meta["actor_hidden"]), meta["activation"])
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: metadata fields 'actor_hidden'/'activation' are invalid ({e})") from e
    expected = actor.state_dict()
    for name, tensor in expected.items():
        if name not in actor_state:
            raise ValueError(f"{path}: field 'actor.{name}' missing")
        if tuple(actor_state[name].shape) != tuple(tensor.shape):
            raise ValueError(f"{path}: field 'actor.{name}' has shape {tuple(actor_state[name].shape)}, "
                             f"expected {tuple(tensor.shape)} from obs_dim/act_dim/actor_hidden")
    extra = sorted(set(actor_state) - set(expected))
    if extra:
        raise ValueError(f"{path}: unexpected actor fields {extra}")
    actor.load_state_dict({k: v.float() for k, v in actor_state.items()})
    return actor


def _check_normalizer(path, meta: dict, obs_mean: torch.Tensor, obs_var: torch.Tensor) -> None:
    for name, t in (("obs_mean", obs_mean), ("obs_var", obs_var)):
        if tuple(t.shape) != (int(meta["obs_dim"]),):
            raise ValueError(f"{path}: field {name!r} has shape {tuple(t.shape)}, expected ({meta['obs_dim']},)")


def export_policy(checkpoint_path: str | os.PathLike, out_path: str | os.PathLike,
                  dtype: torch.dtype = torch.bfloat16) -> pathlib.Path:
    """Write the act-only weights of a training checkpoint as safetensors (atomically)."""
    from safetensors.torch import save

    ckpt = read_checkpoint(checkpoint_path)
    meta = _meta_from_checkpoint(ckpt)
    actor = _build_actor(checkpoint_path, meta, ckpt["ppo"]["actor"])  # validates shapes
    tensors = {f"actor.{k}": v.detach().to(dtype).contiguous() for k, v in actor.state_dict().items()}
    norm = ckpt["ppo"]["obs_normalizer"]
    tensors["obs_mean"] = norm["mean"].to(torch.float32).contiguous()
    tensors["obs_var"] = norm["var"].to(torch.float32).contiguous()
    data = save(tensors, metadata={"policy": json.dumps(meta)})
    out_path = pathlib.Path(out_path)
    atomic_write_bytes(out_path, data)
    return out_path


def _load_safetensors(path: pathlib.Path):
    from safetensors import SafetensorError
    from safetensors.torch import load

    try:
        raw = path.read_bytes()
        tensors = load(raw)
        from safetensors import safe_open

        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata() or {}
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise ValueError(f"{path}: not a readable safetensors policy ({type(e).__name__}: {e})") from e
    if "policy" not in metadata:
        raise ValueError(f"{path}: metadata field 'policy' missing")
    try:
        meta = json.loads(metadata["policy"])
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: metadata field 'policy' is not valid JSON ({e})") from e
    if meta.get("kind") != POLICY_KIND:
        raise ValueError(f"{path}: metadata field 'kind' is {meta.get('kind')!r}, expected {POLICY_KIND!r}")
    for key in ("obs_mean", "obs_var"):
        if key not in tensors:
            raise ValueError(f"{path}: field {key!r} missing")
    actor_state = {k[len("actor."):]: v for k, v in tensors.items() if k.startswith("actor.")}
    return meta, actor_state, tensors["obs_mean"], tensors["obs_var"]


def load_policy(path: str | os.PathLike, device="cpu", expect_obs_dim: int | None = None,
                expect_act_dim: int | None = None) -> Policy:
    """A Policy from an exported .safetensors file or a training checkpoint (.pt)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such policy file")
    if path.suffix == ".safetensors":
        meta, actor_state, obs_mean, obs_var = _load_safetensors(path)
    else:
        ckpt = read_checkpoint(path)
        meta = _meta_from_checkpoint(ckpt)
        actor_state = ckpt["ppo"]["actor"]
        obs_mean, obs_var = ckpt["ppo"]["obs_normalizer"]["mean"], ckpt["ppo"]["obs_normalizer"]["var"]
    actor = _build_actor(path, meta, actor_state)
    _check_normalizer(path, meta, obs_mean, obs_var)
    if expect_obs_dim is not None and int(meta["obs_dim"]) != int(expect_obs_dim):
        raise ValueError(f"{path}: field 'obs_dim' is {meta['obs_dim']}, the caller expects {expect_obs_dim}")
    if expect_act_dim is not None and int(meta["act_dim"]) != int(expect_act_dim):
        raise ValueError(f"{path}: field 'act_dim' is {meta['act_dim']}, the caller expects {expect_act_dim}")
    return Policy(actor, obs_mean, obs_var, meta, device=device)
