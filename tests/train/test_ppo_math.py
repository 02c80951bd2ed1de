"""PPO's pieces against hand-computed values: GAE with a termination and a time-out, the three
losses, the Gaussian log-density, and the running normalizer against numpy."""

import math

import numpy as np
import torch

from train.config import NetworkConfig, PPOConfig
from train.normalizer import RunningNormalizer
from train.ppo import PPO, bounds_loss, clipped_surrogate_loss, compute_gae, gaussian_log_prob, value_loss


def test_gae_termination_and_timeout_through_process_step():
    # Two worlds, 3 steps, V(s_t) = 1, 2, 3 in both, raw rewards 1, V(last obs) = 4, gamma 0.9, lam 0.8.
    # World 0 terminates at t=1 (no bootstrap); world 1 times out at t=0 (reward += gamma * V(s_0)).
    ppo = PPO(obs_dim=2, act_dim=1, num_worlds=2, cfg=PPOConfig(horizon=3, gamma=0.9, lam=0.8),
              network=NetworkConfig(actor_hidden=(4,), critic_hidden=(4,)))
    s = ppo.storage
    s.values.copy_(torch.tensor([[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]]))
    terminated = [[False, False], [True, False], [False, False]]
    truncated = [[False, True], [False, False], [False, False]]
    for t in range(3):
        term, trunc = torch.tensor(terminated[t]), torch.tensor(truncated[t])
        info = {"terminated": term, "truncated": trunc, "diverged": torch.zeros(2, dtype=torch.bool)}
        ppo.process_step(torch.ones(2), term | trunc, info)
    assert torch.allclose(s.rewards[:, 1], torch.tensor([1.9, 1.0, 1.0]))  # 1 + 0.9 * V(s_0)
    assert torch.allclose(s.rewards[:, 0], torch.tensor([1.0, 1.0, 1.0]))
    adv, ret = compute_gae(s.rewards, s.values, s.episode_end, torch.tensor([4.0, 4.0]), 0.9, 0.8)
    # by hand: world 0: A2 = 1 + .9*4 - 3 = 1.6; A1 = 1 - 2 = -1 (ends); A0 = 1 + .9*2 - 1 + .72*(-1) = 1.08
    #          world 1: A2 = 1.6; A1 = 1 + .9*3 - 2 + .72*1.6 = 2.852; A0 = 1.9 - 1 = 0.9 (ends)
    expected_adv = torch.tensor([[1.08, 0.9], [-1.0, 2.852], [1.6, 1.6]])
    assert torch.allclose(adv, expected_adv, atol=1e-6)
    assert torch.allclose(ret, expected_adv + s.values, atol=1e-6)


def test_diverged_world_ends_episode_without_bootstrap():
    ppo = PPO(obs_dim=2, act_dim=1, num_worlds=1, cfg=PPOConfig(horizon=1, gamma=0.9),
              network=NetworkConfig(actor_hidden=(4,), critic_hidden=(4,)))
    ppo.storage.values.fill_(2.0)
    no, yes = torch.tensor([False]), torch.tensor([True])
    ppo.process_step(torch.ones(1), yes, {"terminated": no, "truncated": yes, "diverged": yes})
    assert ppo.storage.rewards.item() == 1.0 and ppo.storage.episode_end.item() == 1.0


def test_clipped_surrogate_hand_computed():
    log_prob = torch.log(torch.tensor([1.5, 0.5, 1.1]))
    adv = torch.tensor([1.0, -1.0, 2.0])
    # ratios 1.5, 0.5, 1.1; per sample max(-A r, -A clip(r)): -1.2, 0.8, -2.2
    loss = clipped_surrogate_loss(log_prob, torch.zeros(3), adv, 0.2)
    assert abs(loss.item() - (-1.2 + 0.8 - 2.2) / 3) < 1e-6


def test_value_loss_clipped_and_unclipped():
    values, old, returns = torch.tensor([1.5, 0.0]), torch.tensor([1.0, 0.0]), torch.tensor([2.0, 1.0])
    # clipped: sample 0 prediction kept at 1.2 -> (1.2 - 2)^2 = 0.64 > 0.25; sample 1: 1.0
    assert abs(value_loss(values, old, returns, 0.2).item() - (0.64 + 1.0) / 2) < 1e-6
    assert abs(value_loss(values, old, returns, None).item() - (0.25 + 1.0) / 2) < 1e-6


def test_bounds_loss_hand_computed():
    mean = torch.tensor([[1.5, -2.0], [0.5, 0.0]])
    # row 0: 0.5^2 + 1.0^2 = 1.25; row 1: inside the bounds
    assert abs(bounds_loss(mean, 1.0).item() - 0.625) < 1e-6


def test_gaussian_log_prob_matches_torch_distributions():
    g = torch.Generator().manual_seed(0)
    mean, actions = torch.randn(5, 3, generator=g), torch.randn(5, 3, generator=g)
    ref = torch.distributions.Normal(mean, math.exp(-2.9)).log_prob(actions).sum(-1)
    assert torch.allclose(gaussian_log_prob(actions, mean, -2.9), ref, rtol=1e-5, atol=1e-3)


def test_normalizer_matches_numpy(rng):
    a = rng.normal(3.0, 2.0, size=(500, 4))
    b = rng.normal(-1.0, 0.5, size=(700, 4))
    norm = RunningNormalizer(4)
    norm.update(torch.from_numpy(a).float())
    norm.update(torch.from_numpy(b).float())
    both = np.concatenate([a, b]).astype(np.float32).astype(np.float64)
    # the 1e-4 prior count (rl_games) shifts the result by ~1e-7 relative
    assert np.allclose(norm.mean.numpy(), both.mean(0), rtol=1e-6, atol=1e-6)
    assert np.allclose(norm.var.numpy(), both.var(0), rtol=1e-6, atol=1e-6)
    assert norm.mean.dtype == torch.float64
    x = torch.tensor([[100.0, 3.0, -1.0, 0.0]])
    y = norm.normalize(x)
    expected = (x.double() - norm.mean) / torch.sqrt(norm.var + 1e-5)
    assert y[0, 0].item() == 5.0  # clamped
    assert torch.allclose(y[0, 1:].double(), expected[0, 1:].clamp(-5, 5), atol=1e-5)
    inside = torch.full((1, 4), 3.0)  # within 5 std of every dim's mean: round trip is exact
    assert torch.allclose(norm.denormalize(norm.normalize(inside)), inside, atol=1e-5)


def test_adaptive_learning_rate_hand_computed():
    """rsl_rl's rule on the approximate KL mean((r - 1) - log r): above 2 * desired the rate
    shrinks by the factor, below desired / 2 it grows, in between it stays, always within bounds.
    The rate is a float32 tensor on the device, so the comparisons allow float32 rounding (1e-6)."""
    cfg = PPOConfig(horizon=1, learning_rate=1e-4, desired_kl=0.01, lr_factor=1.5, lr_min=5e-5, lr_max=2e-4)
    ppo = PPO(obs_dim=2, act_dim=1, num_worlds=1, cfg=cfg, network=NetworkConfig(actor_hidden=(4,), critic_hidden=(4,)))

    def kl_of(log_ratio):
        return float(np.mean(np.expm1(log_ratio) - log_ratio))

    big = np.array([0.3, -0.3])  # KL ~0.0453 > 0.02
    small = np.array([0.05, -0.05])  # KL ~0.00125 < 0.005
    middle = np.array([0.14, -0.14])  # KL ~0.0098, in [0.005, 0.02]
    assert kl_of(big) > 0.02 and kl_of(small) < 0.005 and 0.005 < kl_of(middle) < 0.02

    ppo._adapt_learning_rate(torch.tensor(big))
    assert math.isclose(ppo.learning_rate, 1e-4 / 1.5, rel_tol=1e-6)
    ppo._adapt_learning_rate(torch.tensor(big))  # 4.44e-5 would be under lr_min
    assert math.isclose(ppo.learning_rate, 5e-5, rel_tol=1e-6)
    ppo._adapt_learning_rate(torch.tensor(middle))
    assert math.isclose(ppo.learning_rate, 5e-5, rel_tol=1e-6)
    for _ in range(3):
        ppo._adapt_learning_rate(torch.tensor(small))
    assert math.isclose(ppo.learning_rate, 5e-5 * 1.5 ** 3, rel_tol=1e-6)  # 1.69e-4
    ppo._adapt_learning_rate(torch.tensor(small))
    assert math.isclose(ppo.learning_rate, 2e-4, rel_tol=1e-6)  # 2.53e-4 capped
    # every group holds the one device tensor, and a checkpoint stores the rate as a float
    assert all(g["lr"] is ppo.optimizer.param_groups[0]["lr"] for g in ppo.optimizer.param_groups)
    saved = ppo.state_dict()["optimizer"]["param_groups"][0]["lr"]
    assert isinstance(saved, float) and math.isclose(saved, 2e-4, rel_tol=1e-6)
    ppo._adapt_learning_rate(torch.tensor(big))  # the snapshot does not follow the live rate
    assert saved != ppo.learning_rate


def test_constant_schedule_keeps_the_rate_through_an_update():
    torch.manual_seed(0)
    for schedule, changes in (("constant", False), ("adaptive", True)):
        cfg = PPOConfig(horizon=4, minibatch_size=4, mini_epochs=3, learning_rate=1e-3, lr_max=1e-2,
                        lr_schedule=schedule)
        ppo = PPO(obs_dim=3, act_dim=2, num_worlds=2, cfg=cfg,
                  network=NetworkConfig(actor_hidden=(8,), critic_hidden=(8,)))
        info = {"truncated": torch.zeros(2, dtype=torch.bool), "terminated": torch.zeros(2, dtype=torch.bool)}
        for _ in range(4):
            ppo.act(torch.randn(2, 3))
            ppo.process_step(torch.randn(2), torch.zeros(2, dtype=torch.bool), info)
        ppo.compute_returns(torch.randn(2, 3))
        stats = ppo.update()
        assert (not math.isclose(ppo.learning_rate, 1e-3, rel_tol=1e-6)) == changes, schedule  # float32 rate
        assert math.isclose(float(stats["learning_rate"]), 1e-3, rel_tol=1e-6) == (not changes)


def test_loading_an_older_checkpoint_keeps_the_fused_adam_and_the_rate_tensor():
    """Checkpoints written before the rate became a device tensor hold a float rate and, from a
    CPU, fused=None: loading keeps this optimizer's fused Adam and the one shared rate tensor."""
    cfg = PPOConfig(horizon=1, learning_rate=1e-4)
    net = NetworkConfig(actor_hidden=(4,), critic_hidden=(4,))
    old = PPO(obs_dim=2, act_dim=1, num_worlds=1, cfg=cfg, network=net).state_dict()
    for group in old["optimizer"]["param_groups"]:
        group.update(lr=3e-5, fused=None, foreach=None)
    ppo = PPO(obs_dim=2, act_dim=1, num_worlds=1, cfg=cfg, network=net)
    ppo.load_state_dict(old)
    assert all(g["fused"] is True for g in ppo.optimizer.param_groups)
    assert all(g["lr"] is ppo._lr for g in ppo.optimizer.param_groups)
    assert math.isclose(ppo.learning_rate, 3e-5, rel_tol=1e-6)
    assert old["optimizer"]["param_groups"][0]["fused"] is None  # the caller's dict is not changed


def test_update_loss_is_surrogate_plus_weighted_value_and_bounds():
    """The minibatch loss PPO descends: surrogate + critic_coef * value + bounds_coef * bounds
    (facts.md: 5 and 10 in the public code; other weights here so a dropped weight shows)."""
    torch.manual_seed(1)
    cfg = PPOConfig(horizon=4, minibatch_size=4, mini_epochs=2, learning_rate=1e-3, critic_coef=3.0,
                    bounds_loss_coef=2.0, lr_schedule="constant")
    ppo = PPO(obs_dim=3, act_dim=2, num_worlds=2, cfg=cfg,
              network=NetworkConfig(actor_hidden=(8,), critic_hidden=(8,)))
    with torch.no_grad():
        ppo.actor.net[-1].bias.fill_(1.5)  # means beyond the soft bound: the bounds term is not zero
    info = {"truncated": torch.zeros(2, dtype=torch.bool), "terminated": torch.zeros(2, dtype=torch.bool)}
    for _ in range(4):
        ppo.act(torch.randn(2, 3))
        ppo.process_step(torch.randn(2), torch.zeros(2, dtype=torch.bool), info)
    ppo.compute_returns(torch.randn(2, 3))
    s = {k: float(v) for k, v in ppo.update().items()}
    assert s["bounds"] > 1e-3 and s["value"] > 1e-3
    expected = s["surrogate"] + 3.0 * s["value"] + 2.0 * s["bounds"]
    assert math.isclose(s["loss"], expected, rel_tol=1e-5, abs_tol=1e-6), (s, expected)
