"""PULSE (train/pulse.py, train/distill_pulse.py): shapes, loss formulas against numpy, online
distillation of a small frozen teacher, prior sampling, export round trip, exact resume."""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from fake_tracking_env import FakeTrackingEnv, tiny_config
from train.config import RunConfig
from train.distill_pulse import DistillConfig, PulseConfig, PulseDistiller
from train.policy import export_policy, load_teacher
from train.pulse import (PulseNetConfig, PulseNets, export_pulse, gaussian_kl, latent_regu, load_pulse, quantize,
                         vq_losses)
from train.runner import Runner


class SelfGoalEnv(FakeTrackingEnv):
    """FakeTrackingEnv with a self / goal split: the target velocity plays the self obs (it is
    all the decoder sees), the position error the goal (it must pass through z)."""

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.obs_layout = {"goal": slice(0, 2), "self": slice(2, 4)}


def _teacher(tmp_path):
    """A tiny random-weight actor (last layer scaled up so its actions are not all ~0), exported."""
    torch.manual_seed(5)
    runner = Runner(FakeTrackingEnv(8), tiny_config(tmp_path / "teacher_run", num_worlds=8))
    with torch.no_grad():
        runner.ppo.actor.net[-1].weight.normal_(0.0, 0.5)
    runner.save()
    return export_policy(tmp_path / "teacher_run" / "latest.pt", tmp_path / "teacher.safetensors")


def _cfg(out, iterations, resume=False, checkpoint_every=0, step_layout="fused", net=None, log_every=1, **distill):
    d = dict(horizon=8, minibatch_size=128, mini_epochs=2, learning_rate=3e-3)
    d.update(distill)
    net = {**dict(latent_dim=4, encoder_hidden=(32, 32), prior_hidden=(32,), decoder_hidden=(32, 32)), **(net or {})}
    return PulseConfig(
        net=PulseNetConfig(**net),
        distill=DistillConfig(**d),
        run=RunConfig(num_worlds=32, device="cpu", precision="fp32", checkpoint_every=checkpoint_every,
                      max_iterations=iterations, resume=resume, out=str(out), step_layout=step_layout,
                      log_every=log_every))


def _distill(out, teacher_path, iterations, **kw):
    torch.manual_seed(11)
    env = SelfGoalEnv(32)
    d = PulseDistiller(env, load_teacher(teacher_path), _cfg(out, iterations, **kw))
    d.learn()
    return d


@pytest.fixture(scope="module")
def teacher_path(tmp_path_factory):
    return _teacher(tmp_path_factory.mktemp("teacher"))


def test_shapes_and_residual_form():
    torch.manual_seed(0)
    cfg = PulseNetConfig(latent_dim=5, encoder_hidden=(16,), prior_hidden=(16,), decoder_hidden=(16, 16))
    nets = PulseNets(10, 3, slice(0, 6), cfg)
    x = torch.randn(7, 10)
    mu, lv = nets.posterior(x)
    assert mu.shape == lv.shape == (7, 5)
    assert nets.prior(nets.self_part(x))[0].shape == (7, 5)
    assert nets.decode(nets.self_part(x), mu).shape == (7, 3)
    assert PulseNetConfig().latent_dim == 32 and len(PulseNetConfig().decoder_hidden) == 6
    # the residual form adds the prior mean to the same encoder output
    res = PulseNets(10, 3, slice(0, 6), PulseNetConfig(**{**cfg.__dict__, "encoder_residual": True}))
    res.load_state_dict(nets.state_dict())
    mu_r, lv_r = res.posterior(x)
    assert torch.allclose(mu_r, mu + nets.prior(nets.self_part(x))[0]) and torch.equal(lv_r, lv)
    # log-variances clamped to [-5, 2]
    with torch.no_grad():
        nets.encoder.net[-1].bias.fill_(100.0)
    assert nets.posterior(x)[1].max().item() == 2.0
    with pytest.raises(ValueError, match="self obs slice"):
        PulseNets(10, 3, slice(4, 12), cfg)


def test_kl_matches_numpy():
    rng = np.random.default_rng(0)
    mq, lq, mp, lp = (rng.normal(size=(4, 3)) for _ in range(4))
    ref = np.zeros(4)
    for b in range(4):
        for j in range(3):
            vq, vp = np.exp(lq[b, j]), np.exp(lp[b, j])
            ref[b] += np.log(np.sqrt(vp) / np.sqrt(vq)) + (vq + (mq[b, j] - mp[b, j]) ** 2) / (2 * vp) - 0.5
    got = gaussian_kl(*(torch.tensor(a) for a in (mq, lq, mp, lp))).numpy()
    np.testing.assert_allclose(got, ref, rtol=1e-10)
    same = torch.tensor(mq)
    assert torch.allclose(gaussian_kl(same, same * 0, same, same * 0), torch.zeros(4, dtype=torch.float64))


def test_regu_matches_numpy_and_skips_episode_starts():
    rng = np.random.default_rng(1)
    mu = rng.normal(size=(4, 2, 3))  # (T, B, L)
    first = np.zeros((4, 2), dtype=bool)
    first[2, 0] = True  # world 0 starts a new episode at step 2: pair (1, 2) of world 0 is skipped
    pairs = [((mu[t, b] - mu[t - 1, b]) ** 2).sum() for t in range(1, 4) for b in range(2) if not first[t, b]]
    assert len(pairs) == 5
    got = latent_regu(torch.tensor(mu), torch.tensor(first), "paper").item()
    assert abs(got - np.mean(pairs)) < 1e-12
    # the code's form: ||mu_t - 0.99 mu_{t-1}||, also not at an episode's second step; the masked
    # pairs count as zeros in the mean over all 6 pairs, as the code zeroes them and averages
    code = [np.linalg.norm(mu[t, b] - 0.99 * mu[t - 1, b]) for t in range(1, 4) for b in range(2)
            if not first[t, b] and not first[t - 1, b]]
    assert len(code) == 4
    assert abs(latent_regu(torch.tensor(mu), torch.tensor(first), "code").item() - np.sum(code) / 6) < 1e-12


def test_beta_schedule():
    d = DistillConfig(beta_anneal_start=100, beta_anneal_end=300)
    assert d.beta(0) == d.beta(100) == 0.01 and d.beta(300) == d.beta(10**9) == 0.001
    assert abs(d.beta(200) - 0.0055) < 1e-12
    default = DistillConfig()  # the PULSE code's epochs 2500..5000 of 98,304 samples
    assert (default.beta_anneal_start, default.beta_anneal_end) == (245_760_000, 491_520_000)
    with pytest.raises(ValueError, match="action_loss"):
        DistillConfig(action_loss="l1")


def test_distillation_reduces_action_loss(tmp_path, teacher_path):
    d = _distill(tmp_path, teacher_path, 25)
    rows = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 25
    for key in ("loss/action", "loss/kl", "loss/regu", "beta", "samples_per_s"):
        assert key in rows[0], key
    first, last = rows[0]["loss/action"], np.mean([r["loss/action"] for r in rows[-3:]])
    print("action loss", first, "->", last)
    assert last < 0.3 * first, (first, last)  # at least a 70 % drop
    # the student acted in the env: its episodes ended and were counted
    assert d.iteration == 25 and d.samples == 25 * 8 * 32


def test_export_load_round_trip_and_prior_sampling(tmp_path, teacher_path):
    d = _distill(tmp_path / "run", teacher_path, 3)
    ckpt = tmp_path / "run" / "latest.pt"
    fp32 = load_pulse(ckpt)
    bf16 = load_pulse(export_pulse(ckpt, tmp_path / "pulse.safetensors"))
    exact = load_pulse(export_pulse(ckpt, tmp_path / "pulse32.safetensors", dtype=torch.float32))
    assert not list(tmp_path.glob("*.tmp"))
    obs = torch.randn(16, 4, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        ref = d.act_deterministic(obs)
    assert torch.allclose(fp32(obs), ref, atol=1e-6)
    assert torch.allclose(exact(obs), ref, atol=1e-6)
    scale = ref.abs().max().item()
    assert (bf16(obs) - ref).abs().max().item() < 0.03 * scale
    mu, lv = exact.encode(obs)
    assert mu.shape == lv.shape == (16, 4)
    self_obs = obs[:, 2:4]
    mu_p, lv_p = exact.prior(self_obs)
    assert torch.allclose(exact.decode(self_obs, mu), ref, atol=1e-6)
    a1 = exact.sample_action(self_obs, torch.Generator().manual_seed(9), noise_scale=1.0)
    a2 = exact.sample_action(self_obs, torch.Generator().manual_seed(9), noise_scale=1.0)
    a3 = exact.sample_action(self_obs, torch.Generator().manual_seed(10), noise_scale=1.0)
    assert torch.equal(a1, a2) and not torch.equal(a1, a3)
    assert torch.allclose(exact.sample_action(self_obs, torch.Generator().manual_seed(9), 0.0),
                          exact.decode(self_obs, mu_p))
    with pytest.raises(ValueError, match="self_obs has 4 features"):
        exact.prior(obs)
    clips = sorted(d.env.clip_names)  # the training record travels to the checkpoint and the exports
    assert fp32.meta["trained_clips"] == bf16.meta["trained_clips"] == clips and not bf16.meta["trained_clips_partial"]
    broken = torch.load(ckpt, weights_only=True)
    del broken["obs_normalizer"]["var"]
    torch.save(broken, tmp_path / "broken.pt")
    for read in (load_pulse, lambda p: export_pulse(p, tmp_path / "b.safetensors")):
        with pytest.raises(ValueError, match=r"broken\.pt: field 'obs_normalizer.var' missing"):
            read(tmp_path / "broken.pt")
    with pytest.raises(ValueError, match="metadata field 'pulse' missing"):
        load_pulse(teacher_path)


def test_non_finite_weights_and_negative_variances_name_the_field(tmp_path, teacher_path):
    from safetensors.torch import load_file, save_file

    _distill(tmp_path / "run", teacher_path, 1)
    ckpt = torch.load(tmp_path / "run" / "latest.pt", weights_only=True)
    name = next(iter(ckpt["nets"]))
    ckpt["nets"][name].view(-1)[0] = float("nan")
    torch.save(ckpt, tmp_path / "nan.pt")
    with pytest.raises(ValueError, match=rf"nan\.pt: field '{name}' holds 1 non-finite"):
        load_pulse(tmp_path / "nan.pt")
    export = export_pulse(tmp_path / "run" / "latest.pt", tmp_path / "good.safetensors")
    tensors = load_file(str(export))
    tensors["obs_var"] = tensors["obs_var"].clone()
    tensors["obs_var"][2] = -0.5
    from safetensors import safe_open

    with safe_open(str(export), "pt") as f:
        meta = f.metadata()
    stale_digest = dict(meta)
    del meta["sha256"]  # a hand edit that rewrote the digest too; with the old one it is refused as damaged
    save_file(tensors, str(tmp_path / "stale.safetensors"), metadata=stale_digest)
    with pytest.raises(ValueError, match=r"stale\.safetensors: tensor data does not match metadata field 'sha256'"):
        load_pulse(tmp_path / "stale.safetensors")
    save_file(tensors, str(tmp_path / "neg.safetensors"), metadata=meta)
    with pytest.raises(ValueError, match=r"neg\.safetensors: field 'obs_var' holds negative values"):
        load_pulse(tmp_path / "neg.safetensors")


def test_resume_with_another_step_layout_says_so(tmp_path, teacher_path, capsys):
    _distill(tmp_path, teacher_path, 2, checkpoint_every=2)
    capsys.readouterr()
    _distill(tmp_path, teacher_path, 3, checkpoint_every=1, resume=True, step_layout="compact")
    assert "[pulse] note:" in capsys.readouterr().out
    _distill(tmp_path, teacher_path, 4, checkpoint_every=1, resume=True, step_layout="compact")
    assert "--step-layout" not in capsys.readouterr().out


def test_resume_with_other_distill_settings_says_which(tmp_path, teacher_path, capsys):
    _distill(tmp_path, teacher_path, 2, checkpoint_every=2, action_loss="squared_l2")
    capsys.readouterr()
    _distill(tmp_path, teacher_path, 3, checkpoint_every=1, resume=True)  # the default, "l2"
    out = capsys.readouterr().out
    assert "distill.action_loss = 'squared_l2', this run uses 'l2'" in out and "learning_rate" not in out
    _distill(tmp_path, teacher_path, 4, checkpoint_every=1, resume=True)
    assert "distill." not in capsys.readouterr().out


def test_resume_continues_to_the_same_numbers(tmp_path, teacher_path):
    straight = _distill(tmp_path / "straight", teacher_path, 4, checkpoint_every=2)
    _distill(tmp_path / "split", teacher_path, 2, checkpoint_every=2)
    resumed = _distill(tmp_path / "split", teacher_path, 4, checkpoint_every=2, resume=True)
    assert resumed.iteration == 4 and resumed.samples == straight.samples
    for (name, a), b in zip(straight.nets.state_dict().items(), resumed.nets.state_dict().values()):
        assert torch.equal(a, b), name
    assert torch.equal(straight.obs_normalizer.var, resumed.obs_normalizer.var)
    assert torch.equal(straight.env.pos, resumed.env.pos)
    rows = lambda p: [json.loads(x) for x in (p / "metrics.jsonl").read_text().splitlines()]  # noqa: E731
    a, b = rows(tmp_path / "straight"), rows(tmp_path / "split")
    assert [r["iteration"] for r in b] == [1, 2, 3, 4]
    for key in ("loss/action", "loss/kl", "loss/regu", "mean_reward"):
        assert [r[key] for r in a] == [r[key] for r in b], key


def test_killed_between_log_lines_resumes_to_the_same_log(tmp_path, teacher_path, monkeypatch):
    from fake_tracking_env import Killed, kill_after_save

    straight = _distill(tmp_path / "straight", teacher_path, 6, checkpoint_every=2, log_every=3)
    restore = kill_after_save(monkeypatch, PulseDistiller, 4)  # right after a checkpoint between log lines
    with pytest.raises(Killed):
        _distill(tmp_path / "split", teacher_path, 6, checkpoint_every=2, log_every=3)
    restore()
    _distill(tmp_path / "split", teacher_path, 6, checkpoint_every=2, log_every=3, resume=True)
    rows = lambda p: [json.loads(x) for x in (p / "metrics.jsonl").read_text().splitlines()]  # noqa: E731
    a, b = rows(tmp_path / "straight"), rows(tmp_path / "split")
    assert straight.iteration == 6 and [r["iteration"] for r in a] == [r["iteration"] for r in b] == [3, 6]
    for key in ("mean_reward", "episodes", "mean_episode_length", "mean_episode_return", "success"):
        assert [r[key] for r in a] == [r[key] for r in b], key


def test_killed_after_a_log_line_logs_each_iteration_once(tmp_path, teacher_path, monkeypatch):
    import train.distill_pulse
    from fake_tracking_env import Killed, kill_after_log

    _distill(tmp_path / "straight", teacher_path, 4, checkpoint_every=2)
    restore = kill_after_log(monkeypatch, train.distill_pulse, 3, torn_line='{"itera')
    with pytest.raises(Killed):
        _distill(tmp_path / "split", teacher_path, 4, checkpoint_every=2)
    restore()
    _distill(tmp_path / "split", teacher_path, 4, checkpoint_every=2, resume=True)
    rows = lambda p: [json.loads(x) for x in (p / "metrics.jsonl").read_text().splitlines()]  # noqa: E731
    a, b = rows(tmp_path / "straight"), rows(tmp_path / "split")
    assert [r["iteration"] for r in b] == [1, 2, 3, 4]
    for key in ("loss/action", "loss/kl", "mean_reward"):
        assert [r[key] for r in a] == [r[key] for r in b], key


def test_bad_inputs_name_the_field(tmp_path, teacher_path):
    env = FakeTrackingEnv(8)  # no "self" entry in its obs_layout
    with pytest.raises(ValueError, match="self_obs_key"):
        PulseDistiller(env, load_teacher(teacher_path), _cfg(tmp_path, 1))
    with pytest.raises(ValueError, match="resume"):
        _distill(tmp_path / "none", teacher_path, 1, resume=True)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    for field, value in (("init_from", "warm.safetensors"), ("compile", True), ("profile_iteration", 3)):
        cfg = _cfg(tmp_path / "unused", 1)
        setattr(cfg.run, field, value)
        with pytest.raises(ValueError, match=f"RunConfig.{field} is .*does not use it"):
            PulseDistiller(SelfGoalEnv(8), load_teacher(teacher_path), cfg)
    with pytest.raises(ValueError, match="junk.pt"):
        load_pulse(tmp_path / "junk.pt")


def test_mining_reweights_clips(tmp_path, teacher_path):
    torch.manual_seed(11)
    env = SelfGoalEnv(32)
    cfg = _cfg(tmp_path, 2)
    cfg.run.eval_every = 1
    cfg.mining.enabled = True
    seen = []

    def evaluator(policy):  # stands in for ClipEvaluator: clips 1 and 3 fail
        seen.append(policy(torch.zeros(2, 4)).shape)
        return {"succ": 0.5, "failed": torch.tensor([False, True, False, True])}

    d = PulseDistiller(env, load_teacher(teacher_path), cfg, evaluator=evaluator)
    d.learn()
    assert seen == [(2, 2), (2, 2)]
    assert torch.equal(env.clip_weight_calls[-1] > 0, torch.tensor([False, True, False, True]))
    rows = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["mining/q_hard_clips"] == ["clip1", "clip3"] and rows[-1]["eval/succ"] == 0.5
    assert "mining" in torch.load(tmp_path / "latest.pt", weights_only=True)


def test_cli_trains_and_exports(tmp_path, teacher_path, monkeypatch):
    import warp_sim.envs
    from train import distill_pulse

    from train import imitate

    monkeypatch.setattr(warp_sim.envs, "ImitationEnv", lambda motions, n, device, config, seed, step_layout: SelfGoalEnv(n))
    loaded = []
    monkeypatch.setattr(imitate, "load_training_motions", lambda path, split, device: loaded.append(split) or path)
    out, export = tmp_path / "run", tmp_path / "pulse.safetensors"
    distill_pulse.main(["--teacher", str(teacher_path), "--motions", "m.npz", "--out", str(out),
                        "--num-worlds", "16", "--device", "cpu", "--precision", "fp32", "--max-iterations", "2",
                        "--time-limit", "60", "--distill.horizon", "4", "--distill.minibatch-size", "32",
                        "--distill.mini-epochs", "1", "--distill.regu-form", "code", "--net.latent-dim", "3",
                        "--net.encoder-hidden", "8", "--net.prior-hidden", "8", "--net.decoder-hidden", "8",
                        "--export", str(export)])
    config = json.loads((out / "config.json").read_text())
    assert config["distill"]["regu_form"] == "code" and config["net"]["latent_dim"] == 3
    assert config["teacher"] == str(teacher_path) and config["split"] == "train" and loaded == ["train"]
    assert len((out / "metrics.jsonl").read_text().splitlines()) == 2
    model = load_pulse(export)
    assert model.latent_dim == 3 and model(torch.zeros(5, 4)).shape == (5, 2)
    # eval.imitation takes either PULSE file and acts with z = mu_e
    from eval import imitation
    from train.pulse import PulseModel, is_pulse_file

    assert is_pulse_file(export) and is_pulse_file(out / "latest.pt")
    assert not is_pulse_file(teacher_path) and not is_pulse_file(tmp_path / "missing.pt")
    for path in (export, out / "latest.pt"):
        loaded = imitation.load_any_policy(str(path), "cpu")
        assert isinstance(loaded, PulseModel)
        obs = torch.randn(3, 4, generator=torch.Generator().manual_seed(1))
        torch.testing.assert_close(loaded(obs), model(obs), atol=1e-2, rtol=1e-2)


def test_time_limit_stops_with_a_checkpoint(tmp_path, teacher_path):
    import time

    t0 = time.monotonic()
    cfg = _cfg(tmp_path, 0)
    cfg.run.time_limit = 2.0
    d = PulseDistiller(SelfGoalEnv(32), load_teacher(teacher_path), cfg)
    record = d.learn()
    assert record["stop_reason"] == "time_limit" and d.iteration >= 2
    assert time.monotonic() - t0 < 3.0
    assert torch.load(tmp_path / "latest.pt", weights_only=True)["iteration"] == d.iteration


# ---------------------------------------------------------------------------- latent forms (seed C.3)
def test_quantize_matches_numpy_nearest_code():
    rng = np.random.default_rng(4)
    e = rng.normal(size=(5, 3, 12))  # (..., L) with 4 parts of 3
    codebook = rng.normal(size=(7, 3))
    e_q, codes = quantize(torch.tensor(e), torch.tensor(codebook), 4)
    assert e_q.shape == e.shape and codes.shape == (5, 3, 4)
    parts = e.reshape(5, 3, 4, 3)
    ref_codes = np.argmin(((parts[..., None, :] - codebook) ** 2).sum(-1), axis=-1)
    np.testing.assert_array_equal(codes.numpy(), ref_codes)
    np.testing.assert_allclose(e_q.numpy(), codebook[ref_codes].reshape(e.shape), rtol=0, atol=0)


def test_vq_losses_hand_computed():
    codebook = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
    e = torch.tensor([[0.2, 0.1, 0.9, 0.6]], requires_grad=True)  # parts (0.2, 0.1) -> code 0, (0.9, 0.6) -> code 1
    book = codebook.clone().requires_grad_(True)
    cb, commit = vq_losses(e, book, 2)
    want = 0.2**2 + 0.1**2 + 0.1**2 + 0.4**2  # ||e - e_q||^2 summed over the latent, one sample
    assert abs(cb.item() - want) < 1e-6 and abs(commit.item() - want) < 1e-6
    (cb + 0.25 * commit).backward()
    # commitment moves e toward its codes, the codebook loss moves the codes toward e
    torch.testing.assert_close(e.grad, 0.25 * 2 * (e.detach() - torch.tensor([[0.0, 0.0, 1.0, 1.0]])))
    torch.testing.assert_close(book.grad, 2 * torch.tensor([[-0.2, -0.1], [0.1, 0.4]]))


def test_sphere_and_vq_latents():
    torch.manual_seed(0)
    x = torch.randn(7, 10)
    small = dict(encoder_hidden=(16,), prior_hidden=(16,), decoder_hidden=(16,))
    sphere = PulseNets(10, 3, slice(0, 6), PulseNetConfig(latent_dim=5, latent="sphere", **small))
    assert sphere.prior is None and not any(n.startswith("prior.") for n in sphere.state_dict())
    e, z = sphere.encode_point(x)
    torch.testing.assert_close(z.norm(dim=-1), torch.ones(7))
    torch.testing.assert_close(z, e / e.norm(dim=-1, keepdim=True))
    z_rand = sphere.sample_prior_latent(x[:, :6], torch.Generator().manual_seed(1))
    torch.testing.assert_close(z_rand.norm(dim=-1), torch.ones(7))
    with pytest.raises(ValueError, match="no Gaussian posterior"):
        sphere.posterior(x)

    vq = PulseNets(10, 3, slice(0, 6), PulseNetConfig(latent_dim=8, latent="vq", vq_partitions=4, vq_codebook_size=6,
                                                      **small))
    assert tuple(vq.codebook.shape) == (6, 2)
    e, z = vq.encode_point(x)
    codes = quantize(e.detach(), vq.codebook.detach(), 4)[1]
    torch.testing.assert_close(z.detach(), vq.codebook.detach()[codes].reshape(7, 8))
    # straight-through: the decoder's gradient reaches the encoder as if z were e, not the codebook
    w = torch.randn(7, 8)
    (z * w).sum().backward()
    assert vq.codebook.grad is None or not vq.codebook.grad.any()
    e2 = vq.encoder(x).detach().requires_grad_(True)
    (e2 + (vq.codebook[codes].reshape(7, 8) - e2).detach()).mul(w).sum().backward()
    torch.testing.assert_close(e2.grad, w)
    z_rand = vq.sample_prior_latent(x[:, :6], torch.Generator().manual_seed(2))
    rows = z_rand.reshape(7, 4, 2)
    assert all(any(torch.equal(r, c) for c in vq.codebook.detach()) for r in rows.reshape(-1, 2))
    for bad, match in ((dict(latent="gauss"), "latent must be"), (dict(latent="vq", vq_partitions=3), "divide"),
                       (dict(latent="sphere", encoder_residual=True), "encoder_residual")):
        with pytest.raises(ValueError, match=match):
            PulseNetConfig(latent_dim=8, **bad)
    with pytest.raises(ValueError, match="vq_commitment"):
        DistillConfig(vq_commitment=-1.0)


@pytest.mark.parametrize("latent", ["sphere", "vq"])
def test_ablation_latents_distill_export_and_sample(tmp_path, teacher_path, latent):
    net = dict(latent=latent, latent_dim=4 if latent == "sphere" else 8, vq_partitions=4, vq_codebook_size=16)
    torch.manual_seed(11)
    d = PulseDistiller(SelfGoalEnv(32), load_teacher(teacher_path), _cfg(tmp_path / "run", 25, net=net))
    d.learn()
    rows = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    first, last = rows[0]["loss/action"], np.mean([r["loss/action"] for r in rows[-3:]])
    print(latent, "action loss", first, "->", last, "vq", rows[-1]["loss/vq"])
    assert last < 0.5 * first, (first, last)  # a bottleneck without noise still learns the teacher
    assert all(r["loss/kl"] == 0.0 for r in rows)
    assert (rows[-1]["loss/vq"] > 0.0) == (latent == "vq")
    model = load_pulse(export_pulse(tmp_path / "run" / "latest.pt", tmp_path / "p.safetensors", dtype=torch.float32))
    obs = torch.randn(16, 4, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        ref = d.act_deterministic(obs)
    torch.testing.assert_close(model(obs), ref, atol=1e-6, rtol=1e-6)
    assert model.meta["latent"] == latent
    a1 = model.sample_action(obs[:, 2:4], torch.Generator().manual_seed(9))
    a2 = model.sample_action(obs[:, 2:4], torch.Generator().manual_seed(9))
    assert torch.equal(a1, a2) and a1.shape == (16, 2) and torch.isfinite(a1).all()
    with pytest.raises(ValueError, match="no learned prior"):
        model.prior(obs[:, 2:4])
    # L_regu smooths the latent the decoder reads: the projected z of "sphere", e of "vq"
    seq = torch.randn(6, 5, 4, generator=torch.Generator().manual_seed(4)) * 3.0
    first = torch.zeros(6, 5, dtype=torch.bool)
    terms = d.losses(seq, torch.zeros(6, 5, 2), first, beta=0.0)
    with torch.no_grad():
        e, z = d.nets.encode_point(d.normalize(seq))
    smoothed = z if latent == "sphere" else e
    torch.testing.assert_close(terms["regu"], latent_regu(smoothed.float(), first, d.dcfg.regu_form))
    assert not torch.allclose(latent_regu(z.float(), first), latent_regu(e.float(), first))


def test_teacher_from_another_env_is_refused(tmp_path, teacher_path, monkeypatch):
    """The teacher's labels mean something only in its own physics and observations: a student
    env with other ones is an error naming the file and each field (the whole contract, action
    mode included, for a run that goes on from a policy; the distillation relabels actions)."""
    import warp_sim.envs
    from train import distill_pulse, imitate
    from train.policy import TEACHER_ENV_FIELDS, check_teacher_env
    from warp_sim.envs.config import ImitationConfig

    recorded = load_teacher(teacher_path).env_config
    assert recorded["action_mode"] == "phc"
    check_teacher_env(teacher_path, recorded, ImitationConfig())  # the same env: no error
    check_teacher_env(teacher_path, {}, ImitationConfig(action_mode="residual"))  # nothing recorded
    with pytest.raises(ValueError, match=r"teacher.safetensors: .*env_config.action_mode is 'phc' in the teacher, "
                                         r"'residual' here \(--env.action-mode\); env_config.substeps is 4"):
        check_teacher_env(teacher_path, recorded, ImitationConfig(action_mode="residual", substeps=2))
    check_teacher_env(teacher_path, recorded, ImitationConfig(action_mode="residual"), fields=TEACHER_ENV_FIELDS)
    monkeypatch.setattr(warp_sim.envs, "ImitationEnv", lambda *a, **k: pytest.fail("the env was built"))
    monkeypatch.setattr(imitate, "load_training_motions", lambda path, split, device: path)
    with pytest.raises(ValueError, match="env_config.substeps is 4 in the teacher, 2 here"):
        distill_pulse.main(["--teacher", str(teacher_path), "--motions", "m.npz", "--out", str(tmp_path / "r"),
                            "--device", "cpu", "--env.substeps", "2"])


class RelabelEnv(SelfGoalEnv):
    """SelfGoalEnv with a stand-in for ImitationEnv.relabel_actions (recorded, and visibly
    different from its input)."""

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.relabelled = []

    def relabel_actions(self, actions, mapping):
        self.relabelled.append(dict(mapping))
        return actions * 0.5 + 0.25


def test_student_env_takes_the_teachers_settings_left_at_their_defaults(tmp_path, teacher_path, monkeypatch, capsys):
    """A teacher trained with residual actions and zero_out_far (a PHC+ export): the student's env
    takes zero_out_far where the command left it at the default, and says so, but acts in its own
    action mode ("phc", absolute targets), the teacher's labels relabelled to the same PD
    targets; the from-scratch ablation row gets the same settings as CLI overrides. A run that goes
    on from such a policy (adopt_teacher_env's whole contract) takes its action mode too."""
    import tyro

    import train.policy as policy
    import warp_sim.envs
    from train import distill_pulse, imitate
    from train.policy import TEACHER_ENV_FIELDS, adopt_teacher_env, teacher_env_flags
    from warp_sim.envs.config import ImitationConfig

    real_load = policy.load_teacher
    teacher_env = {**real_load(teacher_path).env_config, "action_mode": "residual", "zero_out_far": True}

    def load_residual_teacher(path, device="cpu", **kw):
        teacher = real_load(path, device, **kw)
        teacher.env_config = dict(teacher_env)
        return teacher

    cfg, adopted = adopt_teacher_env(teacher_env, ImitationConfig())
    assert adopted == ["action_mode", "zero_out_far"] and cfg.action_mode == "residual" and cfg.zero_out_far
    kept, adopted = adopt_teacher_env(teacher_env, ImitationConfig(substeps=2))  # set on purpose: kept
    assert kept.substeps == 2 and "substeps" not in adopted
    # a teacher from before the residual clamp (the shipped imitator) trained without one
    old = {k: v for k, v in teacher_env.items() if k != "residual_clamp"}
    cfg_old, adopted = adopt_teacher_env(old, ImitationConfig())
    assert "residual_clamp" in adopted and cfg_old.residual_clamp == 0.0
    assert "--env.residual-clamp" in teacher_env_flags(old)
    assert teacher_env_flags(teacher_env) == ["--env.action-mode", "residual", "--env.zero-out-far"]
    flags = teacher_env_flags(teacher_env, fields=TEACHER_ENV_FIELDS)
    assert flags == ["--env.zero-out-far"]
    parsed = tyro.cli(distill_pulse.DistillArgs, args=["--teacher", "t", "--motions", "m", *flags])
    assert parsed.env.action_mode == "phc" and parsed.env.zero_out_far

    monkeypatch.setattr(policy, "load_teacher", load_residual_teacher)
    envs = []
    monkeypatch.setattr(warp_sim.envs, "ImitationEnv",
                        lambda motions, n, device, config, seed, step_layout: envs.append(RelabelEnv(n)) or envs[-1])
    monkeypatch.setattr(imitate, "load_training_motions", lambda path, split, device: path)
    out = tmp_path / "run"
    distill_pulse.main(["--teacher", str(teacher_path), "--motions", "m.npz", "--out", str(out), "--num-worlds", "16",
                        "--device", "cpu", "--precision", "fp32", "--max-iterations", "1", "--distill.horizon", "4",
                        "--distill.minibatch-size", "32", "--net.latent-dim", "3", "--net.encoder-hidden", "8",
                        "--net.prior-hidden", "8", "--net.decoder-hidden", "8"])
    printed = capsys.readouterr().out
    assert "the student's env takes the teacher's zero_out_far = True" in printed
    assert "the teacher acts in action mode 'residual', the student in 'phc'" in printed
    env = json.loads((out / "config.json").read_text())["env"]
    assert env["action_mode"] == "phc" and env["zero_out_far"] is True
    assert len(envs[0].relabelled) == 4 and envs[0].relabelled[0]["action_mode"] == "residual"  # every step's label

    # the labels in the buffer are the relabelled teacher actions of the visited obs
    teacher = load_residual_teacher(teacher_path)
    d = PulseDistiller(RelabelEnv(8), teacher, dataclasses.replace(_cfg(tmp_path / "d", 1), env=ImitationConfig()))
    d.obs = d.env.reset()
    d.collect_rollout()
    torch.testing.assert_close(d.buf_teacher, teacher(d.buf_obs.reshape(-1, d.env.obs_dim)).reshape(d.buf_teacher.shape)
                               * 0.5 + 0.25)
    # a student that acts as the teacher does: no relabelling
    same = PulseDistiller(RelabelEnv(8), teacher, dataclasses.replace(_cfg(tmp_path / "e", 1),
                                                                      env=ImitationConfig(action_mode="residual")))
    same.obs = same.env.reset()
    same.collect_rollout()
    assert same.teacher_mapping is None and not same.env.relabelled
    # called from code (no command line): a value equal to the default counts as not given
    assert adopt_teacher_env(teacher_env, ImitationConfig(), given=None)[1] == ["action_mode", "zero_out_far"]
    assert adopt_teacher_env(teacher_env, ImitationConfig(), given={"action_mode"})[1] == ["zero_out_far"]


def test_resume_keeps_the_students_action_mapping(tmp_path, teacher_path, monkeypatch, capsys):
    """A distillation that acts in another mode than its teacher (here residual, the teacher phc)
    resumes in its own mode without the flag, and a resume with another one is refused, naming
    the checkpoint: its decoder learned one mapping."""
    import warp_sim.envs
    from train import distill_pulse, imitate

    monkeypatch.setattr(warp_sim.envs, "ImitationEnv",
                        lambda motions, n, device, config, seed, step_layout: RelabelEnv(n))
    monkeypatch.setattr(imitate, "load_training_motions", lambda path, split, device: path)
    out = tmp_path / "run"
    base = ["--teacher", str(teacher_path), "--motions", "m.npz", "--out", str(out), "--num-worlds", "16",
            "--device", "cpu", "--precision", "fp32", "--distill.horizon", "4", "--distill.minibatch-size", "32",
            "--net.latent-dim", "3", "--net.encoder-hidden", "8", "--net.prior-hidden", "8",
            "--net.decoder-hidden", "8", "--checkpoint-every", "1"]
    distill_pulse.main([*base, "--max-iterations", "1", "--env.action-mode", "residual"])
    assert "the teacher acts in action mode 'phc', the student in 'residual'" in capsys.readouterr().out
    distill_pulse.main([*base, "--max-iterations", "2", "--resume"])
    assert "the run takes action_mode = 'residual'" in capsys.readouterr().out
    assert json.loads((out / "config.json").read_text())["env"]["action_mode"] == "residual"
    with pytest.raises(ValueError, match=r"latest.pt: field env_config: .*action_mode is 'residual' there, 'direct'"):
        distill_pulse.main([*base, "--max-iterations", "3", "--resume", "--env.action-mode", "direct"])


def test_quantize_picks_the_same_codes_under_bf16_autocast():
    rng = np.random.default_rng(7)
    e = torch.tensor(rng.normal(size=(256, 16)), dtype=torch.float32)
    book = torch.tensor(rng.normal(size=(64, 2)), dtype=torch.float32)
    ref = quantize(e, book, 8)[1]
    with torch.autocast(device_type="cpu", dtype=torch.bfloat16):
        got = quantize(e, book, 8)[1]
    assert torch.equal(got, ref)


def _vq_distiller(out, teacher_path, iterations, **distill):
    net = dict(latent="vq", latent_dim=8, vq_partitions=4, vq_codebook_size=16)
    torch.manual_seed(11)
    return PulseDistiller(SelfGoalEnv(32), load_teacher(teacher_path), _cfg(out, iterations, net=net, **distill))


@pytest.mark.parametrize("restart_after", [0, 1])
def test_vq_dead_codes_restart_at_encoder_outputs(tmp_path, teacher_path, restart_after):
    d = _vq_distiller(tmp_path, teacher_path, 1, vq_restart_after=restart_after)
    with torch.no_grad():
        d.nets.codebook[1:] = 100.0  # out of the encoder's reach: only code 0 is ever picked
    d.learn()
    book = d.nets.codebook.detach()
    row = json.loads((tmp_path / "metrics.jsonl").read_text().splitlines()[-1])
    assert row["vq_used"] == pytest.approx(1 / 16)
    if not restart_after:
        assert row["vq_restarted"] == 0.0 and bool((book[1:] == 100.0).all())
        assert d.code_idle.tolist() == [0] + [1] * 15
        return
    assert row["vq_restarted"] == 15.0 and d.code_idle.tolist() == [0] * 16
    # every restarted code is one part of the (updated) encoder's output for a state of the rollout
    with torch.no_grad():
        parts = d.nets.encoder(d.normalize(d.buf_obs.reshape(-1, d.env.obs_dim))).reshape(-1, 2)
    dist = (book[1:, None, :] - parts[None]).abs().amax(-1).min(dim=1).values
    assert dist.max().item() < 1e-6, dist
    state = d.optimizer.state[d.nets.codebook]
    assert not state["exp_avg"][1:].any() and not state["exp_avg_sq"][1:].any()
    assert state["exp_avg"][0].any()  # the code in use keeps its moments


def test_vq_resume_continues_to_the_same_numbers(tmp_path, teacher_path):
    def run(out, iterations, resume=False):
        d = _vq_distiller(out, teacher_path, iterations, checkpoint_every=2, resume=resume)
        if not resume:
            with torch.no_grad():
                d.nets.codebook[4:] = 100.0
        d.learn()
        return d

    straight = run(tmp_path / "straight", 4)
    run(tmp_path / "split", 2)
    resumed = run(tmp_path / "split", 4, resume=True)
    for (name, a), b in zip(straight.nets.state_dict().items(), resumed.nets.state_dict().values()):
        assert torch.equal(a, b), name
    assert torch.equal(straight.code_idle, resumed.code_idle)
    rows = lambda p: [json.loads(x) for x in (p / "metrics.jsonl").read_text().splitlines()]  # noqa: E731
    a, b = rows(tmp_path / "straight"), rows(tmp_path / "split")
    assert sum(r["vq_restarted"] for r in a) > 0
    for key in ("loss/action", "loss/vq", "vq_used", "vq_restarted"):
        assert [r[key] for r in a] == [r[key] for r in b], key


def test_loss_terms_are_kl_of_posterior_to_prior_and_weighted_sum(tmp_path, teacher_path, monkeypatch):
    """losses(): KL(q || prior) with the posterior first (gaussian_kl is not symmetric), the
    reparameterised z = mu_e + exp(lv_e / 2) * eps, and loss = action + beta * kl + alpha * regu."""
    torch.manual_seed(3)
    d = PulseDistiller(SelfGoalEnv(32), load_teacher(teacher_path), _cfg(tmp_path, 1, alpha=0.5))
    T, B = 4, 512
    obs, teacher = torch.randn(T, B, 4), torch.randn(T, B, 2)
    first = torch.zeros(T, B, dtype=torch.bool)
    nets = d.nets
    with torch.no_grad():
        x = d.normalize(obs)
        mu_p, lv_p = nets.prior(nets.self_part(x))
        mu_e, lv_e = nets.posterior(x, prior_mu=mu_p)
    terms = d.losses(obs, teacher, first, beta=0.25)
    kl = gaussian_kl(mu_e, lv_e, mu_p, lv_p).mean()
    assert not torch.isclose(kl, gaussian_kl(mu_p, lv_p, mu_e, lv_e).mean(), rtol=1e-3)  # the order matters here
    assert torch.isclose(terms["kl"], kl, rtol=1e-5), (terms["kl"], kl)
    expected = terms["action"] + 0.25 * terms["kl"] + terms["vq"] + 0.5 * terms["regu"]
    assert torch.isclose(terms["loss"], expected, rtol=1e-6), (terms["loss"], expected)
    # the noise of z: a posterior of log-variance -2 (std 0.37) gives z - mu of std 0.37, not exp(-2)
    seen = {}
    real_decode = nets.decode

    def spy(s, z):
        seen["z"] = z.detach().clone()
        return real_decode(s, z)

    monkeypatch.setattr(nets, "posterior", lambda x, prior_mu=None: (torch.zeros(*x.shape[:-1], 4),
                                                                      torch.full((*x.shape[:-1], 4), -2.0)))
    monkeypatch.setattr(nets, "decode", spy)
    d.losses(obs, teacher, first, beta=0.25)
    std = float(seen["z"].std())
    assert abs(std - math.exp(-1.0)) < 0.02, std
