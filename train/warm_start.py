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

`--init-from` also takes an act-only policy file (the shipped checkpoints/imitator/policy.safetensors):
its actor and observation statistics, with a fresh critic and value normaliser. The critic then
learns alone for `--critic-warmup` iterations (the actor frozen), so the first policy steps do not
follow the advantages of an untrained critic.
"""

from __future__ import annotations

import json
import os
import pathlib

import torch

from train.policy import (POLICY_KIND, _build_actor, _check_normalizer, _meta_from_checkpoint, read_checkpoint,
                          read_safetensors_with_meta, write_safetensors)

WARM_START_KIND = "ppo-warm-start"
NORMALIZERS = ("obs_normalizer", "value_normalizer")


def export_warm_start(checkpoint_path: str | os.PathLike, out_path: str | os.PathLike,
                      dtype: torch.dtype = torch.bfloat16) -> pathlib.Path:
    """Write actor, critic (in `dtype`) and both normalisers (float64) of a training checkpoint
    as one safetensors file, atomically."""
    ckpt = read_checkpoint(checkpoint_path)
    if ckpt.get("actor_kind", "mlp") != "mlp":
        raise ValueError(f"{checkpoint_path}: field 'actor_kind' is {ckpt['actor_kind']!r}: warm starts hold "
                         "MLP actors only")
    ppo = ckpt["ppo"]
    for key in ("critic", "value_normalizer", "optimizer"):
        if key not in ppo:
            raise ValueError(f"{checkpoint_path}: field 'ppo.{key}' missing: not a training checkpoint")
    policy_meta = _meta_from_checkpoint(ckpt, checkpoint_path)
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
    return write_safetensors(out_path, tensors,
                             {"policy": json.dumps(policy_meta), "warm_start": json.dumps(warm)})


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


def read_init_source(path: str | os.PathLike) -> tuple[dict, dict]:
    """What `--init-from` reads: a warm-start file as read_warm_start, or an act-only policy file
    (kind ppo-mlp) as (metadata with its iteration, samples, network {actor_hidden, activation},
    env_config and learning_rate None; {"actor": state, "obs_normalizer": {mean, var, count}}),
    the normaliser's count being the samples it was trained on. Errors name the file and field."""
    from safetensors import SafetensorError, safe_open

    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such warm-start or policy file")
    try:  # the header alone tells the two kinds apart; the tensors are read once below
        with safe_open(str(path), framework="pt") as f:
            header = f.metadata() or {}
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise ValueError(f"{path}: not a readable safetensors file ({type(e).__name__}: {e})") from e
    if "warm_start" in header:
        warm_meta, parts = read_warm_start(path)
        try:  # export_warm_start writes the policy's metadata beside its own
            meta = json.loads(header.get("policy", "{}"))
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: metadata field 'policy' is not valid JSON ({e})") from e
        warm_meta = dict(warm_meta, env_config=meta.get("env_config") or {}, trained_clips=meta.get("trained_clips"),
                         trained_clips_partial=bool(meta.get("trained_clips_partial", False)))
        return warm_meta, parts
    meta, tensors = read_safetensors_with_meta(path, "policy")
    if meta.get("kind") != POLICY_KIND:
        raise ValueError(f"{path}: metadata field 'policy.kind' is {meta.get('kind')!r}, expected {POLICY_KIND!r} "
                         "(an MLP policy or a warm start)")
    for key in ("obs_dim", "act_dim", "actor_hidden", "activation", "samples", "iteration"):
        if key not in meta:
            raise ValueError(f"{path}: metadata field 'policy.{key}' missing")
    for key in ("obs_mean", "obs_var"):
        if key not in tensors:
            raise ValueError(f"{path}: field {key!r} missing")
    _check_normalizer(path, meta, tensors["obs_mean"], tensors["obs_var"])
    actor = {k[len("actor."):]: v for k, v in tensors.items() if k.startswith("actor.")}
    _build_actor(path, meta, actor)  # validates the actor's fields and shapes
    samples = int(meta["samples"])
    normalizer = {"mean": tensors["obs_mean"].to(torch.float64), "var": tensors["obs_var"].to(torch.float64),
                  # the statistics stand for the samples the policy was trained on
                  "count": torch.tensor(float(max(samples, 1)), dtype=torch.float64)}
    init_meta = {"kind": POLICY_KIND, "obs_dim": int(meta["obs_dim"]), "act_dim": int(meta["act_dim"]),
                 "network": {"actor_hidden": [int(h) for h in meta["actor_hidden"]], "activation": meta["activation"]},
                 "iteration": int(meta["iteration"]), "samples": samples, "learning_rate": None,
                 "env_config": meta.get("env_config") or {}, "trained_clips": meta.get("trained_clips"),
                 "trained_clips_partial": bool(meta.get("trained_clips_partial", False))}
    return init_meta, {"actor": actor, "obs_normalizer": normalizer}
