"""The no-distillation ablation (train/pulse_scratch.py): PULSE's networks as a PPO actor on the
fake tracking env: the latent is sampled in training and not in evaluation, the KL term trains
the prior, it learns, exports and reloads as a PULSE model, and resumes to the same numbers."""

import json

import numpy as np
import pytest
import torch

from fake_tracking_env import FakeTrackingEnv
from train.config import PPOConfig, RunConfig
from train.pulse import PulseNetConfig, export_pulse, gaussian_kl, is_pulse_file, load_pulse
from train.pulse_scratch import BottleneckConfig, BottleneckRunner, PulseScratchConfig


class SelfGoalEnv(FakeTrackingEnv):
    """The target velocity is the self obs, the position error the goal (it reaches the decoder
    only through z)."""

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.obs_layout = {"goal": slice(0, 2), "self": slice(2, 4)}


def _cfg(out, iterations, beta=0.01, resume=False, checkpoint_every=0, worlds=256):
    return PulseScratchConfig(
        net=PulseNetConfig(latent_dim=4, encoder_hidden=(64,), prior_hidden=(32,), decoder_hidden=(64, 64)),
        bottleneck=BottleneckConfig(beta_start=beta, beta_end=beta),
        ppo=PPOConfig(horizon=16, minibatch_size=1024, mini_epochs=4, learning_rate=1e-3, action_log_std=-1.0),
        critic_hidden=(64, 64),
        run=RunConfig(num_worlds=worlds, device="cpu", precision="fp32", checkpoint_every=checkpoint_every,
                      max_iterations=iterations, resume=resume, out=str(out)))


def _train(out, iterations, **kw):
    torch.manual_seed(0)
    runner = BottleneckRunner(SelfGoalEnv(kw.get("worlds", 256)), _cfg(out, iterations, **kw))
    runner.learn()
    return runner


def _rows(path):
    return [json.loads(x) for x in (path / "metrics.jsonl").read_text().splitlines()]


def test_latent_sampled_in_training_not_in_evaluation(tmp_path):
    runner = BottleneckRunner(SelfGoalEnv(8), _cfg(tmp_path, 1, worlds=8))
    with torch.no_grad():
        runner.ppo.actor.nets.encoder.net[-1].bias[4:].fill_(0.0)  # sigma_e ~ 1: the samples differ visibly
    obs = torch.randn(8, 4, generator=torch.Generator().manual_seed(1))
    x = runner.ppo.normalize_obs(obs)
    with torch.no_grad():
        a, b = runner.ppo.actor(x), runner.ppo.actor(x)
        nets = runner.ppo.actor.nets
        mean = nets.decode(nets.self_part(x), nets.posterior(x)[0])
    assert not torch.allclose(a, b)
    torch.testing.assert_close(runner.act_deterministic(obs), mean)
    torch.testing.assert_close(runner.act_deterministic(obs), runner.act_deterministic(obs))
    assert runner.ppo.actor.sample_latent  # restored after the evaluation
    with torch.no_grad():  # the KL term is the Gaussian KL of posterior and prior
        mu_p, lv_p = nets.prior(nets.self_part(x))
        mu_e, lv_e = nets.posterior(x)
        torch.testing.assert_close(runner.ppo.actor.kl(x), gaussian_kl(mu_e, lv_e, mu_p, lv_p))
    with pytest.raises(ValueError, match="net.latent must be 'vae'"):
        PulseScratchConfig(net=PulseNetConfig(latent="sphere"))
    with pytest.raises(ValueError, match="self_obs_key"):
        BottleneckRunner(FakeTrackingEnv(8), _cfg(tmp_path, 1, worlds=8))


def test_the_update_re_evaluates_the_policy_at_the_rollouts_z(tmp_path):
    """The rollout's eps is stored (the public code's z_noise): with the weights unchanged the
    update's log-probabilities are the rollout's exactly (ratio 1, approximate KL 0), where a
    fresh z draw would make them differ by the bottleneck's noise."""
    from train.ppo import gaussian_log_prob

    runner = BottleneckRunner(SelfGoalEnv(32), _cfg(tmp_path, 1, worlds=32))
    with torch.no_grad():
        runner.ppo.actor.nets.encoder.net[-1].bias[4:].fill_(0.0)  # sigma_e ~ 1: z draws differ visibly
    ppo, env = runner.ppo, runner.env
    obs = env.reset()
    for _ in range(3):
        actions = ppo.act(obs)
        obs, reward, done, info = env.step(actions)
        ppo.process_step(reward, done, info)
    s, log_std = ppo.storage, ppo.cfg.action_log_std
    assert s.actor_noise.shape == (16, 32, 4) and s.actor_noise[:3].abs().sum() > 0
    with torch.no_grad():
        stored = gaussian_log_prob(s.actions[:3], ppo._actor_mean(s.obs_norm[:3].reshape(96, 4),
                                                                   s.actor_noise[:3].reshape(96, 4)).reshape(3, 32, 2),
                                   log_std)
        fresh = gaussian_log_prob(s.actions[:3], ppo._actor_mean(s.obs_norm[:3].reshape(96, 4), None).reshape(3, 32, 2),
                                  log_std)
    torch.testing.assert_close(stored, s.log_prob[:3], rtol=0, atol=1e-5)
    assert (fresh - s.log_prob[:3]).abs().mean() > 0.1  # what the ratio measured before


@pytest.mark.parametrize("beta", [0.0, 0.01])
def test_kl_term_alone_trains_the_prior(tmp_path, beta):
    runner = _train(tmp_path, 2, beta=beta, worlds=64)
    prior_moved = any(not torch.equal(p, q) for p, q in zip(
        runner.ppo.actor.nets.prior.parameters(),
        BottleneckRunner(SelfGoalEnv(64), _cfg(tmp_path / "fresh", 0, worlds=64)).ppo.actor.nets.prior.parameters()))
    assert prior_moved == (beta > 0.0)
    rows = _rows(tmp_path)
    assert all(r["bottleneck/beta"] == pytest.approx(beta) for r in rows)
    assert all(np.isfinite(r["bottleneck/kl"]) and r["bottleneck/kl"] >= 0.0 for r in rows)


def test_learns_through_the_bottleneck(tmp_path):
    # the plain MLP actor's bar (tests/train/test_ppo_learning.py: + 0.3 in 30 iterations). Seen:
    # 0.41 -> 0.96 with the rollout's z re-used in the update, 0.41 -> 0.58 when every forward
    # drew a new one (the ratio then measured two z draws, not the update).
    _train(tmp_path, 30, beta=0.001)
    rows = _rows(tmp_path)
    first = np.mean([r["mean_reward"] for r in rows[:3]])
    last = np.mean([r["mean_reward"] for r in rows[-3:]])
    print("mean reward", first, "->", last, "success", rows[-1]["success"])
    assert last > first + 0.3, (first, last)


def test_export_and_load_as_a_pulse_model(tmp_path):
    from train.policy import load_policy

    runner = _train(tmp_path / "run", 3, worlds=64)
    ckpt = tmp_path / "run" / "latest.pt"
    assert is_pulse_file(ckpt)
    obs = torch.randn(16, 4, generator=torch.Generator().manual_seed(3))
    ref = runner.act_deterministic(obs)
    for model in (load_pulse(ckpt), load_pulse(export_pulse(ckpt, tmp_path / "p.safetensors", dtype=torch.float32))):
        torch.testing.assert_close(model(obs), ref, atol=1e-6, rtol=1e-6)
        a = model.sample_action(obs[:, 2:4], torch.Generator().manual_seed(2))
        assert a.shape == (16, 2) and torch.isfinite(a).all()
    with pytest.raises(ValueError, match="actor_kind"):
        load_policy(ckpt)


def test_resume_continues_to_the_same_numbers(tmp_path):
    straight = _train(tmp_path / "straight", 4, checkpoint_every=2, worlds=64)
    _train(tmp_path / "split", 2, checkpoint_every=2, worlds=64)
    resumed = _train(tmp_path / "split", 4, checkpoint_every=2, resume=True, worlds=64)
    for (name, a), b in zip(straight.ppo.actor.state_dict().items(), resumed.ppo.actor.state_dict().values()):
        assert torch.equal(a, b), name
    a, b = _rows(tmp_path / "straight"), _rows(tmp_path / "split")
    for key in ("loss/surrogate", "bottleneck/kl", "mean_reward"):
        assert [r[key] for r in a] == [r[key] for r in b], key
    other = _cfg(tmp_path / "split", 5, resume=True, worlds=64)
    other.net.latent_dim = 3
    with pytest.raises(ValueError, match="net_meta"):
        BottleneckRunner(SelfGoalEnv(64), other).learn()


def test_cli_trains_and_exports(tmp_path, monkeypatch):
    import warp_sim.envs
    from train import imitate, pulse_scratch

    monkeypatch.setattr(warp_sim.envs, "ImitationEnv", lambda motions, n, device, config, seed, step_layout: SelfGoalEnv(n))
    monkeypatch.setattr(imitate, "load_training_motions", lambda path, split, device: path)
    out, export = tmp_path / "run", tmp_path / "pulse_rl.safetensors"
    pulse_scratch.main(["--motions", "m.npz", "--out", str(out), "--num-worlds", "16", "--device", "cpu",
                        "--precision", "fp32", "--max-iterations", "2", "--ppo.horizon", "4",
                        "--ppo.minibatch-size", "32", "--ppo.mini-epochs", "1", "--net.latent-dim", "3",
                        "--net.encoder-hidden", "8", "--net.prior-hidden", "8", "--net.decoder-hidden", "8",
                        "--critic-hidden", "8", "--bottleneck.beta-start", "0.05", "--export", str(export)])
    config = json.loads((out / "config.json").read_text())
    assert config["net"]["latent_dim"] == 3 and config["bottleneck"]["beta_start"] == 0.05
    assert config["critic_hidden"] == [8]
    assert config["ppo"]["lr_schedule"] == "adaptive"  # train.imitate's PPO (the ratio is the policy's)
    rows = _rows(out)
    assert len(rows) == 2
    model = load_pulse(export)
    assert model.latent_dim == 3 and model(torch.zeros(5, 4)).shape == (5, 2)


def test_cli_resume_keeps_the_runs_env_settings(tmp_path, monkeypatch, capsys):
    """Resumed without its --env flags and --num-worlds, the run builds the env it started with."""
    import warp_sim.envs
    from train import imitate, pulse_scratch

    built = []

    def fake_env(motions, n, device, config, seed, step_layout):
        built.append((n, config.action_mode, config.residual_clamp))
        return SelfGoalEnv(n)

    monkeypatch.setattr(warp_sim.envs, "ImitationEnv", fake_env)
    monkeypatch.setattr(imitate, "load_training_motions", lambda path, split, device: path)
    out = tmp_path / "run"
    small = ["--motions", "m.npz", "--out", str(out), "--device", "cpu", "--precision", "fp32", "--ppo.horizon", "4",
             "--ppo.minibatch-size", "32", "--ppo.mini-epochs", "1", "--net.latent-dim", "3", "--net.encoder-hidden",
             "8", "--net.prior-hidden", "8", "--net.decoder-hidden", "8", "--critic-hidden", "8"]
    pulse_scratch.main(small + ["--num-worlds", "16", "--max-iterations", "1", "--env.action-mode", "residual",
                                "--env.residual-clamp", "0.5"])
    pulse_scratch.main(small + ["--max-iterations", "2", "--resume"])
    assert built == [(16, "residual", 0.5)] * 2
    assert "[pulse_scratch] the run takes num_worlds = 16, action_mode = 'residual', residual_clamp = 0.5" \
        in capsys.readouterr().out


def _rank_worker(rank, port, out_dir, result_dir):
    import os

    from train import distributed

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE="2",
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    assert distributed.init("cpu") == "cpu"
    try:
        torch.manual_seed(50 + rank)
        runner = BottleneckRunner(SelfGoalEnv(32), _cfg(out_dir, 3, worlds=32))
        runner.learn()
        torch.save({"actor": runner.ppo.actor.state_dict(), "critic": runner.ppo.critic.state_dict(),
                    "rollout_obs": runner.ppo.storage.obs_norm.clone(), "samples": runner.samples},
                   f"{result_dir}/rank{rank}.pt")
    finally:
        distributed.shutdown()


def test_two_ranks_hold_identical_networks(tmp_path):
    """torchrun's path with gloo: the KL term is part of each rank's loss, whose gradients are
    averaged, so both ranks end with the same actor (prior included) and critic."""
    import socket

    import torch.multiprocessing as mp

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    mp.spawn(_rank_worker, args=(port, str(tmp_path / "run"), str(tmp_path)), nprocs=2, join=True)
    r0, r1 = (torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in range(2))
    for part in ("actor", "critic"):
        for key in r0[part]:
            assert torch.equal(r0[part][key], r1[part][key]), (part, key)
    assert (r0["rollout_obs"] - r1["rollout_obs"]).abs().max() > 0.1
    assert r0["samples"] == 3 * 2 * 32 * 16
    assert [r["iteration"] for r in _rows(tmp_path / "run")] == [1, 2, 3]
