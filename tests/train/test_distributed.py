"""Two CPU processes with the gloo backend (the torchrun path of train/distributed.py): the ranks
see different episodes but hold identical networks, optimizer and normalizers after every update;
rank 0 alone writes; resume works with two ranks and with one."""

import json
import os
import socket

import pytest
import torch
import torch.multiprocessing as mp

from fake_tracking_env import FakeTrackingEnv, tiny_config
from train import distributed
from train.runner import Runner

WORLD_SIZE = 2
NUM_WORLDS = 32  # per rank
HORIZON = 16  # tiny_config's


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, port: int, out_dir: str, result_dir: str, iterations: int, resume: bool) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(WORLD_SIZE), LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    assert distributed.init("cpu") == "cpu"
    try:
        torch.manual_seed(123 + rank)  # per-rank env seed, as train.imitate does
        env = FakeTrackingEnv(NUM_WORLDS)
        cfg = tiny_config(out_dir, num_worlds=NUM_WORLDS, max_iterations=iterations, resume=resume,
                          checkpoint_every=0, seed=7)
        runner = Runner(env, cfg)
        runner.learn()
        ppo = runner.ppo
        torch.save({
            "iteration": runner.iteration, "samples": runner.samples,
            "actor": ppo.actor.state_dict(), "critic": ppo.critic.state_dict(),
            "obs_normalizer": ppo.obs_normalizer.state_dict(), "value_normalizer": ppo.value_normalizer.state_dict(),
            "adam_exp_avg_sq": [s["exp_avg_sq"] for s in ppo.optimizer.state_dict()["state"].values()],
            "rollout_obs": ppo.storage.obs_norm.clone(), "env_pos": env.pos.clone(),
        }, os.path.join(result_dir, f"rank{rank}.pt"))
    finally:
        distributed.shutdown()


def _spawn(out_dir, result_dir, iterations, resume=False):
    mp.spawn(_worker, args=(_free_port(), str(out_dir), str(result_dir), iterations, resume),
             nprocs=WORLD_SIZE, join=True)
    return [torch.load(result_dir / f"rank{r}.pt", weights_only=True) for r in range(WORLD_SIZE)]


def _assert_same_training_state(a, b):
    for key in ("actor", "critic", "obs_normalizer", "value_normalizer"):
        for name in a[key]:
            assert torch.equal(a[key][name], b[key][name]), f"{key}.{name} differs"
    for x, y in zip(a["adam_exp_avg_sq"], b["adam_exp_avg_sq"], strict=True):
        assert torch.equal(x, y), "optimizer state differs"


@pytest.fixture(scope="module")
def two_rank_run(tmp_path_factory):
    out_dir = tmp_path_factory.mktemp("run")
    results = _spawn(out_dir, tmp_path_factory.mktemp("first"), iterations=3)
    return out_dir, results, tmp_path_factory


def test_ranks_stay_identical_while_their_rollouts_differ(two_rank_run):
    out_dir, (r0, r1), _ = two_rank_run
    _assert_same_training_state(r0, r1)
    # different seeds per rank: different episodes (far apart, not rounding noise)
    assert (r0["rollout_obs"] - r1["rollout_obs"]).abs().max() > 0.1
    assert not torch.allclose(r0["env_pos"], r1["env_pos"])
    # the normalizers merged both ranks' samples: 3 rollouts of 2 x 32 worlds x 16 steps (+ the 1e-4 prior)
    expected = 3 * WORLD_SIZE * NUM_WORLDS * HORIZON + 1e-4
    assert abs(float(r0["obs_normalizer"]["count"]) - expected) < 1e-6
    assert abs(float(r0["value_normalizer"]["count"]) - expected) < 1e-6
    # the networks trained (not a broadcast-only no-op): rank 0 moved away from a fresh init
    torch.manual_seed(7)
    fresh = Runner(FakeTrackingEnv(NUM_WORLDS), tiny_config(out_dir / "unused", num_worlds=NUM_WORLDS, seed=7))
    moved = max((fresh.ppo.actor.state_dict()[n] - v).abs().max().item() for n, v in r0["actor"].items())
    assert moved > 1e-4


def test_only_rank_zero_writes_and_samples_count_all_ranks(two_rank_run):
    out_dir, (r0, r1), _ = two_rank_run
    assert r0["samples"] == r1["samples"] == 3 * WORLD_SIZE * NUM_WORLDS * HORIZON
    lines = [json.loads(x) for x in (out_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in lines] == [1, 2, 3]  # one writer: no duplicated lines
    assert lines[-1]["samples"] == r0["samples"]
    ckpt = torch.load(out_dir / "latest.pt", weights_only=True)
    assert ckpt["world_size"] == WORLD_SIZE and ckpt["iteration"] == 3
    for name, value in ckpt["ppo"]["actor"].items():
        assert torch.equal(value, r0["actor"][name])


def test_resume_with_two_ranks_is_exact_and_one_rank_continues(two_rank_run):
    out_dir, _, tmp_path_factory = two_rank_run
    # 3 + 2 iterations with two ranks end bitwise equal to 5 straight (per-rank state files)
    s0, s1 = _spawn(out_dir, tmp_path_factory.mktemp("resumed"), iterations=5, resume=True)
    straight_dir = tmp_path_factory.mktemp("straight")
    t0, t1 = _spawn(straight_dir, tmp_path_factory.mktemp("straight_results"), iterations=5)
    assert s0["iteration"] == s1["iteration"] == 5
    assert s0["samples"] == 5 * WORLD_SIZE * NUM_WORLDS * HORIZON
    _assert_same_training_state(s0, s1)
    _assert_same_training_state(s0, t0)
    assert torch.equal(s0["env_pos"], t0["env_pos"]) and torch.equal(s1["env_pos"], t1["env_pos"])
    split = [json.loads(x) for x in (out_dir / "metrics.jsonl").read_text().splitlines()]
    straight = [json.loads(x) for x in (straight_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in split] == [1, 2, 3, 4, 5]
    assert [r["loss/loss"] for r in split] == [r["loss/loss"] for r in straight]
    assert [r["mean_reward"] for r in split] == [r["mean_reward"] for r in straight]
    # one process continues the same run from the two-rank checkpoint (rank 0's envs)
    torch.manual_seed(123)
    single = Runner(FakeTrackingEnv(NUM_WORLDS), tiny_config(out_dir, num_worlds=NUM_WORLDS, max_iterations=6,
                                                             resume=True, checkpoint_every=0, seed=7))
    single.learn()
    assert single.iteration == 6
    assert single.samples == s0["samples"] + NUM_WORLDS * HORIZON


def test_two_ranks_resume_a_one_process_run(tmp_path):
    # a one-process checkpoint has no per-rank state: both ranks take its networks and start fresh envs
    torch.manual_seed(123)
    single = Runner(FakeTrackingEnv(NUM_WORLDS), tiny_config(tmp_path / "run", num_worlds=NUM_WORLDS,
                                                             max_iterations=2, checkpoint_every=0, seed=7))
    single.learn()
    r0, r1 = _spawn(tmp_path / "run", tmp_path, iterations=3, resume=True)
    assert r0["iteration"] == 3 and r0["samples"] == 2 * NUM_WORLDS * HORIZON + WORLD_SIZE * NUM_WORLDS * HORIZON
    _assert_same_training_state(r0, r1)
    assert (r0["rollout_obs"] - r1["rollout_obs"]).abs().max() > 0.1
    # the normalizer went on from the one-process statistics with both ranks' samples
    expected = 2 * NUM_WORLDS * HORIZON + WORLD_SIZE * NUM_WORLDS * HORIZON + 1e-4
    assert abs(float(r0["obs_normalizer"]["count"]) - expected) < 1e-6
