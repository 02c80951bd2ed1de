"""Downstream tasks through a frozen PULSE model (train/pulse_tasks.py): the env applies
D(s, mu_p(s) + a), checked against the model's networks written out by hand; PPO trains a task
policy through it and leaves the model unchanged; pairings that cannot work are named."""

import pytest
import torch

from fake_tracking_env import FakeTrackingEnv, tiny_config
from train.pulse import PulseModel, PulseNetConfig, PulseNets
from train.pulse_tasks import LatentActionEnv
from train.runner import Runner

LATENT = 3


class SelfGoalEnv(FakeTrackingEnv):
    """FakeTrackingEnv whose obs are split into a goal (0:2) and a self (2:4) part; it keeps the
    actions it was last given."""

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.obs_layout = {"goal": slice(0, 2), "self": slice(2, 4)}
        self.applied = None

    def step(self, actions):
        self.applied = actions.clone()
        return super().step(actions)


def _model(latent="vae", self_slice=slice(2, 4), act_dim=2):
    torch.manual_seed(0)
    cfg = PulseNetConfig(latent_dim=LATENT, encoder_hidden=(16,), prior_hidden=(16,), decoder_hidden=(16,),
                         latent=latent)
    nets = PulseNets(4, act_dim, self_slice, cfg)
    with torch.no_grad():  # a prior mean and decoder actions well away from 0
        for p in nets.parameters():
            p.normal_(0.0, 0.7)
    mean, var = torch.tensor([0.1, -0.2, 0.3, 0.05]), torch.tensor([0.5, 2.0, 0.8, 1.5])
    return PulseModel(nets, mean, var, {"normalize_obs": True, "obs_eps": 1e-5, "obs_clip": 5.0})


def test_the_env_applies_the_decoder_on_the_prior_mean_plus_the_latent_action():
    model = _model()
    inner = SelfGoalEnv(8)
    env = LatentActionEnv(inner, model)
    assert (env.num_worlds, env.obs_dim, env.act_dim) == (8, 4, LATENT)
    assert env.obs_layout is inner.obs_layout  # everything else is the wrapped env's
    obs = env.reset().clone()
    a = torch.randn(8, LATENT, generator=torch.Generator().manual_seed(1)) * 2.0  # not clipped
    env.step(a)
    # by hand: the self part normalized with its own statistics, the prior's mean, the decoder
    s = obs[:, 2:4]
    s_n = ((s - model.obs_mean[2:4]) / torch.sqrt(model.obs_mean.new_tensor([0.8, 1.5]) + 1e-5)).clamp(-5.0, 5.0)
    with torch.no_grad():
        mu_p = model.nets.prior.net(s_n)[:, :LATENT]
        expected = model.nets.decoder(torch.cat([s_n, mu_p + a], dim=1))
    torch.testing.assert_close(inner.applied, expected, rtol=1e-5, atol=1e-6)
    # a = 0 acts as the prior's mean; the goal part of the obs plays no part
    obs = env._obs.clone()
    env.step(torch.zeros(8, LATENT))
    torch.testing.assert_close(inner.applied, model.decode(obs[:, 2:4], model.prior(obs[:, 2:4])[0]))
    changed = obs.clone()
    changed[:, 0:2] += 3.0
    torch.testing.assert_close(env.env_actions(changed, a), env.env_actions(obs, a))
    assert not torch.allclose(env.env_actions(obs, a), env.env_actions(obs, torch.zeros(8, LATENT)))


def test_ppo_trains_a_task_policy_through_the_frozen_model(tmp_path):
    model = _model()
    before = {k: v.clone() for k, v in model.nets.state_dict().items()}
    env = LatentActionEnv(SelfGoalEnv(32), model)
    runner = Runner(env, tiny_config(tmp_path / "task", num_worlds=32, max_iterations=3))
    runner.learn()
    assert runner.ppo.actor.act_dim == LATENT and runner.iteration == 3
    after = model.nets.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert not any(p.requires_grad for p in model.nets.parameters())
    # the runner's checkpoint holds the wrapper's state: the obs the next action is chosen on
    # (new episodes start at random, so compare what the next step applies and where it leads)
    state = env.state_dict()
    other = LatentActionEnv(SelfGoalEnv(32), model)
    other.load_state_dict(state)
    a = torch.randn(32, LATENT, generator=torch.Generator().manual_seed(2))
    _, r1, d1, _ = other.step(a)
    _, r2, d2, _ = env.step(a)
    torch.testing.assert_close(other.env.applied, env.env.applied)
    assert torch.equal(r1, r2) and torch.equal(d1, d2)


def test_pairings_that_cannot_work_are_named():
    with pytest.raises(ValueError, match=r"obs_layout has no 'self' part"):
        LatentActionEnv(FakeTrackingEnv(4), _model())
    with pytest.raises(ValueError, match=r"the model's self obs has 1 features, the env's obs_layout\['self'\] 2"):
        LatentActionEnv(SelfGoalEnv(4), _model(self_slice=slice(3, 4)))
    with pytest.raises(ValueError, match=r"the model's decoder gives 3 actions, the env takes 2"):
        LatentActionEnv(SelfGoalEnv(4), _model(act_dim=3))
    with pytest.raises(ValueError, match=r"latent 'sphere' has no learned prior"):
        LatentActionEnv(SelfGoalEnv(4), _model(latent="sphere"))
    # a decoder trained with absolute targets ("phc") on an env that adds its actions to the reference
    from warp_sim.envs.config import ImitationConfig

    model = _model()
    model.env_config = {"action_mode": "phc", "clip_actions": True}
    residual = SelfGoalEnv(4)
    residual.config = ImitationConfig(action_mode="residual")
    with pytest.raises(ValueError, match=r"decoder acts in action mode 'phc' .* the env in 'residual'"):
        LatentActionEnv(residual, model)
    residual.config = ImitationConfig(action_mode="phc")
    LatentActionEnv(residual, model)
    env = LatentActionEnv(SelfGoalEnv(4), _model())
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(torch.zeros(4, LATENT))
    env.reset()
    with pytest.raises(ValueError, match=r"latent actions of shape \(4, 2\), expected \(4, 3\)"):
        env.step(torch.zeros(4, 2))
