"""On a CUDA machine: PPO with bf16 autocast, TF32 and fused Adam learns the fake env with finite
losses, and resume on CUDA continues to the same numbers. Skipped without CUDA. Builds its config
without the env config, so it needs neither warp nor tyro/safetensors."""

import dataclasses
import json

import pytest
import torch

from fake_tracking_env import FakeTrackingEnv
from train.config import NetworkConfig, PPOConfig, RunConfig
from train.runner import Runner

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")


@dataclasses.dataclass
class _Cfg:
    ppo: PPOConfig
    network: NetworkConfig
    run: RunConfig

    def to_dict(self):
        return dataclasses.asdict(self)


def _cfg(out, iterations, resume=False, precision="bf16"):
    return _Cfg(PPOConfig(horizon=16, minibatch_size=4096, mini_epochs=4, learning_rate=1e-3, action_log_std=-1.0),
                NetworkConfig(actor_hidden=(256, 256), critic_hidden=(256, 256)),
                RunConfig(num_worlds=1024, device="cuda:0", precision=precision, max_iterations=iterations,
                          checkpoint_every=2, out=str(out), resume=resume))


def _train(out, iterations, resume=False):
    torch.manual_seed(5)
    runner = Runner(FakeTrackingEnv(1024, device="cuda:0"), _cfg(out, iterations, resume))
    runner.learn()
    return runner


def test_cuda_bf16_learns(tmp_path):
    runner = _train(tmp_path, 30)
    assert runner.ppo.optimizer.defaults.get("fused")
    records = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert all(all(v == v for k, v in r.items() if k.startswith("loss/")) for r in records)
    assert records[-1]["mean_reward"] > records[0]["mean_reward"] + 0.3, (records[0], records[-1])


def test_cuda_resume_same_numbers(tmp_path):
    straight = _train(tmp_path / "a", 4)
    _train(tmp_path / "b", 2)
    resumed = _train(tmp_path / "b", 4, resume=True)
    for a, b in zip(straight.ppo.actor.state_dict().values(), resumed.ppo.actor.state_dict().values()):
        assert torch.allclose(a, b, rtol=0, atol=1e-6), (a - b).abs().max()


def test_rollout_and_update_do_not_sync_the_host():
    from train.ppo import PPO
    from train.runner import EpisodeStats

    torch.manual_seed(0)
    env = FakeTrackingEnv(1024, device="cuda:0")
    cfg = _cfg("unused", 1)
    ppo = PPO(env.obs_dim, env.act_dim, env.num_worlds, cfg.ppo, cfg.network, device="cuda:0", precision="bf16")
    stats = EpisodeStats(env.num_worlds, ppo.device)
    obs = env.reset()
    for _ in range(2):  # the second pass runs with every lazily created tensor in place
        torch.cuda.synchronize()
        torch.cuda.set_sync_debug_mode("error")  # any host synchronisation raises
        try:
            with torch.no_grad():
                for _ in range(cfg.ppo.horizon):
                    actions = ppo.act(obs)
                    obs, reward, done, info = env.step(actions)
                    ppo.process_step(reward, done, info)
                    stats.add(reward, done, info)
                ppo.compute_returns(obs)
            ppo.update()
        finally:
            torch.cuda.set_sync_debug_mode("default")
        stats.read()  # the one read per iteration
        stats.clear()
