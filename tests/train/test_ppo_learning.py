"""PPO on the fake tracking env: a few iterations change the policy with finite losses, and
~30 iterations raise the episode return."""

import json
import math

import torch

from fake_tracking_env import FakeTrackingEnv, tiny_config
from train.runner import Runner


def test_few_iterations_change_policy_and_losses_finite(tmp_path):
    env = FakeTrackingEnv(128)
    runner = Runner(env, tiny_config(tmp_path, num_worlds=128, max_iterations=3))
    before = [p.detach().clone() for p in runner.ppo.actor.parameters()]
    runner.learn()
    after = list(runner.ppo.actor.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(after, before))
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in records] == [1, 2, 3]
    for r in records:
        for k, v in r.items():
            if k.startswith("loss/"):
                assert math.isfinite(v), (k, v)
        assert r["samples"] == r["iteration"] * 16 * 128


def test_return_improves_in_30_iterations(tmp_path):
    torch.manual_seed(0)
    env = FakeTrackingEnv(256)
    Runner(env, tiny_config(tmp_path, max_iterations=30)).learn()
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    first = sum(r["mean_reward"] for r in records[:3]) / 3
    last = sum(r["mean_reward"] for r in records[-3:]) / 3
    # an untrained (zero-mean) policy loses the target in ~13 steps with mean reward ~0.4;
    # a trained one follows it (mean reward > 0.9, all episodes time out)
    assert last > first + 0.3, (first, last)
    assert records[-1]["success"] > 0.8


def test_bf16_autocast_on_cpu_runs(tmp_path):
    env = FakeTrackingEnv(64)
    runner = Runner(env, tiny_config(tmp_path, num_worlds=64, max_iterations=2, precision="bf16"))
    assert runner.ppo.use_bf16
    record = runner.learn()
    assert all(math.isfinite(v) for k, v in record.items() if k.startswith("loss/"))
    # storage stays float32 whatever the compute precision
    assert runner.ppo.storage.obs_norm.dtype == torch.float32 and runner.ppo.storage.values.dtype == torch.float32
