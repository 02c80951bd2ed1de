"""AMP in the PPO loop (train/runner.py + train/amp.py AMP): off by default with the plain
checkpoint; the PPO reward is 0.5 * env reward + 0.5 * style reward of the rollout's
discriminator; the discriminator learns a scripted separable difference in PPO's gradient
steps; logging; bitwise resume with the discriminator, its Adam state, normalizer and replay."""

import dataclasses
import json

import pytest
import torch

from fake_tracking_env import FakeTrackingEnv, tiny_config
from train.amp import AMPConfig, style_reward
from train.runner import Runner

# the plain imitator's checkpoint, as before AMP existed
PLAIN_CHECKPOINT_KEYS = {"kind", "version", "iteration", "samples", "world_size", "obs_dim", "act_dim", "ppo",
                         "network", "ppo_config", "config", "env_config", "rng", "obs", "episode_return", "stats_pending", "env",
                         "trained_clips", "trained_clips_partial"}


def amp_config(out_dir, num_worlds=64, lr=1e-3, **run_fields):
    cfg = tiny_config(out_dir, num_worlds=num_worlds, lr=lr, **run_fields)
    # a small discriminator and replay (capacity below one rollout: the keep-probability path runs)
    amp = AMPConfig(enabled=True, disc_hidden=(32,), replay_capacity=700, replay_keep_prob=0.5, amp_minibatch=256)
    return dataclasses.replace(cfg, amp=amp)


class RecordingEnv(FakeTrackingEnv):
    """Keeps each step's env reward and truncation flags (the env returns fresh tensors)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.rewards, self.bootstrap = [], []

    def step(self, actions):
        obs, reward, done, info = super().step(actions)
        self.rewards.append(reward.clone())
        self.bootstrap.append(info["truncated"] & ~info["terminated"])
        return obs, reward, done, info


def test_amp_is_off_by_default_and_the_checkpoint_is_the_plain_one(tmp_path):
    torch.manual_seed(0)
    runner = Runner(FakeTrackingEnv(32, amp=True), tiny_config(tmp_path, num_worlds=32, max_iterations=1))
    assert runner.amp is None and runner.miner is None
    assert len(runner.ppo.optimizer.param_groups) == 1
    record = runner.learn()
    assert not any(k.startswith("amp/") for k in record)
    assert set(torch.load(tmp_path / "latest.pt", weights_only=True)) == PLAIN_CHECKPOINT_KEYS


def test_mixed_reward_is_the_formula_and_the_discriminator_trains(tmp_path):
    torch.manual_seed(1)
    env = RecordingEnv(64, amp=True, amp_shift=1.0)
    runner = Runner(env, amp_config(tmp_path, lr=5e-3))
    amp, ppo = runner.amp, runner.ppo
    assert len(ppo.optimizer.param_groups) == 2  # the discriminator shares PPO's Adam
    runner.obs = env.reset()
    runner.collect_rollout()
    # stored reward = 0.5 * env reward + 0.5 * 2 * -log(max(1 - D, 1e-4)) (+ gamma V on time-outs)
    for t in range(ppo.cfg.horizon):
        style = style_reward(amp.disc, amp.agent_obs[t], scale=2.0)
        expected = 0.5 * env.rewards[t] + 0.5 * style
        expected = expected + ppo.cfg.gamma * ppo.storage.values[t] * env.bootstrap[t].float()
        torch.testing.assert_close(ppo.storage.rewards[t], expected, rtol=1e-6, atol=1e-6)
        assert torch.equal(amp.style[t], style)
    assert (amp.style > 0).all()

    before = [p.detach().clone() for p in amp.disc.parameters()]
    losses = runner.update()
    assert all(not torch.equal(a, b) for a, b in zip(before, amp.disc.parameters()))
    assert amp.replay.total_stored == 700  # more rows than fit: a random 700 of the 1024
    for key in ("amp/disc_loss", "amp/disc_bce", "amp/disc_grad_penalty", "amp/disc_acc_fake",
                "amp/disc_acc_real", "amp/style_reward"):
        assert key in losses and torch.isfinite(losses[key]), key

    # the agent's features are the target's shifted by 1: a separable case the discriminator learns
    bce = [float(losses["amp/disc_bce"])]
    for _ in range(7):
        runner.collect_rollout()
        losses = runner.update()
        bce.append(float(losses["amp/disc_bce"]))
    assert bce[-1] < 0.5 * bce[0], bce
    assert float(losses["amp/disc_acc_fake"]) > 0.8 and float(losses["amp/disc_acc_real"]) > 0.9


def test_runner_logs_the_discriminator(tmp_path):
    torch.manual_seed(2)
    Runner(FakeTrackingEnv(32, amp=True, amp_shift=1.0), amp_config(tmp_path, num_worlds=32, max_iterations=2)).learn()
    lines = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert len(lines) == 2
    for rec in lines:
        assert 0.0 <= rec["amp/disc_acc_real"] <= 1.0 and 0.0 <= rec["amp/disc_acc_fake"] <= 1.0
        assert rec["amp/disc_loss"] > 0.0 and rec["amp/style_reward"] > 0.0
        assert rec["mean_reward"] > 0.0  # the env's reward, not the mixed one


def _train(out_dir, iterations, resume=False):
    torch.manual_seed(123)
    env = FakeTrackingEnv(64, amp=True, amp_shift=0.5)
    runner = Runner(env, amp_config(out_dir, max_iterations=iterations, resume=resume, checkpoint_every=2))
    runner.learn()
    return runner


def test_amp_resume_continues_to_the_same_numbers(tmp_path):
    straight = _train(tmp_path / "straight", 4)
    _train(tmp_path / "split", 2)
    resumed = _train(tmp_path / "split", 4, resume=True)
    assert resumed.iteration == 4
    pairs = [(straight.ppo.actor.state_dict(), resumed.ppo.actor.state_dict()),
             (straight.amp.disc.state_dict(), resumed.amp.disc.state_dict()),  # normalizer buffers included
             (straight.amp.replay.state_dict(), resumed.amp.replay.state_dict())]
    for a, b in pairs:
        assert a.keys() == b.keys()
        for k in a:
            assert torch.equal(a[k], b[k]), k
    # the discriminator's Adam moments (the optimizer's second parameter group)
    sa, sb = straight.ppo.optimizer.state_dict()["state"], resumed.ppo.optimizer.state_dict()["state"]
    assert sa.keys() == sb.keys()
    for i in sa:
        assert torch.equal(sa[i]["exp_avg_sq"], sb[i]["exp_avg_sq"]), i
    m_straight = [json.loads(x) for x in (tmp_path / "straight" / "metrics.jsonl").read_text().splitlines()]
    m_split = [json.loads(x) for x in (tmp_path / "split" / "metrics.jsonl").read_text().splitlines()]
    for key in ("mean_reward", "loss/loss", "amp/disc_loss", "amp/style_reward"):
        assert [r[key] for r in m_split] == [r[key] for r in m_straight], key


def test_amp_needs_the_env_observations_and_a_matching_checkpoint(tmp_path):
    with pytest.raises(ValueError, match="compute_amp_obs"):
        Runner(FakeTrackingEnv(16), amp_config(tmp_path, num_worlds=16))
    torch.manual_seed(0)
    Runner(FakeTrackingEnv(16, amp=True), tiny_config(tmp_path, num_worlds=16, max_iterations=1)).learn()
    with pytest.raises(ValueError, match=r"latest\.pt.*'amp' is missing"):
        Runner(FakeTrackingEnv(16, amp=True), amp_config(tmp_path, num_worlds=16, max_iterations=2,
                                                         resume=True)).learn()


def test_numbered_checkpoints_leave_the_replay_to_latest(tmp_path):
    torch.manual_seed(3)
    Runner(FakeTrackingEnv(32, amp=True), amp_config(tmp_path, num_worlds=32, max_iterations=2,
                                                     checkpoint_every=1)).learn()
    numbered = torch.load(tmp_path / "ckpt_000002.pt", weights_only=True)
    latest = torch.load(tmp_path / "latest.pt", weights_only=True)
    assert numbered["amp"]["replay"] is None and latest["amp"]["replay"]["rows"].shape == (701, 8)
    for k in latest["amp"]["disc"]:
        assert torch.equal(numbered["amp"]["disc"][k], latest["amp"]["disc"][k])


@pytest.mark.parametrize("source", ["library", "reference"])
def test_demo_rows_come_from_the_chosen_source(tmp_path, source):
    torch.manual_seed(2)
    env = FakeTrackingEnv(16, amp=True)
    cfg = amp_config(tmp_path, num_worlds=16)
    cfg.amp.demo_source = source
    drawn = []
    real_sample = env.sample_amp_demo
    env.sample_amp_demo = lambda n: drawn.append(real_sample(n)) or drawn[-1]
    runner = Runner(env, cfg)
    refs = []
    real_step = env.step

    def step(actions):
        out = real_step(actions)
        refs.append(out[3]["amp_obs_ref"].clone())
        return out

    env.step = step
    runner.obs = env.reset()
    runner.collect_rollout()
    runner.amp.prepare_update()
    demo = runner.amp.demo_obs
    if source == "library":  # one fresh draw of horizon x worlds rows, none of them the reference's
        assert len(drawn) == 1 and torch.equal(demo.reshape(-1, demo.shape[-1]), drawn[0])
        assert not torch.equal(demo, torch.stack(refs))
    else:
        assert not drawn and torch.equal(demo, torch.stack(refs))
    with pytest.raises(ValueError, match="demo_source"):
        AMPConfig(demo_source="buffer")


def test_library_demo_needs_an_env_that_samples_it(tmp_path):
    class NoLibrary(FakeTrackingEnv):
        sample_amp_demo = None

    with pytest.raises(ValueError, match="demo_source is 'library'.*sample_amp_demo"):
        Runner(NoLibrary(8, amp=True), amp_config(tmp_path, num_worlds=8))


class FailStateEnv(RecordingEnv):
    """RecordingEnv with the fail-state probabilities the get-up phase switches; it keeps every
    setting it is given, in order."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.config = type("Cfg", (), {"recovery_episode_prob": 0.5, "fall_init_prob": 0.3, "far_init_prob": 0.2})()
        self.settings = []

    def set_fail_state_starts(self, recovery_episode_prob, fall_init_prob, far_init_prob):
        self.settings.append((recovery_episode_prob, fall_init_prob, far_init_prob))


def test_getup_phase_starts_fallen_with_the_style_reward_alone_then_the_mix(tmp_path):
    torch.manual_seed(2)
    env = FailStateEnv(64, amp=True, amp_shift=1.0)
    cfg = amp_config(tmp_path, max_iterations=3)
    per_iteration = cfg.ppo.horizon * 64
    cfg = dataclasses.replace(cfg, amp=dataclasses.replace(cfg.amp, getup_samples=2 * per_iteration))
    runner = Runner(env, cfg)
    amp, ppo = runner.amp, runner.ppo
    runner._apply_getup_phase()  # as learn() does before its first reset
    runner.obs = env.reset()
    assert env.settings == [(0.0, 1.0, 0.0)]  # every new episode starts fallen
    for iteration in range(3):
        env.rewards.clear()
        env.bootstrap.clear()
        runner.collect_rollout()
        getup = iteration < 2
        for t in range(ppo.cfg.horizon):
            style = amp.style[t]
            expected = style if getup else 0.5 * env.rewards[t] + 0.5 * style
            expected = expected + ppo.cfg.gamma * ppo.storage.values[t] * env.bootstrap[t].float()
            torch.testing.assert_close(ppo.storage.rewards[t], expected, rtol=1e-6, atol=1e-6)
        runner.update()
        runner.iteration += 1
        runner.samples += runner.samples_per_iteration
    # after the phase the env's own probabilities come back, once
    assert env.settings == [(0.0, 1.0, 0.0), (0.5, 0.3, 0.2)]

    # learn() logs the phase; a resumed run sets the env from its sample count as the run it continues
    torch.manual_seed(2)
    env = FailStateEnv(64, amp=True)
    runner = Runner(env, dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, out=str(tmp_path / "run"),
                                                                          checkpoint_every=1, max_iterations=1)))
    runner.learn()
    log = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["getup_phase"] for r in log] == [1.0]
    env = FailStateEnv(64, amp=True)
    resumed = Runner(env, dataclasses.replace(cfg, run=dataclasses.replace(
        cfg.run, out=str(tmp_path / "run"), checkpoint_every=1, max_iterations=3, resume=True)))
    resumed.learn()
    assert env.settings == [(0.0, 1.0, 0.0), (0.5, 0.3, 0.2)]  # iteration 2 (samples 1) still fallen, then not


def test_getup_phase_task_weight_keeps_the_task_reward_in_the_phase(tmp_path):
    """AMPConfig.getup_task_reward_w: in the phase r = w * task + style; after it the 0.5 / 0.5 mix."""
    torch.manual_seed(3)
    env = FailStateEnv(64, amp=True, amp_shift=1.0)
    cfg = amp_config(tmp_path, max_iterations=2)
    per_iteration = cfg.ppo.horizon * 64
    cfg = dataclasses.replace(cfg, amp=dataclasses.replace(cfg.amp, getup_samples=per_iteration,
                                                           getup_task_reward_w=0.25))
    runner = Runner(env, cfg)
    amp, ppo = runner.amp, runner.ppo
    runner._apply_getup_phase()
    runner.obs = env.reset()
    for iteration in range(2):
        env.rewards.clear()
        env.bootstrap.clear()
        runner.collect_rollout()
        for t in range(ppo.cfg.horizon):
            style, task = amp.style[t], env.rewards[t]
            expected = 0.25 * task + style if iteration == 0 else 0.5 * task + 0.5 * style
            expected = expected + ppo.cfg.gamma * ppo.storage.values[t] * env.bootstrap[t].float()
            torch.testing.assert_close(ppo.storage.rewards[t], expected, rtol=1e-6, atol=1e-6)
        assert bool((env.rewards[0] != 0).any())  # the task reward is there to weigh
        runner.update()
        runner.iteration += 1
        runner.samples += runner.samples_per_iteration
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match=r"AMPConfig.getup_task_reward_w must be a finite number >= 0"):
            AMPConfig(enabled=True, getup_task_reward_w=bad)


def test_getup_phase_needs_amp_and_an_env_with_fail_state_starts(tmp_path):
    cfg = amp_config(tmp_path, num_worlds=16)
    getup = dataclasses.replace(cfg, amp=dataclasses.replace(cfg.amp, getup_samples=100))
    with pytest.raises(ValueError, match=r"getup_samples needs AMP"):
        Runner(FailStateEnv(16, amp=True), dataclasses.replace(getup, amp=dataclasses.replace(getup.amp,
                                                                                              enabled=False)))
    with pytest.raises(ValueError, match=r"getup_samples needs an env with fail-state starts"):
        Runner(FakeTrackingEnv(16, amp=True), getup)
    with pytest.raises(ValueError, match=r"AMPConfig.getup_samples must be >= 0"):
        AMPConfig(enabled=True, getup_samples=-1)


def test_resuming_a_checkpoint_that_predates_the_getup_phase_says_so(tmp_path, capsys):
    """A checkpoint written before AMPConfig.getup_samples existed ran without a get-up phase; a
    resume that turns it on says so (the notes of changed settings)."""
    torch.manual_seed(3)
    cfg = amp_config(tmp_path, num_worlds=16, max_iterations=1, checkpoint_every=1)
    Runner(FailStateEnv(16, amp=True), cfg).learn()
    ckpt = torch.load(tmp_path / "latest.pt", weights_only=False)
    del ckpt["config"]["amp"]["getup_samples"]  # as a checkpoint of before the field
    torch.save(ckpt, tmp_path / "latest.pt")
    capsys.readouterr()
    on = dataclasses.replace(cfg, amp=dataclasses.replace(cfg.amp, getup_samples=10_000),
                             run=dataclasses.replace(cfg.run, max_iterations=2, resume=True))
    Runner(FailStateEnv(16, amp=True), on).learn()
    assert "predates amp.getup_samples (it ran as 0), this run uses 10000" in capsys.readouterr().out
