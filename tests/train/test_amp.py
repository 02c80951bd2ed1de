"""AMP pieces against hand-computed values: discriminator loss terms and gradient penalty on a
linear and a one-hidden-layer discriminator with set weights, style reward formula, replay
buffer fill / keep-probability behaviour."""

import math

import numpy as np
import torch

from train.amp import AMPConfig, Discriminator, ReplayBuffer, discriminator_loss, mix_rewards, style_reward


def _bce(logit, label):
    p = 1.0 / (1.0 + np.exp(-logit))
    return float(np.mean(-(label * np.log(p) + (1 - label) * np.log(1 - p))))


def _linear_disc(w, b, mean, var):
    disc = Discriminator(len(w), hidden=())
    with torch.no_grad():
        disc.logit.weight.copy_(torch.tensor(np.asarray(w)[None], dtype=torch.float32))
        disc.logit.bias.fill_(b)
        disc.normalizer.mean.copy_(torch.tensor(mean, dtype=torch.float64))
        disc.normalizer.var.copy_(torch.tensor(var, dtype=torch.float64))
    return disc


def test_defaults_match_released_config():
    cfg = AMPConfig()
    assert (cfg.logit_reg, cfg.grad_penalty, cfg.weight_decay, cfg.disc_coef) == (0.01, 5.0, 1e-4, 5.0)
    assert (cfg.replay_capacity, cfg.replay_keep_prob, cfg.disc_reward_scale) == (200_000, 0.01, 2.0)
    disc = Discriminator(7)
    assert [m.out_features for m in disc.linear_layers()] == [1024, 512, 1]
    assert isinstance(disc.trunk[1], torch.nn.ReLU)


def test_linear_discriminator_loss_terms_by_hand():
    # D(x) = w . (x - mean) / sqrt(var + eps) + b. Gradient w.r.t. the normalised input is w,
    # so GP = ||w||^2; w.r.t. the raw input it would be ||w / std||^2 (different, since var != 1).
    w, b = np.array([0.5, -1.0, 2.0]), 0.25
    mean, var = np.array([1.0, 0.0, -1.0]), np.array([4.0, 1.0, 0.25])
    disc = _linear_disc(w, b, mean, var)
    demo = np.array([[1.0, 2.0, 0.0], [3.0, -1.0, -1.5]])
    agent = np.array([[0.0, 0.0, 0.0], [2.0, 1.0, -0.5], [-1.0, 0.5, 1.0]])
    cfg = AMPConfig()
    out = discriminator_loss(disc, torch.tensor(demo, dtype=torch.float32), torch.tensor(agent, dtype=torch.float32), cfg)

    std = np.sqrt(var + 1e-5)
    demo_logit = ((demo - mean) / std) @ w + b
    agent_logit = ((agent - mean) / std) @ w + b
    bce_agent, bce_demo = _bce(agent_logit, 0.0), _bce(demo_logit, 1.0)
    w2 = float(w @ w)
    expected = {
        "bce_agent": bce_agent,
        "bce_demo": bce_demo,
        "bce": 0.5 * (bce_agent + bce_demo),
        "logit_l2": w2,
        "grad_penalty": w2,
        "weight_l2": w2,
        "total": 0.5 * (bce_agent + bce_demo) + 0.01 * w2 + 5.0 * w2 + 1e-4 * w2,
        "agent_acc": float(np.mean(agent_logit < 0)),
        "demo_acc": float(np.mean(demo_logit > 0)),
    }
    for key, value in expected.items():
        assert out[key].ndim == 0, key
        assert math.isclose(out[key].item(), value, rel_tol=1e-5, abs_tol=1e-6), (key, out[key].item(), value)
    assert not math.isclose(w2, float(np.sum((w / std) ** 2)), rel_tol=1e-3)  # the test can tell the two apart


def test_hidden_layer_gradient_penalty_and_weight_decay_by_hand():
    # One ReLU hidden layer: d logit / d x_norm = W1^T (w2 * relu'(W1 x + b1)); unit normaliser.
    rng = np.random.default_rng(0)
    W1, b1 = rng.normal(size=(4, 3)), rng.normal(size=4)
    w2, b2 = rng.normal(size=4), 0.1
    disc = Discriminator(3, hidden=(4,))
    with torch.no_grad():
        disc.trunk[0].weight.copy_(torch.tensor(W1))
        disc.trunk[0].bias.copy_(torch.tensor(b1))
        disc.logit.weight.copy_(torch.tensor(w2[None]))
        disc.logit.bias.fill_(b2)
    demo = rng.normal(size=(5, 3))
    agent = rng.normal(size=(6, 3))
    out = discriminator_loss(disc, torch.tensor(demo, dtype=torch.float32), torch.tensor(agent, dtype=torch.float32),
                             AMPConfig())
    x = demo / np.sqrt(1.0 + 1e-5)
    active = (x @ W1.T + b1) > 0
    grads = (active * w2) @ W1  # (5, 3)
    gp = float(np.mean(np.sum(grads**2, axis=1)))
    assert math.isclose(out["grad_penalty"].item(), gp, rel_tol=1e-5)
    assert math.isclose(out["weight_l2"].item(), float(np.sum(W1**2) + np.sum(w2**2)), rel_tol=1e-5)
    assert math.isclose(out["logit_l2"].item(), float(np.sum(w2**2)), rel_tol=1e-5)
    # The total is differentiable (the penalty through create_graph) and reaches every weight.
    out["total"].backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in disc.parameters())


def test_style_reward_formula_and_clamp():
    disc = _linear_disc(np.array([1.0, 0.0]), 0.0, np.zeros(2), np.full(2, 1.0 - 1e-5))  # std exactly 1
    obs = torch.tensor([[0.0, 3.0], [2.0, 0.0], [-1.0, 0.0], [20.0, 0.0]])
    r = style_reward(disc, obs, scale=2.0)
    logits = np.array([0.0, 2.0, -1.0, 5.0])  # 20 is clamped to 5 by the normaliser
    p = 1.0 / (1.0 + np.exp(-logits))
    expected = -np.log(np.maximum(1.0 - p, 1e-4)) * 2.0
    np.testing.assert_allclose(r.numpy(), expected, rtol=1e-5)
    # Past the clamp: a huge logit gives exactly -log(1e-4) * scale.
    with torch.no_grad():
        disc.logit.weight.fill_(10.0)
    assert math.isclose(style_reward(disc, obs[3:], scale=3.0).item(), -math.log(1e-4) * 3.0, rel_tol=1e-5)
    mixed = mix_rewards(torch.tensor([1.0]), torch.tensor([3.0]), AMPConfig())
    assert math.isclose(mixed.item(), 2.0)


def test_replay_buffer_fills_then_keeps_with_probability():
    gen = torch.Generator().manual_seed(0)
    buf = ReplayBuffer(obs_dim=2, capacity=10, keep_prob=0.25, generator=gen)
    assert len(buf) == 0
    rows = torch.arange(14, dtype=torch.float32)[:, None].repeat(1, 2)
    buf.insert(rows[:6])
    assert len(buf) == 6 and buf.total_stored == 6
    buf.insert(rows[6:14])  # still filling: all 8 kept, wraps around, oldest 4 overwritten
    assert len(buf) == 10 and buf.total_stored == 14
    stored = set(buf.state_dict()["rows"][:10, 0].tolist())
    assert stored == set(range(4, 14))

    # Now filled once: each row kept with probability 0.25. Count the kept rows from total_stored.
    before = buf.total_stored
    buf.insert(torch.full((4000, 2), -1.0))
    kept = buf.total_stored - before
    assert kept == 10  # about 1000 kept, more than fit: a random 10 of them get the slots
    assert len(buf) == 10
    assert (buf.state_dict()["rows"][:10] == -1.0).all()  # the kept rows overwrote all 10 slots

    # Keep rate: many small inserts into a filled buffer keep ~25 % of the rows.
    before = buf.total_stored
    for _ in range(400):
        buf.insert(torch.full((10, 2), -2.0))
    kept = buf.total_stored - before
    assert abs(kept - 1000) < 5 * math.sqrt(4000 * 0.25 * 0.75), kept  # 5 sigma

    # Keep probability 0 after filling: nothing changes.
    buf2 = ReplayBuffer(obs_dim=1, capacity=3, keep_prob=0.0, generator=torch.Generator().manual_seed(1))
    buf2.insert(torch.tensor([[1.0], [2.0], [3.0], [4.0]]))  # 4 > 3 rows: a random subset of 3 is stored
    assert len(buf2) == 3 and buf2.total_stored == 3
    buf2.insert(torch.tensor([[5.0], [6.0]]))  # total 3 is not > capacity 3: still filling, both kept
    assert buf2.total_stored == 5
    snapshot = buf2.state_dict()["rows"][:3].clone()
    buf2.insert(torch.tensor([[7.0], [8.0], [9.0]]))
    assert buf2.total_stored == 5 and torch.equal(buf2.state_dict()["rows"][:3], snapshot)


def test_replay_buffer_sample_draws_only_stored_rows():
    buf = ReplayBuffer(obs_dim=1, capacity=100, keep_prob=0.01, generator=torch.Generator().manual_seed(2))
    buf.insert(torch.tensor([[1.0], [2.0], [3.0]]))
    sample = buf.sample(500)
    assert sample.shape == (500, 1)
    assert set(sample[:, 0].tolist()) == {1.0, 2.0, 3.0}  # never an empty (zero) slot


def test_minibatch_loss_scores_the_agent_rows_and_replayed_ones_as_fake(monkeypatch):
    """The fake half of the discriminator's batch: this rollout's agent rows, then as many drawn
    from the replay buffer (ASE/PHC's replay), once the buffer holds any."""
    import train.amp as amp_module
    from train.amp import AMP, AMPConfig

    amp = AMP(amp_obs_dim=2, horizon=2, num_worlds=3, cfg=AMPConfig(amp_minibatch=4, disc_hidden=(4,), demo_source="reference"))
    amp.agent_obs.fill_(1.0)
    amp.demo_obs.fill_(-1.0)
    seen = {}
    real_loss = amp_module.discriminator_loss

    def spy(disc, demo, agent, cfg):
        seen["demo"], seen["agent"] = demo.clone(), agent.clone()
        return real_loss(disc, demo, agent, cfg)

    monkeypatch.setattr(amp_module, "discriminator_loss", spy)
    idx = torch.arange(6)
    amp.prepare_update()  # replay empty: the agent rows twice
    amp.minibatch_loss(idx)
    assert seen["agent"].shape == (8, 2) and torch.all(seen["agent"] == 1.0) and torch.all(seen["demo"] == -1.0)
    amp.replay.insert(torch.full((5, 2), 7.0))
    amp.prepare_update()
    amp.minibatch_loss(idx)
    assert torch.all(seen["agent"][:4] == 1.0) and torch.all(seen["agent"][4:] == 7.0)
