"""Act-only export (safetensors, bf16 actor) and loading, and the errors for bad files."""

import json
import re

import pytest
import torch

from fake_tracking_env import FakeTrackingEnv, tiny_config
from train.policy import export_policy, load_policy
from train.runner import Runner


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    torch.manual_seed(0)
    env = FakeTrackingEnv(128)
    runner = Runner(env, tiny_config(out, num_worlds=128, max_iterations=8))
    runner.learn()
    return runner, out / "latest.pt"


def _obs(n=64):
    return torch.randn(n, 4, generator=torch.Generator().manual_seed(7))


def test_checkpoint_policy_matches_training_actor(trained):
    runner, ckpt = trained
    policy = load_policy(ckpt, expect_obs_dim=4)
    assert (policy.obs_dim, policy.act_dim) == (4, 2)
    assert policy.env_config["k_pos"] == 100.0 and policy.meta["kind"] == "ppo-mlp"
    obs = _obs()
    with torch.no_grad():
        ref = runner.ppo.actor(runner.ppo.normalize_obs(obs))
    out = policy(obs)
    assert out.dtype == torch.float32 and out.shape == (64, 2)
    assert torch.allclose(out, ref, atol=1e-6)


def test_export_round_trip_bf16_close_to_fp32(trained, tmp_path):
    _, ckpt = trained
    path = export_policy(ckpt, tmp_path / "policy.safetensors")
    assert not list(tmp_path.glob("*.tmp"))
    exported = load_policy(path, expect_obs_dim=4)
    fp32 = load_policy(ckpt)
    assert exported.meta["samples"] == fp32.meta["samples"] > 0
    assert exported.meta["actor_hidden"] == [64, 64]
    obs = _obs()
    a_bf16, a_fp32 = exported(obs), fp32(obs)
    assert a_bf16.dtype == torch.float32
    # bf16 keeps 8 mantissa bits (relative rounding 2^-9 per weight); through two hidden layers
    # the output error stays below 2 % of the output scale
    scale = a_fp32.abs().max().item()
    assert scale > 0.05
    assert (a_bf16 - a_fp32).abs().max().item() < 0.02 * scale
    assert not torch.equal(a_bf16, a_fp32)  # the weights really were rounded
    fp32_export = load_policy(export_policy(ckpt, tmp_path / "fp32.safetensors", dtype=torch.float32))
    assert torch.allclose(fp32_export(obs), a_fp32, atol=1e-5)


def test_obs_size_mismatch_names_file_and_field(trained, tmp_path):
    _, ckpt = trained
    path = export_policy(ckpt, tmp_path / "p.safetensors")
    for p in (ckpt, path):
        with pytest.raises(ValueError, match=r"obs_dim.*934") as err:
            load_policy(p, expect_obs_dim=934)
        assert p.name in str(err.value)


def test_truncated_and_corrupt_files_name_the_file(trained, tmp_path):
    _, ckpt = trained
    data = ckpt.read_bytes()
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(data[: len(data) // 2])
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all")
    export = export_policy(ckpt, tmp_path / "good.safetensors").read_bytes()
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes(export[: len(export) - 100])
    for p in (truncated, garbage, cut):
        with pytest.raises(ValueError) as err:
            load_policy(p)
        assert p.name in str(err.value)
    with pytest.raises(ValueError, match="garbage.pt"):
        export_policy(garbage, tmp_path / "x.safetensors")


def test_missing_fields_and_foreign_files(trained, tmp_path):
    _, ckpt_path = trained
    ckpt = torch.load(ckpt_path, weights_only=True)
    not_ckpt = tmp_path / "tensor.pt"
    torch.save({"weights": torch.zeros(3)}, not_ckpt)
    with pytest.raises(ValueError, match=r"tensor\.pt.*'kind'"):
        load_policy(not_ckpt)
    del ckpt["ppo"]["obs_normalizer"]
    no_norm = tmp_path / "no_norm.pt"
    torch.save(ckpt, no_norm)
    with pytest.raises(ValueError, match=r"no_norm\.pt.*ppo\.obs_normalizer"):
        load_policy(no_norm)

    from safetensors.torch import save_file

    good = load_policy(ckpt_path)
    tensors = {f"actor.{k}": v for k, v in good.actor.state_dict().items()}
    tensors.pop("actor.net.2.weight")
    meta = dict(good.meta)
    tensors["obs_mean"], tensors["obs_var"] = torch.zeros(4), torch.ones(4)
    missing = tmp_path / "missing.safetensors"
    save_file(tensors, str(missing), metadata={"policy": json.dumps(meta)})
    with pytest.raises(ValueError, match=r"missing\.safetensors.*actor\.net\.2\.weight"):
        load_policy(missing)
    no_meta = tmp_path / "no_meta.safetensors"
    save_file({"obs_mean": torch.zeros(4)}, str(no_meta))
    with pytest.raises(ValueError, match=r"no_meta\.safetensors.*'policy'"):
        load_policy(no_meta)
    wrong_norm = tmp_path / "wrong_norm.safetensors"
    tensors = {f"actor.{k}": v for k, v in good.actor.state_dict().items()}
    tensors["obs_mean"], tensors["obs_var"] = torch.zeros(5), torch.ones(5)
    save_file(tensors, str(wrong_norm), metadata={"policy": json.dumps(meta)})
    with pytest.raises(ValueError, match=r"wrong_norm\.safetensors.*obs_mean"):
        load_policy(wrong_norm)


def test_non_finite_weights_and_negative_variances_name_the_field(trained, tmp_path):
    """A NaN weight or a negative variance loads into a policy whose every action is NaN: refused
    with the file and the field, in checkpoints and exports alike."""
    _, ckpt_path = trained
    export = export_policy(ckpt_path, tmp_path / "good.safetensors")
    from safetensors.torch import load_file, save_file

    meta = {"policy": json.dumps(load_policy(export).meta)}
    for field, value, message in (("actor.net.2.weight", float("nan"), r"'actor\.net\.2\.weight' holds 1 non-finite"),
                                  ("obs_mean", float("inf"), r"'obs_mean' holds 1 non-finite"),
                                  ("obs_var", -1.0, r"'obs_var' holds negative values")):
        tensors = load_file(str(export))
        tensors[field] = tensors[field].clone()
        tensors[field].view(-1)[1] = value
        bad = tmp_path / f"bad_{field}.safetensors"
        save_file(tensors, str(bad), metadata=meta)
        with pytest.raises(ValueError, match=rf"bad_{field}\.safetensors: field {message}"):
            load_policy(bad)
    ckpt = torch.load(ckpt_path, weights_only=True)
    ckpt["ppo"]["actor"]["net.0.bias"][0] = float("nan")
    torch.save(ckpt, tmp_path / "nan.pt")
    for read in (load_policy, lambda p: export_policy(p, tmp_path / "x.safetensors")):
        with pytest.raises(ValueError, match=r"nan\.pt: field 'actor\.net\.0\.bias' holds 1 non-finite"):
            read(tmp_path / "nan.pt")


def test_header_fields_of_the_wrong_type_name_the_field(trained, tmp_path):
    """A hand-edited header: a string where a number belongs is named with the file and field
    (it failed in int() or deep in the env's construction)."""
    _, ckpt_path = trained
    for edit, message in ((lambda c: c.update(obs_dim="abc"), r"field 'obs_dim' is 'abc', expected an integer"),
                          (lambda c: c["network"].update(actor_hidden="big"),
                           r"field 'network.actor_hidden' is 'big', expected a list"),
                          (lambda c: c["env_config"].update(physics_dt="fast"),
                           r"field 'env_config': ImitationConfig: field 'physics_dt' is 'fast' \(str\), expected a "
                           r"float"),
                          (lambda c: c["env_config"].update(self_collision=1),
                           r"field 'self_collision' is 1 \(int\), expected a bool")):
        ckpt = torch.load(ckpt_path, weights_only=True)
        edit(ckpt)
        torch.save(ckpt, tmp_path / "edited.pt")
        with pytest.raises(ValueError, match=message) as e:
            load_policy(tmp_path / "edited.pt")
        assert "edited.pt" in str(e.value)


def test_recorded_env_config_reads_json_integers_of_float_fields():
    from warp_sim.envs.config import ImitationConfig

    cfg = ImitationConfig.from_dict({"physics_dt": 1, "substeps": 4.0, "k_pos": 100})
    assert cfg.physics_dt == 1.0 and type(cfg.substeps) is int and cfg.substeps == 4
    with pytest.raises(ValueError, match=r"field 'substeps' is 4.5 \(float\), expected a int"):
        ImitationConfig.from_dict({"substeps": 4.5})


def test_flipped_bit_in_an_export_is_refused(trained, tmp_path):
    """safetensors keeps no checksum: a damaged byte in a weight loaded silently as another policy.
    Exports carry the SHA-256 of their tensor bytes; a file that does not match is refused."""
    import hashlib

    from safetensors import safe_open

    _, ckpt = trained
    path = export_policy(ckpt, tmp_path / "policy.safetensors")
    data = bytearray(path.read_bytes())
    header_len = int.from_bytes(data[:8], "little")
    with safe_open(str(path), "pt") as f:
        stored = f.metadata()["sha256"]
    assert stored == hashlib.sha256(data[8 + header_len:]).hexdigest()  # an independent recomputation
    load_policy(path)
    data[8 + header_len + 100] ^= 0x04  # one bit of one weight
    bad = tmp_path / "flipped.safetensors"
    bad.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"flipped\.safetensors: tensor data does not match metadata field "
                                         r"'sha256'.*damaged"):
        load_policy(bad)


def test_an_edited_metadata_field_is_refused(tmp_path, trained):
    import hashlib
    import json

    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    _, ckpt = trained
    path = export_policy(ckpt, tmp_path / "policy.safetensors")
    with safe_open(str(path), "pt") as f:
        meta = f.metadata()
    fields = {k: v for k, v in meta.items() if k not in ("sha256", "sha256_metadata")}
    assert meta["sha256_metadata"] == hashlib.sha256(  # an independent recomputation
        json.dumps(fields, sort_keys=True, separators=(",", ":")).encode()).hexdigest()
    policy_meta = json.loads(meta["policy"])
    policy_meta["env_config"]["residual_clamp"] *= 2  # a plausible value, silently another policy
    edited = dict(meta, policy=json.dumps(policy_meta))
    save_file(load_file(str(path)), str(tmp_path / "edited.safetensors"), metadata=edited)
    with pytest.raises(ValueError, match=r"edited\.safetensors: metadata does not match metadata field "
                                         r"'sha256_metadata'.*edited"):
        load_policy(tmp_path / "edited.safetensors")
    without = {k: v for k, v in meta.items() if k != "sha256_metadata"}  # a file of before the field
    save_file(load_file(str(path)), str(tmp_path / "older.safetensors"), metadata=without)
    load_policy(tmp_path / "older.safetensors")


def test_a_file_that_is_not_safetensors_names_itself(tmp_path):
    for name, data in (("junk.safetensors", b"not a safetensors file at all"),
                       ("cut.safetensors", (40).to_bytes(8, "little") + b'{"a": {"dtype"')):
        (tmp_path / name).write_bytes(data)
        with pytest.raises(ValueError, match=re.escape(name) + ": not a readable safetensors file"):
            load_policy(tmp_path / name)



def test_an_export_in_several_files_reads_as_one(trained, tmp_path):
    """write_safetensors' max_file_bytes: tensors beyond the limit go to shard files beside the
    first file, which lists them with their whole-file digests; every reader is given the first."""
    import json
    import re

    from train.export_policy import main as export_main
    from train.networks import Actor
    from train.policy import export_files, read_safetensors_with_meta, reshard_safetensors, write_safetensors

    _, ckpt = trained
    meta, tensors = read_safetensors_with_meta(export_policy(ckpt, tmp_path / "small.safetensors"))
    # the trained policy with four 256-unit hidden layers (random weights): each of the three
    # 256 x 256 float32 layers is 262 kB, so in files of at most 300 kB it takes three files
    torch.manual_seed(1)
    meta["actor_hidden"] = [256] * 4
    actor = Actor(meta["obs_dim"], meta["act_dim"], (256,) * 4, meta["activation"])
    tensors = {**{f"actor.{k}": v for k, v in actor.state_dict().items()},
               "obs_mean": tensors["obs_mean"], "obs_var": tensors["obs_var"]}
    whole = write_safetensors(tmp_path / "policy.safetensors", tensors, {"policy": json.dumps(meta)})
    limit = 300_000
    split = tmp_path / "split"
    split.mkdir()
    first = reshard_safetensors(whole, split / "policy.safetensors", limit)
    files = export_files(first)
    assert sorted(split.iterdir()) == sorted(files) and len(files) == 3
    assert all(f.stat().st_size <= limit for f in files)
    assert [re.fullmatch(r"policy\.shard(\d)-[0-9a-f]{16}\.safetensors", f.name).group(1) for f in files[1:]] == ["1", "2"]
    meta2, tensors2 = read_safetensors_with_meta(first)
    assert meta2 == meta and tensors2.keys() == tensors.keys()
    assert all(torch.equal(tensors2[k], tensors[k]) for k in tensors)
    obs = _obs()
    assert torch.equal(load_policy(first)(obs), load_policy(whole)(obs))

    # a shard missing, damaged in its header, of another export, given as the file: each named
    shard1 = files[1]
    data = shard1.read_bytes()
    shard1.unlink()
    with pytest.raises(ValueError, match=re.escape(f"policy.safetensors: metadata field 'shards' lists {shard1.name}, "
                                                   "which is missing")):
        load_policy(first)
    # a tensor's dtype edited in the shard's header: its tensor digest still matches, the file's does not
    shard1.write_bytes(data.replace(b'"dtype":"F32"', b'"dtype":"I32"', 1))
    with pytest.raises(ValueError, match=re.escape(shard1.name) + r": SHA-256 .* is not the .* that "
                                         r"policy\.safetensors's metadata field 'shards' records"):
        load_policy(first)
    shard1.write_bytes(data)
    load_policy(first)
    with pytest.raises(ValueError, match=re.escape(shard1.name) + r": a shard of policy\.safetensors"):
        load_policy(shard1)

    # written again in place in other files: new shard names, so the file it replaces still read
    # whole until the new first file was there; then its shards go, and only its own
    (split / "run[1].safetensors").write_bytes(b"not ours")
    (split / "policy.shard.safetensors").write_bytes(b"not a shard name")
    again = reshard_safetensors(first, first, 600_000)
    assert len(export_files(again)) == 2 and not any(f.exists() for f in files[1:])
    assert (split / "run[1].safetensors").exists() and (split / "policy.shard.safetensors").exists()
    # the same path written again in one file (the CLI, --max-file-mb 0): its old shards go
    export_main([str(first), str(first), "--max-file-mb", "0"])
    assert sorted(f.name for f in split.iterdir()) == ["policy.safetensors", "policy.shard.safetensors",
                                                       "run[1].safetensors"]
    meta3, tensors3 = read_safetensors_with_meta(first)
    assert meta3 == meta and all(torch.equal(tensors3[k], tensors[k]) for k in tensors) and len(tensors3) == len(tensors)
    with pytest.raises(ValueError, match=r"tensor 'actor\.net\.2\.weight' alone has 262144 bytes"):
        write_safetensors(tmp_path / "tiny.safetensors", tensors, {"policy": json.dumps(meta)}, max_file_bytes=200_000)
    with pytest.raises(ValueError, match=r"max_file_bytes 5000 leaves no room for tensors"):
        write_safetensors(tmp_path / "tiny.safetensors", tensors, {"policy": json.dumps(meta)}, max_file_bytes=5_000)
    assert not list(tmp_path.glob("tiny*"))
    with pytest.raises(SystemExit):
        export_main([str(first), str(tmp_path / "x.safetensors"), "--max-file-mb", "nan"])
