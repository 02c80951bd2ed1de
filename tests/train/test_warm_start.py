"""Warm starts (train/warm_start.py): export from a checkpoint, the file as a policy, a new run
started from it, and the errors that name the file and field."""

import dataclasses
import json

import pytest
import torch

from fake_tracking_env import FakeTrackingEnv, tiny_config
from train.config import NetworkConfig
from train.policy import load_policy
from train.runner import Runner
from train.warm_start import export_warm_start, read_warm_start


def _runner(out_dir, iterations, **run_fields):
    torch.manual_seed(7)
    env = FakeTrackingEnv(64)
    cfg = tiny_config(out_dir, num_worlds=64, max_iterations=iterations, checkpoint_every=1, **run_fields)
    return Runner(env, cfg)


@pytest.fixture
def trained(tmp_path):
    runner = _runner(tmp_path / "first", 3)
    runner.learn()
    return runner, tmp_path / "first" / "latest.pt"


@pytest.mark.parametrize("dtype, atol", [(torch.float32, 0.0), (torch.bfloat16, 1e-2)])
def test_export_holds_both_networks_normalizers_and_counts(trained, tmp_path, dtype, atol):
    runner, latest = trained
    path = export_warm_start(latest, tmp_path / "warm.safetensors", dtype=dtype)
    meta, parts = read_warm_start(path)
    assert meta["iteration"] == 3 and meta["samples"] == 3 * 16 * 64
    assert meta["learning_rate"] == pytest.approx(runner.ppo.learning_rate)
    for name in ("actor", "critic"):
        ours = getattr(runner.ppo, name).state_dict()
        assert parts[name].keys() == ours.keys()
        for k, v in ours.items():
            assert parts[name][k].dtype == dtype
            torch.testing.assert_close(parts[name][k].float(), v.float(), atol=atol, rtol=atol)
    for name in ("obs_normalizer", "value_normalizer"):
        for k, v in getattr(runner.ppo, name).state_dict().items():
            assert torch.equal(parts[name][k], v), (name, k)  # float64, exact
    # the same file is a policy: its actor acts like the run's (fp32: exactly)
    policy = load_policy(path)
    obs = torch.randn(5, runner.env.obs_dim)
    with torch.no_grad():
        expected = runner.ppo.actor(runner.ppo.obs_normalizer.normalize(obs))
    torch.testing.assert_close(policy(obs), expected, atol=10 * atol + 1e-5, rtol=10 * atol + 1e-5)
    # and strips to the act-only file that ships, acting the same
    from train.policy import export_policy
    shipped = export_policy(path, tmp_path / "policy.safetensors", dtype=dtype)
    from safetensors.torch import load_file
    assert not any(k.startswith(("critic.", "value_normalizer.")) for k in load_file(str(shipped)))
    torch.testing.assert_close(load_policy(shipped)(obs), policy(obs), atol=0.0, rtol=0.0)


def test_a_new_run_starts_from_it(trained, tmp_path):
    first, latest = trained
    warm = export_warm_start(latest, tmp_path / "warm.safetensors", dtype=torch.float32)
    second = _runner(tmp_path / "second", 3, init_from=str(warm))
    # iteration 3 reached: learn() loads the warm start, then says that nothing would train
    with pytest.raises(ValueError, match=r"warm\.safetensors: the warm start is at iteration 3, "
                                         r"RunConfig\.max_iterations is 3: nothing would train"):
        second.learn()
    assert second.iteration == 3 and second.samples == first.samples
    for name in ("actor", "critic"):
        for (k, a), b in zip(getattr(first.ppo, name).state_dict().items(),
                             getattr(second.ppo, name).state_dict().values()):
            assert torch.equal(a, b), (name, k)
    assert torch.equal(first.ppo.obs_normalizer.var, second.ppo.obs_normalizer.var)
    assert second.ppo.learning_rate == pytest.approx(first.ppo.learning_rate)
    # and it trains on from there: two more iterations, counts continued, logs from iteration 4
    third = _runner(tmp_path / "third", 5, init_from=str(warm))
    third.learn()
    assert third.iteration == 5 and third.samples == 5 * 16 * 64
    rows = [json.loads(x) for x in (tmp_path / "third" / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [4, 5]
    assert not torch.equal(third.ppo.actor.state_dict()["net.0.weight"], first.ppo.actor.state_dict()["net.0.weight"])


def test_errors_name_the_file_and_field(trained, tmp_path):
    _, latest = trained
    warm = export_warm_start(latest, tmp_path / "warm.safetensors")
    # a different network
    torch.manual_seed(7)
    cfg = tiny_config(tmp_path / "other", num_worlds=64, max_iterations=4, init_from=str(warm))
    cfg = dataclasses.replace(cfg, network=NetworkConfig(actor_hidden=(32,), critic_hidden=(64, 64)))
    with pytest.raises(ValueError, match=r"warm\.safetensors: field 'warm_start\.network\.actor_hidden'"):
        Runner(FakeTrackingEnv(64), cfg).learn()
    # a policy file is not a warm start
    from train.policy import export_policy
    policy = export_policy(latest, tmp_path / "policy.safetensors")
    with pytest.raises(ValueError, match=r"policy\.safetensors: metadata field 'warm_start' missing"):
        read_warm_start(policy)
    with pytest.raises(FileNotFoundError, match="nope.safetensors"):
        read_warm_start(tmp_path / "nope.safetensors")


def test_cli_writes_a_warm_start(trained, tmp_path, capsys):
    from train import export_policy as cli
    _, latest = trained
    out = tmp_path / "warm.safetensors"
    cli.main([str(latest), str(out), "--warm-start", "--dtype", "fp32"])
    meta, parts = read_warm_start(out)
    assert meta["iteration"] == 3 and parts["critic"] and "wrote" in capsys.readouterr().out


# ---------------------------------------------------------------------------- from an act-only policy
def _policy_file(latest, tmp_path):
    from train.policy import export_policy
    return export_policy(latest, tmp_path / "policy.safetensors", dtype=torch.float32)


def test_a_run_starts_from_a_policy_file_with_a_fresh_critic(trained, tmp_path):
    first, latest = trained
    policy = _policy_file(latest, tmp_path)
    # the loaded state, before any training
    second = _runner(tmp_path / "second", 3, init_from=str(policy), critic_warmup=2)
    fresh = _runner(tmp_path / "fresh", 0)  # same seed: the critic a new run starts with
    second.warm_start(policy)
    assert second.iteration == 3 and second.samples == first.samples and second.actor_frozen_until == 5
    for (k, a), b in zip(first.ppo.actor.state_dict().items(), second.ppo.actor.state_dict().values()):
        assert torch.equal(a, b), k
    for (k, a), b in zip(fresh.ppo.critic.state_dict().items(), second.ppo.critic.state_dict().values()):
        assert torch.equal(a, b), k
    # the observation statistics are the policy's (stored as float32), counted as its samples
    torch.testing.assert_close(second.ppo.obs_normalizer.mean, first.ppo.obs_normalizer.mean, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(second.ppo.obs_normalizer.var, first.ppo.obs_normalizer.var, atol=1e-6, rtol=1e-6)
    assert float(second.ppo.obs_normalizer.count) == first.samples
    assert second.ppo.learning_rate == pytest.approx(second.cfg.ppo.learning_rate)


def test_critic_warmup_freezes_the_actor_and_survives_a_resume(trained, tmp_path):
    first, latest = trained
    policy = _policy_file(latest, tmp_path)
    start_actor = {k: v.clone() for k, v in first.ppo.actor.state_dict().items()}
    fresh_critic = _runner(tmp_path / "fresh", 0).ppo.critic.state_dict()["net.0.weight"].clone()
    # 3 -> 4 (one warm-up iteration), killed, resumed to 5 (the second): the actor is unchanged
    warm = _runner(tmp_path / "warm", 4, init_from=str(policy), critic_warmup=2)
    warm.learn()
    ckpt = torch.load(tmp_path / "warm" / "latest.pt", weights_only=True)
    assert ckpt["actor_frozen_until"] == 5
    resumed = _runner(tmp_path / "warm", 5, init_from=str(policy), critic_warmup=2, resume=True)
    resumed.learn()
    assert resumed.iteration == 5 and resumed.actor_frozen_until == 5
    for k, v in resumed.ppo.actor.state_dict().items():
        assert torch.equal(v, start_actor[k]), k
    assert not torch.equal(resumed.ppo.critic.state_dict()["net.0.weight"], fresh_critic)
    rows = [json.loads(x) for x in (tmp_path / "warm" / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [4, 5]
    assert all(r["loss/surrogate"] == 0.0 and r["loss/value"] > 0.0 for r in rows)
    # after the warm-up the actor learns
    on = _runner(tmp_path / "on", 6, init_from=str(policy), critic_warmup=2)
    on.learn()
    assert not torch.equal(on.ppo.actor.state_dict()["net.0.weight"], start_actor["net.0.weight"])


def test_policy_file_errors_name_the_file_and_field(trained, tmp_path):
    _, latest = trained
    policy = _policy_file(latest, tmp_path)
    torch.manual_seed(7)
    cfg = tiny_config(tmp_path / "other", num_worlds=64, max_iterations=4, init_from=str(policy))
    other_net = dataclasses.replace(cfg, network=NetworkConfig(actor_hidden=(32,), critic_hidden=(64, 64)))
    with pytest.raises(ValueError, match=r"policy\.safetensors: field 'policy\.network\.actor_hidden'"):
        Runner(FakeTrackingEnv(64), other_net).learn()
    # a policy has no critic: another critic size is fine
    other_critic = dataclasses.replace(cfg, network=NetworkConfig(actor_hidden=(64, 64), critic_hidden=(32,)))
    Runner(FakeTrackingEnv(64), other_critic).learn()
    other_mode = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, action_mode="residual"))
    with pytest.raises(ValueError, match=r"policy\.safetensors: field 'policy\.env_config\.action_mode' is 'phc'"):
        Runner(FakeTrackingEnv(64), other_mode).learn()
    from train.warm_start import read_init_source
    with pytest.raises(FileNotFoundError, match="nope.safetensors"):
        read_init_source(tmp_path / "nope.safetensors")


# ---------------------------------------------------------------------------- the training-clip record
def test_the_trained_clips_travel_through_checkpoints_exports_and_warm_starts(trained, tmp_path):
    from safetensors.torch import save_file

    from eval.imitation import trained_overlap
    from train.policy import read_safetensors_with_meta

    first, latest = trained
    names = sorted(first.env.clip_names)
    ckpt = torch.load(latest, weights_only=True)
    assert ckpt["trained_clips"] == names and ckpt["trained_clips_partial"] is False
    policy_path = _policy_file(latest, tmp_path)
    policy = load_policy(policy_path)
    assert policy.meta["trained_clips"] == names
    assert trained_overlap(policy, [names[0], "unseen"]) == {"clips": 1, "of": 2, "partial": False}
    # a run from it on other clips holds both sets
    torch.manual_seed(7)
    env = FakeTrackingEnv(64)
    env.clip_names = ["other"] + env.clip_names[1:]
    second = Runner(env, tiny_config(tmp_path / "second", num_worlds=64, max_iterations=4,
                                     init_from=str(policy_path)))
    second.learn()
    assert second.trained_clips == sorted(set(names) | {"other"}) and not second.trained_clips_partial
    # from a file with no record (the policy shipped before it): the list is marked partial
    meta, tensors = read_safetensors_with_meta(policy_path)
    meta.pop("trained_clips")
    bare = tmp_path / "bare.safetensors"
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(bare), metadata={"policy": json.dumps(meta)})
    third = _runner(tmp_path / "third", 4, init_from=str(bare))
    third.learn()
    assert third.trained_clips == names and third.trained_clips_partial
    assert trained_overlap(load_policy(bare), names) is None
    exported = load_policy(_policy_file(tmp_path / "third" / "latest.pt", tmp_path / "third"))
    assert trained_overlap(exported, names[:2]) == {"clips": 2, "of": 2, "partial": True}
