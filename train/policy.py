"""Act-only policies for evaluation, the demo and distillation.

    export_policy("runs/x/latest.pt", "policy.safetensors")     # bf16 actor + f32 normalizer
    policy = load_policy("policy.safetensors")                    # or a training .pt checkpoint
    actions = policy(obs)                                         # (B, act_dim) float32, mean action

    export_phc_plus([p0.pt, p1.pt, p2.pt], composer.pt, "phc_plus.safetensors")
    teacher = load_teacher("phc_plus.safetensors", device)        # either kind of file: obs -> mean action

A safetensors export holds the actor's tensors under "actor.<name>", the observation normalizer
as "obs_mean" / "obs_var" (float32), and one metadata entry "policy": a JSON string with
kind "ppo-mlp", obs_dim, act_dim, actor_hidden, activation, normalize_obs, obs_eps, obs_clip,
env_config, samples, iteration.

A PHC+ export (kind "phc-plus": K frozen primitives and the composer, train/composer.py) holds
"primitive<k>.actor.<name>" and "primitive<k>.obs_mean" / "primitive<k>.obs_var" for each
primitive (each keeps the normalizer it was trained with), "composer.<name>" and the composer's
"obs_mean" / "obs_var"; its metadata adds num_primitives, primitive_hidden,
primitive_activation, primitive_normalize_obs (one flag per primitive), composer_hidden,
composer_activation. The action is sum_k w_k(obs) * mu_k(obs).
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib

import torch

from train.composer import Composer, PrimitiveStack, compose_action
from train.networks import Actor
from train.normalizer import RunningNormalizer
from train.runner import CHECKPOINT_KIND
from warp_sim.envs.config import ACTION_MAPPING_FIELDS
from warp_sim.io_atomic import atomic_write_bytes

POLICY_KIND = "ppo-mlp"
PHC_PLUS_KIND = "phc-plus"


def load_checked_checkpoint(path: str | os.PathLike, kind: str | tuple[str, ...], fields: tuple[str, ...], what: str,
                            map_location="cpu") -> dict:
    """torch.load a checkpoint dict whose 'kind' is `kind` (or one of several) and that holds
    `fields`; every problem is a ValueError naming the file and the field (`what` names the
    file's sort in messages)."""
    kinds = (kind,) if isinstance(kind, str) else tuple(kind)
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint file")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises many types for a truncated or foreign file
        raise ValueError(f"{path}: not a readable {what} ({type(e).__name__}: {e})") from e
    if not isinstance(ckpt, dict):
        raise ValueError(f"{path}: not a {what} (holds a {type(ckpt).__name__}, not a dict)")
    if ckpt.get("kind") not in kinds:
        expected = " or ".join(repr(k) for k in kinds)
        raise ValueError(f"{path}: field 'kind' is {ckpt.get('kind')!r}, expected {expected}")
    for key in fields:
        if key not in ckpt:
            raise ValueError(f"{path}: field {key!r} missing")
    return ckpt


def read_checkpoint(path: str | os.PathLike, map_location="cpu") -> dict:
    """Load and check a training checkpoint; every problem is a ValueError naming file and field."""
    ckpt = load_checked_checkpoint(path, CHECKPOINT_KIND, ("obs_dim", "act_dim", "ppo", "network", "ppo_config",
                                                           "iteration", "samples"), "training checkpoint", map_location)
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


def _int_field(path, field: str, value) -> int:
    """int(value) of a checkpoint's header field, or a ValueError naming the file and the field."""
    try:
        return int(value)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: field {field!r} is {value!r}, expected an integer") from None


def _meta_from_checkpoint(ckpt: dict, path="checkpoint") -> dict:
    net, ppo_cfg = ckpt["network"], ckpt["ppo_config"]
    hidden = net.get("actor_hidden")
    if not isinstance(hidden, (list, tuple)):
        raise ValueError(f"{path}: field 'network.actor_hidden' is {hidden!r}, expected a list of layer sizes")
    return {
        "kind": POLICY_KIND,
        "obs_dim": _int_field(path, "obs_dim", ckpt["obs_dim"]),
        "act_dim": _int_field(path, "act_dim", ckpt["act_dim"]),
        "actor_hidden": [_int_field(path, "network.actor_hidden", h) for h in hidden],
        "activation": net.get("activation"),
        "normalize_obs": bool(ppo_cfg.get("normalize_obs", True)),
        "obs_eps": 1e-5,
        "obs_clip": 5.0,
        "env_config": ckpt.get("env_config") or {},
        "samples": _int_field(path, "samples", ckpt["samples"]),
        "iteration": _int_field(path, "iteration", ckpt["iteration"]),
        # the clips it was trained on (None: no record, as in checkpoints before it)
        "trained_clips": list(ckpt["trained_clips"]) if "trained_clips" in ckpt else None,
        "trained_clips_partial": bool(ckpt.get("trained_clips_partial", False)),
    }


def _build_actor(path, meta: dict, actor_state: dict) -> Actor:
    for key in ("obs_dim", "act_dim", "actor_hidden", "activation"):
        if key not in meta:
            raise ValueError(f"{path}: metadata field {key!r} missing")
    try:
        actor = Actor(int(meta["obs_dim"]), int(meta["act_dim"]), tuple(meta["actor_hidden"]), meta["activation"])
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: metadata fields 'actor_hidden'/'activation' are invalid ({e})") from e
    _load_checked(path, "actor", actor, actor_state, " from obs_dim/act_dim/actor_hidden")
    return actor


def check_env_config(path, env_config) -> None:
    """A recorded env config that ImitationConfig reads (the file and field named otherwise):
    a policy acts in an env built from it."""
    from warp_sim.envs.config import ImitationConfig

    if not env_config:
        return
    if not isinstance(env_config, dict):
        raise ValueError(f"{path}: field 'env_config' is a {type(env_config).__name__}, expected a mapping")
    try:
        ImitationConfig.from_dict(dict(env_config))
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: field 'env_config': {e}") from None


def check_finite(path, field: str, tensor: torch.Tensor, nonnegative: bool = False) -> None:
    """A ValueError naming the file and the field when ``tensor`` holds NaN or infinity (or,
    with ``nonnegative``, a value below zero): such weights act, but every action is NaN."""
    if not tensor.is_floating_point():
        return  # integers are finite
    bad = ~torch.isfinite(tensor)
    if bad.any():
        raise ValueError(f"{path}: field {field!r} holds {int(bad.sum())} non-finite value(s) (NaN or inf), "
                         f"the first at flat index {int(bad.flatten().nonzero()[0])}")
    if nonnegative and (tensor < 0).any():
        raise ValueError(f"{path}: field {field!r} holds negative values (min {float(tensor.min()):.3g}); "
                         "a variance is >= 0")


def _load_checked(path, prefix: str, module: torch.nn.Module, state: dict, shape_source: str = "") -> None:
    """Load state into module (as float32) after checking that every field is there with the
    module's shape, finite, and nothing else is; errors name the file and the field."""
    expected = module.state_dict()
    for name, tensor in expected.items():
        if name not in state:
            raise ValueError(f"{path}: field '{prefix}.{name}' missing")
        if tuple(state[name].shape) != tuple(tensor.shape):
            raise ValueError(f"{path}: field '{prefix}.{name}' has shape {tuple(state[name].shape)}, "
                             f"expected {tuple(tensor.shape)}{shape_source}")
        check_finite(path, f"{prefix}.{name}", state[name])
    extra = sorted(set(state) - set(expected))
    if extra:
        raise ValueError(f"{path}: unexpected {prefix} fields {extra}")
    module.load_state_dict({k: v.float() for k, v in state.items()})


def _check_normalizer(path, meta: dict, obs_mean: torch.Tensor, obs_var: torch.Tensor) -> None:
    for name, t in (("obs_mean", obs_mean), ("obs_var", obs_var)):
        if tuple(t.shape) != (int(meta["obs_dim"]),):
            raise ValueError(f"{path}: field {name!r} has shape {tuple(t.shape)}, expected ({meta['obs_dim']},)")
        check_finite(path, name, t, nonnegative=name == "obs_var")


def export_policy(checkpoint_path: str | os.PathLike, out_path: str | os.PathLike,
                  dtype: torch.dtype = torch.bfloat16) -> pathlib.Path:
    """Write the act-only weights of a training checkpoint (.pt), or of a warm-start file
    (train/warm_start.py, .safetensors), as safetensors (atomically)."""
    if pathlib.Path(checkpoint_path).suffix == ".safetensors":
        meta, actor_state, obs_mean, obs_var = _load_safetensors(pathlib.Path(checkpoint_path))
    else:
        ckpt = read_checkpoint(checkpoint_path)
        meta = _meta_from_checkpoint(ckpt, checkpoint_path)
        actor_state = ckpt["ppo"]["actor"]
        obs_mean, obs_var = ckpt["ppo"]["obs_normalizer"]["mean"], ckpt["ppo"]["obs_normalizer"]["var"]
    actor = _build_actor(checkpoint_path, meta, actor_state)  # validates shapes
    tensors = {f"actor.{k}": v.detach().to(dtype).contiguous() for k, v in actor.state_dict().items()}
    tensors["obs_mean"] = obs_mean.to(torch.float32).contiguous()
    tensors["obs_var"] = obs_var.to(torch.float32).contiguous()
    return write_safetensors(out_path, tensors, {"policy": json.dumps(meta)})


# Metadata key of the SHA-256 of a file's tensor bytes. safetensors itself stores no checksum, so
# without it a flipped bit in a weight loads silently as a different policy.
DIGEST_FIELD = "sha256"
# ... and of the other metadata fields (the JSON of the env config, the network sizes, the action
# scaling): a changed digit there loads as a different policy too. Files written before it have
# only the tensor digest.
METADATA_DIGEST_FIELD = "sha256_metadata"


def _metadata_digest(metadata: dict) -> str:
    """SHA-256 of the metadata fields other than the digests, in a canonical JSON form."""
    fields = {k: v for k, v in metadata.items() if k not in (DIGEST_FIELD, METADATA_DIGEST_FIELD)}
    return hashlib.sha256(json.dumps(fields, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _header_len(data: bytes) -> int:
    """Length of a serialized safetensors file's JSON header (the u64 that starts the file)."""
    return int.from_bytes(data[:8], "little")


def _tensor_bytes(data: bytes) -> bytes:
    """The tensor-data section of a serialized safetensors file (after the u64 length and header)."""
    return data[8 + _header_len(data):]


# Metadata key of an export written in several files (write_safetensors' max_file_bytes): a JSON
# list of {"file": sibling file name, "sha256": the SHA-256 of that whole file}, in the first file,
# the one every reader is given. A shard holds tensors only ("shard_of" names the first file) and
# is named by its digest (NAME.shard<i>-<16 hex>.safetensors), so a new export never overwrites a
# shard that the file it replaces still lists. The whole-file digest covers the shard's header
# (names, dtypes, shapes, offsets) too, which its own tensor digest does not.
SHARDS_FIELD = "shards"
SHARD_OF_FIELD = "shard_of"


def _serialize(tensors: dict, metadata: dict) -> tuple[bytes, str]:
    """(safetensors bytes with the tensor and metadata digests added, the tensor digest). The
    tensor section does not depend on the metadata, so the digest of a first serialization is
    the digest of the bytes returned."""
    from safetensors.torch import save

    digest = hashlib.sha256(_tensor_bytes(save(tensors, metadata=metadata))).hexdigest()
    data = save(tensors, metadata={**metadata, DIGEST_FIELD: digest,
                                   METADATA_DIGEST_FIELD: _metadata_digest(metadata)})
    return data, digest


def _shard_groups(tensors: dict, budget: int, out_path: pathlib.Path) -> list[list[str]]:
    """Tensor names in files of at most ``budget`` tensor bytes each, in order (greedy)."""
    groups, size = [[]], 0
    for name, t in tensors.items():
        n = t.numel() * t.element_size()
        if n > budget:
            raise ValueError(f"{out_path}: tensor {name!r} alone has {n} bytes, more than a file may hold "
                             f"({budget} bytes of tensors); raise max_file_bytes")
        if groups[-1] and size + n > budget:
            groups.append([])
            size = 0
        groups[-1].append(name)
        size += n
    return groups


def _is_shard_name(name: str, out_path: pathlib.Path) -> bool:
    """Whether a file name is one of out_path's shards (of this or an earlier export)."""
    import re

    pattern = re.escape(out_path.stem) + r"\.shard\d+(-[0-9a-f]+)?" + re.escape(out_path.suffix)
    return re.fullmatch(pattern, name) is not None


def write_safetensors(out_path: str | os.PathLike, tensors: dict, metadata: dict,
                      max_file_bytes: int = 0) -> pathlib.Path:
    """Serialize tensors with string metadata plus the SHA-256 of the tensor bytes and of the
    metadata, atomically. With max_file_bytes > 0 the tensors that do not fit one file of that
    size go to shard files beside it, listed with their digests in out_path's metadata
    (SHARDS_FIELD). Every file is built and size-checked before any is written; the shards are
    written first, so out_path appears last, and read_safetensors_with_meta(out_path) reads them
    all as one. Shards of an earlier export to out_path that this one does not list are removed."""
    out_path = pathlib.Path(out_path)
    if max_file_bytes < 0:
        raise ValueError(f"{out_path}: max_file_bytes must be >= 0 (0: one file), got {max_file_bytes}")
    groups = [list(tensors)]
    if max_file_bytes:
        # room for each file's JSON header: the metadata (with the shard list), about 200 bytes a
        # tensor entry, and the digests
        header = len(json.dumps(metadata)) + 200 * len(tensors) + 4096
        if max_file_bytes <= header:
            raise ValueError(f"{out_path}: max_file_bytes {max_file_bytes} leaves no room for tensors beside "
                             f"the metadata (about {header} bytes)")
        groups = _shard_groups(tensors, max_file_bytes - header, out_path)
    shard_files, shards = [], []
    for i, names in enumerate(groups[1:], start=1):
        data, _ = _serialize({n: tensors[n] for n in names}, {SHARD_OF_FIELD: out_path.name})
        digest = hashlib.sha256(data).hexdigest()
        name = f"{out_path.stem}.shard{i}-{digest[:16]}{out_path.suffix}"
        shard_files.append((name, data))
        shards.append({"file": name, "sha256": digest})
    if shards:
        metadata = {**metadata, SHARDS_FIELD: json.dumps(shards)}
    first, _ = _serialize({n: tensors[n] for n in groups[0]}, metadata)
    if max_file_bytes:
        for name, data in [(out_path.name, first)] + shard_files:
            if len(data) > max_file_bytes:  # the header estimate above was too small
                raise ValueError(f"{out_path.parent / name}: {len(data)} bytes, more than max_file_bytes "
                                 f"{max_file_bytes}; nothing was written")
    for name, data in shard_files:
        atomic_write_bytes(out_path.with_name(name), data)
    atomic_write_bytes(out_path, first)
    keep = {sh["file"] for sh in shards}
    for old in out_path.parent.iterdir():
        if old.name not in keep and _is_shard_name(old.name, out_path):
            old.unlink()
    return out_path


def export_files(path: str | os.PathLike) -> list[pathlib.Path]:
    """The files of one export: ``path`` and the shards its metadata lists (read unchecked: for
    listing and copying, not loading)."""
    path = pathlib.Path(path)
    with open(path, "rb") as f:
        n = int.from_bytes(f.read(8), "little")
        metadata = json.loads(f.read(n)).get("__metadata__") or {}
    return [path] + [path.with_name(sh["file"]) for sh in json.loads(metadata.get(SHARDS_FIELD, "[]"))]


def _parse_safetensors(path: pathlib.Path, data: bytes) -> tuple[dict, dict, str | None]:
    """(string metadata, tensors, tensor digest) of a file's bytes, both digests checked."""
    from safetensors import SafetensorError
    from safetensors.torch import load

    try:
        tensors = load(data)  # validates the header, so it parses below
        metadata = json.loads(data[8:8 + _header_len(data)]).get("__metadata__") or {}
    except (SafetensorError, ValueError, RuntimeError) as e:
        raise ValueError(f"{path}: not a readable safetensors file ({type(e).__name__}: {e})") from e
    digest = None
    if DIGEST_FIELD in metadata:
        digest = hashlib.sha256(_tensor_bytes(data)).hexdigest()
        if digest != metadata[DIGEST_FIELD]:
            raise ValueError(f"{path}: tensor data does not match metadata field {DIGEST_FIELD!r} "
                             f"(file has {digest[:12]}..., expected {metadata[DIGEST_FIELD][:12]}...): "
                             "the file is damaged")
    if METADATA_DIGEST_FIELD in metadata:
        meta_digest = _metadata_digest(metadata)
        if meta_digest != metadata[METADATA_DIGEST_FIELD]:
            raise ValueError(f"{path}: metadata does not match metadata field {METADATA_DIGEST_FIELD!r} "
                             f"(file has {meta_digest[:12]}..., expected {metadata[METADATA_DIGEST_FIELD][:12]}...): "
                             "the file is damaged or was edited")
    elif SHARDS_FIELD in metadata:  # every writer of shard lists adds the digest that protects the list
        raise ValueError(f"{path}: metadata field {SHARDS_FIELD!r} without {METADATA_DIGEST_FIELD!r}: not an export "
                         "this project wrote")
    return metadata, tensors, digest


def _read_safetensors_file(path: pathlib.Path) -> tuple[dict, dict, str | None]:
    """(string metadata, tensors, tensor digest) of one file, both digests checked."""
    try:
        data = path.read_bytes()  # read once: the tensors, the metadata and the digest come from it
    except OSError as e:
        raise ValueError(f"{path}: not a readable safetensors file ({type(e).__name__}: {e})") from e
    return _parse_safetensors(path, data)


def _read_shards(path: pathlib.Path, metadata: dict, tensors: dict) -> None:
    """Add the tensors of the shard files that ``path``'s metadata lists (SHARDS_FIELD) to tensors."""
    try:
        shards = json.loads(metadata[SHARDS_FIELD])
        if not isinstance(shards, list) or not all(isinstance(sh, dict) for sh in shards):
            raise ValueError("not a list of objects")
        entries = [(str(sh["file"]), str(sh["sha256"])) for sh in shards]
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: metadata field {SHARDS_FIELD!r} is not a list of {{file, sha256}} ({e})") from e
    for name, expected in entries:
        if pathlib.PurePath(name).name != name:
            raise ValueError(f"{path}: metadata field {SHARDS_FIELD!r} names {name!r}, not a file beside it")
        shard = path.with_name(name)
        if not shard.is_file():
            raise ValueError(f"{path}: metadata field {SHARDS_FIELD!r} lists {name}, which is missing: the "
                             "files of one export go together")
        data = shard.read_bytes()
        digest = hashlib.sha256(data).hexdigest()
        if digest != expected:
            raise ValueError(f"{shard}: SHA-256 {digest[:12]}... is not the {expected[:12]}... that {path.name}'s "
                             f"metadata field {SHARDS_FIELD!r} records: the file is damaged or from another export")
        _, shard_tensors, _ = _parse_safetensors(shard, data)
        clash = sorted(set(shard_tensors) & set(tensors))
        if clash:
            raise ValueError(f"{shard}: fields {clash[:3]} are also in another file of {path.name}")
        tensors.update(shard_tensors)


def _read_export(path: pathlib.Path) -> tuple[dict, dict]:
    """(string metadata, tensors) of an export, its shards' tensors included; a shard itself is
    refused, naming the file to read instead."""
    metadata, tensors, _ = _read_safetensors_file(path)
    if SHARD_OF_FIELD in metadata:
        raise ValueError(f"{path}: a shard of {metadata[SHARD_OF_FIELD]} (tensors only): read that file instead")
    if SHARDS_FIELD in metadata:
        _read_shards(path, metadata, tensors)
    return metadata, tensors


def read_safetensors_with_meta(path: pathlib.Path, field: str = "policy") -> tuple[dict, dict]:
    """(metadata `field` parsed as a JSON object, tensors) of a safetensors file; errors name the
    file and the field. The one reader of our exports (policies, PHC+ and PULSE models). A file
    with a digest (every export since it was added) must match it; older files carry none. An
    export in several files (write_safetensors' max_file_bytes) is read whole from its first file."""
    path = pathlib.Path(path)
    metadata, tensors = _read_export(path)
    if field not in metadata:
        raise ValueError(f"{path}: metadata field {field!r} missing")
    try:
        meta = json.loads(metadata[field])
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: metadata field {field!r} is not valid JSON ({e})") from e
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: metadata field {field!r} is not a JSON object")
    return meta, tensors


def reshard_safetensors(in_path: str | os.PathLike, out_path: str | os.PathLike,
                        max_file_bytes: int) -> pathlib.Path:
    """Write one of our .safetensors files (any kind; itself sharded or not) again as it is, in
    files of at most max_file_bytes (0: one file): same tensors, same metadata fields."""
    metadata, tensors = _read_export(pathlib.Path(in_path))
    fields = {k: v for k, v in metadata.items() if k not in (DIGEST_FIELD, METADATA_DIGEST_FIELD, SHARDS_FIELD)}
    return write_safetensors(out_path, tensors, fields, max_file_bytes=max_file_bytes)


def _load_safetensors(path: pathlib.Path):
    meta, tensors = read_safetensors_with_meta(path)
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
        if ckpt.get("actor_kind", "mlp") != "mlp":
            raise ValueError(f"{path}: field 'actor_kind' is {ckpt['actor_kind']!r}, not an MLP actor: a PHC+ "
                             "composer stage (load the run's exported phc_plus.safetensors with load_teacher) or "
                             "PULSE's networks trained with PPO (load_pulse)")
        meta = _meta_from_checkpoint(ckpt, path)
        actor_state = ckpt["ppo"]["actor"]
        obs_mean, obs_var = ckpt["ppo"]["obs_normalizer"]["mean"], ckpt["ppo"]["obs_normalizer"]["var"]
    actor = _build_actor(path, meta, actor_state)
    _check_normalizer(path, meta, obs_mean, obs_var)
    check_env_config(path, meta.get("env_config"))
    if expect_obs_dim is not None and int(meta["obs_dim"]) != int(expect_obs_dim):
        raise ValueError(f"{path}: field 'obs_dim' is {meta['obs_dim']}, the caller expects {expect_obs_dim}")
    if expect_act_dim is not None and int(meta["act_dim"]) != int(expect_act_dim):
        raise ValueError(f"{path}: field 'act_dim' is {meta['act_dim']}, the caller expects {expect_act_dim}")
    return Policy(actor, obs_mean, obs_var, meta, device=device)


# ---------------------------------------------------------------------------- PHC+ (primitives + composer)
def _normalizer(mean: torch.Tensor, var: torch.Tensor) -> RunningNormalizer:
    """A frozen RunningNormalizer holding exported statistics (eps 1e-5, clip 5 as in training)."""
    norm = RunningNormalizer(mean.shape[0])
    norm.mean.copy_(mean.to(torch.float64))
    norm.var.copy_(var.to(torch.float64))
    return norm


class _Identity(torch.nn.Module):
    def forward(self, x):
        return x


class ComposedPolicy:
    """The frozen PHC+ policy: obs (B, obs_dim) -> sum_k w_k mu_k (B, act_dim), float32, where
    mu_k are the primitives' means (each on its own normalized obs) and w the composer's
    weights on the composer's normalized obs."""

    def __init__(self, stack: PrimitiveStack, composer: Composer, obs_normalizer: RunningNormalizer | None,
                 meta: dict, device="cpu"):
        self.device = torch.device(device)
        # the weights are float32 already; no .float(): it would round the normalizers' float64 buffers
        self.stack = stack.to(self.device).eval()
        self.composer = composer.to(self.device).eval()
        for p in self.composer.parameters():
            p.requires_grad_(False)
        self.obs_normalizer = (obs_normalizer or _Identity()).to(self.device)
        self.meta = meta
        self.obs_dim, self.act_dim = int(meta["obs_dim"]), int(meta["act_dim"])
        self.num_primitives = int(meta["num_primitives"])
        self.env_config = dict(meta.get("env_config") or {})

    @torch.no_grad()
    def weights(self, obs: torch.Tensor) -> torch.Tensor:
        """(B, K) the composer's primitive weights."""
        return self.composer(self.obs_normalizer(obs.to(self.device, torch.float32))).float()

    @torch.no_grad()
    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        if obs.shape[-1] != self.obs_dim:
            raise ValueError(f"ComposedPolicy: obs has {obs.shape[-1]} features, the policy expects {self.obs_dim}")
        x = obs.to(self.device, torch.float32)
        return compose_action(self.weights(x), self.stack.means(x)).float()


def export_phc_plus(primitive_checkpoints: list, composer_checkpoint: str | os.PathLike, out_path: str | os.PathLike,
                    dtype: torch.dtype = torch.bfloat16) -> pathlib.Path:
    """Write K primitives' actors and normalizers (their stage checkpoints, in order) and the
    composer (its stage checkpoint) as one safetensors file, atomically."""
    if len(primitive_checkpoints) < 1:
        raise ValueError("export_phc_plus: needs at least one primitive checkpoint")
    tensors: dict[str, torch.Tensor] = {}
    prim_meta = []
    for k, path in enumerate(primitive_checkpoints):
        ckpt = read_checkpoint(path)
        if ckpt.get("actor_kind", "mlp") != "mlp":
            raise ValueError(f"{path}: field 'actor_kind' is {ckpt['actor_kind']!r}; a primitive is an MLP actor")
        meta = _meta_from_checkpoint(ckpt, path)
        actor = _build_actor(path, meta, ckpt["ppo"]["actor"])
        tensors.update({f"primitive{k}.actor.{n}": v.detach().to(dtype).contiguous() for n, v in actor.state_dict().items()})
        norm = ckpt["ppo"]["obs_normalizer"]
        tensors[f"primitive{k}.obs_mean"] = norm["mean"].to(torch.float32).contiguous()
        tensors[f"primitive{k}.obs_var"] = norm["var"].to(torch.float32).contiguous()
        prim_meta.append(meta)
    for key in ("obs_dim", "act_dim", "actor_hidden", "activation"):
        values = {json.dumps(m[key]) for m in prim_meta}
        if len(values) != 1:
            raise ValueError(f"export_phc_plus: the primitive checkpoints disagree on field {key!r}: {sorted(values)}")

    ckpt = read_checkpoint(composer_checkpoint)
    if ckpt.get("actor_kind") != "composer":
        raise ValueError(f"{composer_checkpoint}: field 'actor_kind' is {ckpt.get('actor_kind', 'mlp')!r}, "
                         "expected 'composer'")
    num_primitives = len(primitive_checkpoints)
    if int(ckpt["act_dim"]) != num_primitives or int(ckpt["obs_dim"]) != prim_meta[0]["obs_dim"]:
        raise ValueError(f"{composer_checkpoint}: field 'obs_dim'/'act_dim' is {ckpt['obs_dim']}/{ckpt['act_dim']}, "
                         f"expected {prim_meta[0]['obs_dim']}/{num_primitives} (obs, primitives)")
    composer = _build_composer(composer_checkpoint, int(ckpt["obs_dim"]), num_primitives,
                               ckpt["network"]["actor_hidden"], ckpt["network"]["activation"], ckpt["ppo"]["actor"])
    tensors.update({f"composer.{n}": v.detach().to(dtype).contiguous() for n, v in composer.state_dict().items()})
    norm = ckpt["ppo"]["obs_normalizer"]
    tensors["obs_mean"] = norm["mean"].to(torch.float32).contiguous()
    tensors["obs_var"] = norm["var"].to(torch.float32).contiguous()
    meta = {
        "kind": PHC_PLUS_KIND,
        "obs_dim": prim_meta[0]["obs_dim"],
        "act_dim": prim_meta[0]["act_dim"],
        "num_primitives": num_primitives,
        "primitive_hidden": prim_meta[0]["actor_hidden"],
        "primitive_activation": prim_meta[0]["activation"],
        "primitive_normalize_obs": [m["normalize_obs"] for m in prim_meta],
        "composer_hidden": [int(h) for h in ckpt["network"]["actor_hidden"]],
        "composer_activation": ckpt["network"]["activation"],
        "normalize_obs": bool(ckpt["ppo_config"].get("normalize_obs", True)),
        "obs_eps": 1e-5,
        "obs_clip": 5.0,
        "env_config": ckpt.get("env_config") or {},
        "samples": int(ckpt["samples"]) + sum(m["samples"] for m in prim_meta),  # all stages together
        "iteration": int(ckpt["iteration"]),
        # each primitive's own record, so that one can be taken out as a policy of its own
        # (export_primitive) with the env config, samples and clips of its stage
        "primitives": [{key: m[key] for key in PRIMITIVE_RECORD_FIELDS} for m in prim_meta],
    }
    # the clips of every stage (the composer's: all of the run's; the primitives': subsets of them)
    stage_clips = [m.get("trained_clips") for m in prim_meta] + [ckpt.get("trained_clips")]
    if all(c is not None for c in stage_clips):
        meta["trained_clips"] = sorted(set().union(*stage_clips))
        meta["trained_clips_partial"] = any(m.get("trained_clips_partial", False) for m in prim_meta) or \
            bool(ckpt.get("trained_clips_partial", False))
    return write_safetensors(out_path, tensors, {"policy": json.dumps(meta)})


# What export_phc_plus records of each primitive's stage checkpoint (_meta_from_checkpoint's fields).
PRIMITIVE_RECORD_FIELDS = ("env_config", "samples", "iteration", "trained_clips", "trained_clips_partial")


def export_primitive(bundle_path: str | os.PathLike, k: int, out_path: str | os.PathLike) -> pathlib.Path:
    """Primitive k of an exported PHC+ policy as a policy file of its own (kind "ppo-mlp", loaded
    by load_policy), its weights as stored, atomically: the imitator P(k) without the composer
    and the other primitives. A bundle written before the per-primitive records (metadata field
    'primitives') lends its own env config (the composer stage's: the same action mapping and
    physics, other training-only terms), samples and clips (all stages'); the result says so in
    its field 'record_source'."""
    path = pathlib.Path(bundle_path)
    meta, tensors = read_safetensors_with_meta(path)
    if meta.get("kind") != PHC_PLUS_KIND:
        raise ValueError(f"{path}: metadata field 'kind' is {meta.get('kind')!r}, expected {PHC_PLUS_KIND!r} "
                         "(a PHC+ export)")
    num = _int_field(path, "num_primitives", meta.get("num_primitives"))
    if not 0 <= int(k) < num:
        raise ValueError(f"{path}: primitive {k} asked for, the file holds {num} (0 to {num - 1})")
    k = int(k)
    out_meta = {"kind": POLICY_KIND, "obs_dim": _int_field(path, "obs_dim", meta.get("obs_dim")),
                "act_dim": _int_field(path, "act_dim", meta.get("act_dim")),
                "actor_hidden": meta.get("primitive_hidden"), "activation": meta.get("primitive_activation"),
                "normalize_obs": bool(meta.get("primitive_normalize_obs", [True] * num)[k]),
                "obs_eps": float(meta.get("obs_eps", 1e-5)), "obs_clip": float(meta.get("obs_clip", 5.0))}
    records = meta.get("primitives")
    if records is not None:
        if not isinstance(records, list) or len(records) != num or not isinstance(records[k], dict):
            raise ValueError(f"{path}: metadata field 'primitives' is not a list of {num} records")
        missing = [f for f in PRIMITIVE_RECORD_FIELDS if f not in records[k]]
        if missing:
            raise ValueError(f"{path}: metadata field 'primitives[{k}]' lacks {missing}")
        out_meta.update({f: records[k][f] for f in PRIMITIVE_RECORD_FIELDS}, record_source=f"primitive {k}")
    else:
        out_meta.update(env_config=meta.get("env_config") or {}, samples=_int_field(path, "samples", meta.get("samples")),
                        iteration=_int_field(path, "iteration", meta.get("iteration")),
                        trained_clips=meta.get("trained_clips"),
                        trained_clips_partial=bool(meta.get("trained_clips_partial", False)),
                        record_source="the whole PHC+ policy (the file predates per-primitive records)")
    state, _, obs_mean, obs_var = _read_primitive(path, out_meta, tensors, k, num)
    out = {f"actor.{n}": v.contiguous() for n, v in state.items()}
    out["obs_mean"], out["obs_var"] = obs_mean.to(torch.float32).contiguous(), obs_var.to(torch.float32).contiguous()
    return write_safetensors(out_path, out, {"policy": json.dumps(out_meta)})


def _read_primitive(path, meta: dict, tensors: dict, k: int, num: int):
    """Primitive k of a PHC+ export's tensors: (actor state as stored, the actor built from it,
    obs_mean, obs_var), shapes and values checked against ``meta``; errors name the file."""
    prefix = f"primitive{k}."
    state = {n[len(prefix + "actor."):]: v for n, v in tensors.items() if n.startswith(prefix + "actor.")}
    if not state:
        raise ValueError(f"{path}: field '{prefix}actor' missing ({num} primitives in the metadata)")
    actor = _build_actor(path, meta, state)
    for key in ("obs_mean", "obs_var"):
        if prefix + key not in tensors:
            raise ValueError(f"{path}: field '{prefix}{key}' missing")
    _check_normalizer(path, meta, tensors[prefix + "obs_mean"], tensors[prefix + "obs_var"])
    return state, actor, tensors[prefix + "obs_mean"], tensors[prefix + "obs_var"]


def _build_composer(path, obs_dim: int, num_primitives: int, hidden, activation: str, state: dict) -> Composer:
    try:
        composer = Composer(obs_dim, num_primitives, tuple(int(h) for h in hidden), activation)
    except (TypeError, ValueError, KeyError) as e:
        raise ValueError(f"{path}: composer fields 'composer_hidden'/'composer_activation' are invalid ({e})") from e
    _load_checked(path, "composer", composer, state)
    return composer


def _load_phc_plus(path: pathlib.Path, meta: dict, tensors: dict, device) -> ComposedPolicy:
    for key in ("obs_dim", "act_dim", "num_primitives", "primitive_hidden", "primitive_activation",
                "composer_hidden", "composer_activation"):
        if key not in meta:
            raise ValueError(f"{path}: metadata field {key!r} missing")
    K = int(meta["num_primitives"])
    flags = meta.get("primitive_normalize_obs", [True] * K)
    actors, norms = [], []
    for k in range(K):
        prim_meta = {"obs_dim": meta["obs_dim"], "act_dim": meta["act_dim"], "actor_hidden": meta["primitive_hidden"],
                     "activation": meta["primitive_activation"]}
        _, actor, obs_mean, obs_var = _read_primitive(path, prim_meta, tensors, k, K)
        actors.append(actor)
        norms.append(_normalizer(obs_mean, obs_var) if flags[k] else _Identity())
    composer_state = {n[len("composer."):]: v for n, v in tensors.items() if n.startswith("composer.")}
    composer = _build_composer(path, int(meta["obs_dim"]), K, meta["composer_hidden"], meta["composer_activation"],
                               composer_state)
    for key in ("obs_mean", "obs_var"):
        if key not in tensors:
            raise ValueError(f"{path}: field {key!r} missing")
    _check_normalizer(path, meta, tensors["obs_mean"], tensors["obs_var"])
    norm = _normalizer(tensors["obs_mean"], tensors["obs_var"]) if meta.get("normalize_obs", True) else None
    return ComposedPolicy(PrimitiveStack(actors, norms), composer, norm, meta, device=device)


def load_teacher(path: str | os.PathLike, device="cpu", expect_obs_dim: int | None = None,
                 expect_act_dim: int | None = None):
    """The one loader of a frozen policy for evaluation and distillation: an exported PHC+
    policy (kind "phc-plus") -> ComposedPolicy, an exported or checkpointed PPO actor ->
    Policy. Either is a callable obs (B, obs_dim) -> action mean (B, act_dim), float32, with
    obs_dim, act_dim, env_config and meta; nothing in it requires grad."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such policy file")
    if path.suffix != ".safetensors":
        return load_policy(path, device, expect_obs_dim=expect_obs_dim, expect_act_dim=expect_act_dim)
    meta, tensors = read_safetensors_with_meta(path)
    if meta.get("kind") == POLICY_KIND:
        return load_policy(path, device, expect_obs_dim=expect_obs_dim, expect_act_dim=expect_act_dim)
    if meta.get("kind") != PHC_PLUS_KIND:
        raise ValueError(f"{path}: metadata field 'kind' is {meta.get('kind')!r}, expected "
                         f"{POLICY_KIND!r} or {PHC_PLUS_KIND!r}")
    teacher = _load_phc_plus(path, meta, tensors, device)
    check_env_config(path, meta.get("env_config"))
    for name, want in (("obs_dim", expect_obs_dim), ("act_dim", expect_act_dim)):
        if want is not None and getattr(teacher, name) != int(want):
            raise ValueError(f"{path}: field {name!r} is {getattr(teacher, name)}, the caller expects {want}")
    return teacher


# The env settings that give a teacher's action its meaning (how it drives the PD targets, the
# physics it was trained in) and its observation its content: a policy that goes on from it
# (a warm start, a resumed run) must act in an env with the same ones. A distilled student needs
# only the physics and observation ones (TEACHER_ENV_FIELDS): its labels can be relabelled into
# another action mapping (ImitationEnv.relabel_actions).
TEACHER_ENV_FIELDS = ("physics_dt", "substeps", "self_collision", "tracked_bodies", "goal_form", "zero_out_far",
                      "close_distance", "far_distance")
TEACHER_CONTRACT_FIELDS = (*ACTION_MAPPING_FIELDS, *TEACHER_ENV_FIELDS)


def _same(a, b) -> bool:
    return (tuple(a) if isinstance(a, list) else a) == (tuple(b) if isinstance(b, list) else b)


def _recorded_contract(teacher_env_config: dict) -> dict:
    """A teacher's recorded env config read as ImitationConfig.from_dict reads it: a field it
    predates has the value it was trained with (no residual clamp before the clamp existed)."""
    from warp_sim.envs.config import RECORDED_BEFORE_FIELD_EXISTED

    recorded = dict(teacher_env_config or {})
    return {**RECORDED_BEFORE_FIELD_EXISTED, **recorded} if recorded else recorded


def action_mapping_differs(teacher_env_config: dict, env_config) -> dict | None:
    """The teacher's recorded action mapping (ACTION_MAPPING_FIELDS, as recorded: a field it
    predates has its old value) when its actions become other PD targets than the same actions
    in ``env_config`` (an ImitationConfig), else None (also when it records no action mode)."""
    recorded = _recorded_contract(teacher_env_config)
    if "action_mode" not in recorded:
        return None
    mapping = {k: recorded.get(k, getattr(env_config, k)) for k in ACTION_MAPPING_FIELDS}
    mine = {k: getattr(env_config, k) for k in ACTION_MAPPING_FIELDS}
    same = (mapping["action_mode"] == mine["action_mode"]
            and bool(mapping["clip_actions"]) == bool(mine["clip_actions"])
            and (mine["action_mode"] != "residual"
                 or float(mapping["residual_clamp"]) == float(mine["residual_clamp"])))
    return None if same else mapping


def adopt_teacher_env(teacher_env_config: dict, env_config, given: set[str] | None = None,
                      fields: tuple[str, ...] = TEACHER_CONTRACT_FIELDS):
    """The student's env with the teacher's contract settings for the fields not ``given`` on the
    command line: (new config, names of the fields taken; the caller prints them). A given field
    is kept, so that check_teacher_env (or the runner's warm start) then names a conflict. Without
    ``given`` (a caller from code), a field is taken where the student's value is the
    ImitationConfig default. ``fields``: the settings compared (the whole contract by default)."""
    import dataclasses

    from warp_sim.envs.config import ImitationConfig

    recorded = _recorded_contract(teacher_env_config)
    default = ImitationConfig()
    changes = {}
    for key in fields:
        if key not in recorded or not hasattr(env_config, key):
            continue
        mine, theirs = getattr(env_config, key), recorded[key]
        unset = key not in given if given is not None else _same(mine, getattr(default, key))
        if unset and not _same(mine, theirs):
            changes[key] = tuple(theirs) if isinstance(theirs, list) else theirs
    return (dataclasses.replace(env_config, **changes) if changes else env_config), sorted(changes)


def teacher_env_flags(teacher_env_config: dict, fields: tuple[str, ...] = TEACHER_CONTRACT_FIELDS) -> list[str]:
    """CLI overrides (--env.NAME VALUE) that set a trainer's env to the teacher's contract settings
    that differ from the ImitationConfig default (e.g. a from-scratch row beside distilled ones)."""
    from warp_sim.envs.config import ImitationConfig

    default = ImitationConfig()
    flags: list[str] = []
    for key, value in sorted(_recorded_contract(teacher_env_config).items()):
        if key not in fields or not hasattr(default, key) or _same(value, getattr(default, key)):
            continue
        name = key.replace("_", "-")
        if isinstance(value, bool):
            flags.append(f"--env.{name}" if value else f"--env.no-{name}")
        elif isinstance(value, (list, tuple)):
            flags += [f"--env.{name}", *map(str, value)]
        else:
            flags += [f"--env.{name}", str(value)]
    return flags


def check_teacher_env(path, teacher_env_config: dict, env_config,
                      fields: tuple[str, ...] = TEACHER_CONTRACT_FIELDS) -> None:
    """A ValueError naming the teacher file and each contract field whose value differs between
    the teacher's recorded env config and the student's env (``env_config``, an
    ImitationConfig); fields the teacher does not record are not compared (but a missing
    residual_clamp is 0, as ImitationConfig.from_dict reads it)."""
    recorded = _recorded_contract(teacher_env_config)
    ours = env_config.to_dict() if hasattr(env_config, "to_dict") else dict(env_config)
    diffs = []
    for key in fields:
        if key not in recorded or key not in ours:
            continue
        theirs, mine = recorded[key], ours[key]
        if not _same(theirs, mine):
            diffs.append(f"env_config.{key} is {theirs!r} in the teacher, {mine!r} here "
                         f"(--env.{key.replace('_', '-')})")
    if diffs:
        raise ValueError(f"{path}: the teacher was trained in another env: " + "; ".join(diffs))


def load_primitive_stack(checkpoint_paths: list, device="cpu") -> PrimitiveStack:
    """The frozen primitives of training checkpoints (MLP actors), each with the exact (float64)
    observation normalizer it was trained with."""
    actors, norms = [], []
    for path in checkpoint_paths:
        ckpt = read_checkpoint(path, map_location="cpu")
        if ckpt.get("actor_kind", "mlp") != "mlp":
            raise ValueError(f"{path}: field 'actor_kind' is {ckpt['actor_kind']!r}; a primitive is an MLP actor")
        meta = _meta_from_checkpoint(ckpt, path)
        actors.append(_build_actor(path, meta, ckpt["ppo"]["actor"]))
        if meta["normalize_obs"]:
            norm = RunningNormalizer(meta["obs_dim"])
            norm.load_state_dict(ckpt["ppo"]["obs_normalizer"])
        else:
            norm = _Identity()
        norms.append(norm)
    return PrimitiveStack(actors, norms).to(device)
