"""Warm starts: the networks and normalisers of a training run without its optimizer, small enough
to bring back from a GPU machine (about 34 MB in bf16 for the paper's networks, where a resumable
checkpoint with Adam's moments is about 200 MB) and to start a new run from.

    python -m train.export_policy runs/NAME/latest.pt warm.safetensors --warm-start [--dtype bf16|fp32]
    python -m train.imitate ... --init-from warm.safetensors

The file is also a policy file: `train.policy.load_policy` (and so eval.imitation and the demo)
reads its actor and observation statistics, and `python -m train.export_policy warm.safetensors
policy.safetensors` strips it to the act-only weights that ship. A run started from it continues
the iteration and sample counts with fresh Adam moments and the saved learning rate: close to a
resume, not bitwise equal to one (for that, `--resume` on the machine that holds latest.pt).
"""

from __future__ import annotations

import json
import os
import pathlib

import torch

from train.policy import _build_actor, _meta_from_checkpoint, read_checkpoint, read_safetensors_with_meta
from warp_sim.io_atomic import atomic_write_bytes

WARM_START_KIND = "ppo-warm-start"
NORMALIZERS = ("obs_normalizer", "value_normalizer")


def export_warm_start(checkpoint_path: str | os.PathLike, out_path: str | os.PathLike,
                      dtype: torch.dtype = torch.bfloat16) -> pathlib.Path:
    """Write actor, critic (in `dtype`) and both normalisers (float64) of a training checkpoint
    as one safetensors file, atomically."""
    from safetensors.torch import save

    ckpt = read_checkpoint(checkpoint_path)
    if ckpt.get("actor_kind", "mlp") != "mlp":
        raise ValueError(f"{checkpoint_path}: field 'actor_kind' is {ckpt['actor_kind']!r}: warm starts hold "
                         "MLP actors only")
    ppo = ckpt["ppo"]
    for key in ("critic", "value_normalizer", "optimizer"):
        if key not in ppo:
            raise ValueError(f"{checkpoint_path}: field 'ppo.{key}' missing: not a training checkpoint")
    policy_meta = _meta_from_checkpoint(ckpt)
    _build_actor(checkpoint_path, policy_meta, ppo["actor"])  # validates the actor's shapes
    tensors = {f"actor.{k}": v.detach().to(dtype).contiguous() for k, v in ppo["actor"].items()}
    tensors.update({f"critic.{k}": v.detach().to(dtype).contiguous() for k, v in ppo["critic"].items()})
    for name in NORMALIZERS:
        for k, v in ppo[name].items():
            tensors[f"{name}.{k}"] = v.detach().to(torch.float64).contiguous()
    # what load_policy reads
    tensors["obs_mean"] = ppo["obs_normalizer"]["mean"].to(torch.float32).contiguous()
    tensors["obs_var"] = ppo["obs_normalizer"]["var"].to(torch.float32).contiguous()
    warm = {
        "kind": WARM_START_KIND, "obs_dim": int(ckpt["obs_dim"]), "act_dim": int(ckpt["act_dim"]),
        "network": ckpt["network"], "iteration": int(ckpt["iteration"]), "samples": int(ckpt["samples"]),
        "learning_rate": float(ppo["optimizer"]["param_groups"][0]["lr"]),
    }
    data = save(tensors, metadata={"policy": json.dumps(policy_meta), "warm_start": json.dumps(warm)})
    out_path = pathlib.Path(out_path)
    atomic_write_bytes(out_path, data)
    return out_path


def read_warm_start(path: str | os.PathLike) -> tuple[dict, dict]:
    """(metadata, {"actor": state, "critic": state, "obs_normalizer": state, "value_normalizer": state})
    of a warm-start file; errors name the file and the field."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such warm-start file")
    meta, tensors = read_safetensors_with_meta(path, "warm_start")
    if meta.get("kind") != WARM_START_KIND:
        raise ValueError(f"{path}: metadata field 'kind' is {meta.get('kind')!r}, expected {WARM_START_KIND!r}")
    for key in ("obs_dim", "act_dim", "network", "iteration", "samples", "learning_rate"):
        if key not in meta:
            raise ValueError(f"{path}: metadata field 'warm_start.{key}' missing")
    parts = {}
    for name in ("actor", "critic", *NORMALIZERS):
        parts[name] = {k[len(name) + 1:]: v for k, v in tensors.items() if k.startswith(name + ".")}
        if not parts[name]:
            raise ValueError(f"{path}: no tensors '{name}.*'")
    return meta, parts
