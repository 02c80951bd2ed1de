"""The PULSE distillation under torchrun's path: two CPU processes with gloo. The ranks see
different episodes but hold identical networks, optimizer and normalizer after every update;
mining weights come from rank 0 to both; rank 0 alone writes; 3 + 2 iterations resume bitwise
to 5; one process continues a two-rank checkpoint; the VQ codebook's restarts keep the ranks identical."""

import json
import os
import socket

import pytest
import torch
import torch.multiprocessing as mp

from fake_tracking_env import FakeTrackingEnv, tiny_config
from train import distributed
from train.config import RunConfig
from train.distill_pulse import DistillConfig, PulseConfig, PulseDistiller
from train.policy import export_policy, load_teacher
from train.pulse import PulseNetConfig
from train.runner import Runner

WORLD_SIZE, NUM_WORLDS, HORIZON = 2, 16, 4


class SelfGoalEnv(FakeTrackingEnv):
    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.obs_layout = {"goal": slice(0, 2), "self": slice(2, 4)}


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cfg(out_dir, iterations, resume, latent="vae"):
    vq = dict(latent="vq", latent_dim=8, vq_partitions=4, vq_codebook_size=16) if latent == "vq" else {}
    cfg = PulseConfig(
        net=PulseNetConfig(**{**dict(latent_dim=4, encoder_hidden=(16,), prior_hidden=(16,), decoder_hidden=(16,)),
                              **vq}),
        distill=DistillConfig(horizon=HORIZON, minibatch_size=32, mini_epochs=2, learning_rate=3e-3),
        run=RunConfig(num_worlds=NUM_WORLDS, device="cpu", precision="fp32", checkpoint_every=0, eval_every=1,
                      max_iterations=iterations, resume=resume, out=str(out_dir), seed=7))
    cfg.mining.enabled = True
    return cfg


def _failing_clips(policy):
    """Stands in for the clip evaluator (rank 0 only): clips 1 and 2 fail."""
    return {"succ": 0.5, "failed": torch.tensor([False, True, True, False])}


def _worker(rank, port, teacher, out_dir, result_dir, iterations, resume, latent="vae"):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(WORLD_SIZE), LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    assert distributed.init("cpu") == "cpu"
    try:
        torch.manual_seed(123 + rank)  # per-rank env seed, as train() does
        env = SelfGoalEnv(NUM_WORLDS)
        d = PulseDistiller(env, load_teacher(teacher), _cfg(out_dir, iterations, resume, latent),
                           evaluator=_failing_clips if rank == 0 else None)
        if latent == "vq":
            with torch.no_grad():
                d.nets.codebook[2:] = 100.0  # dead codes: the restarts must reach both ranks alike
        d.learn()
        torch.save({"iteration": d.iteration, "samples": d.samples, "nets": d.nets.state_dict(),
                    "obs_normalizer": d.obs_normalizer.state_dict(),
                    "adam_exp_avg_sq": [s["exp_avg_sq"] for s in d.optimizer.state_dict()["state"].values()],
                    "rollout_obs": d.buf_obs.clone(), "env_pos": env.pos.clone(),
                    "clip_weights": env.clip_weights.clone()},
                   os.path.join(result_dir, f"rank{rank}.pt"))
    finally:
        distributed.shutdown()


def _spawn(teacher, out_dir, result_dir, iterations, resume=False, latent="vae"):
    mp.spawn(_worker, args=(_free_port(), str(teacher), str(out_dir), str(result_dir), iterations, resume, latent),
             nprocs=WORLD_SIZE, join=True)
    return [torch.load(result_dir / f"rank{r}.pt", weights_only=True) for r in range(WORLD_SIZE)]


def _assert_same(a, b):
    for key in ("nets", "obs_normalizer"):
        for name in a[key]:
            assert torch.equal(a[key][name], b[key][name]), f"{key}.{name} differs"
    for x, y in zip(a["adam_exp_avg_sq"], b["adam_exp_avg_sq"], strict=True):
        assert torch.equal(x, y), "optimizer state differs"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("teacher")
    torch.manual_seed(5)
    runner = Runner(FakeTrackingEnv(8), tiny_config(tmp / "run", num_worlds=8))
    with torch.no_grad():
        runner.ppo.actor.net[-1].weight.normal_(0.0, 0.5)
    runner.save()
    teacher = export_policy(tmp / "run" / "latest.pt", tmp / "teacher.safetensors")
    out_dir = tmp_path_factory.mktemp("distill")
    results = _spawn(teacher, out_dir, tmp_path_factory.mktemp("first"), iterations=3)
    return teacher, out_dir, results, tmp_path_factory


def test_ranks_identical_rollouts_differ_rank_zero_writes(run):
    teacher, out_dir, (r0, r1), _ = run
    _assert_same(r0, r1)
    assert (r0["rollout_obs"] - r1["rollout_obs"]).abs().max() > 0.1
    expected = 3 * WORLD_SIZE * NUM_WORLDS * HORIZON + 1e-4  # both ranks' rollouts in the normalizer
    assert abs(float(r0["obs_normalizer"]["count"]) - expected) < 1e-6
    assert r0["samples"] == r1["samples"] == 3 * WORLD_SIZE * NUM_WORLDS * HORIZON
    # rank 0's mining weights reached rank 1's env: the failed clips 1 and 2 are the hard ones
    assert torch.equal(r0["clip_weights"], r1["clip_weights"])
    assert torch.equal(r1["clip_weights"] > 0, torch.tensor([False, True, True, False]))
    rows = [json.loads(x) for x in (out_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2, 3]  # one writer
    assert rows[-1]["mining/q_hard_clips"] == ["clip1", "clip2"] and rows[-1]["eval/succ"] == 0.5
    ckpt = torch.load(out_dir / "latest.pt", weights_only=True)
    assert ckpt["world_size"] == WORLD_SIZE and ckpt["iteration"] == 3
    assert (out_dir / "latest.rank1.pt").is_file() and not (out_dir / "latest.rank0.pt").exists()
    for name, value in ckpt["nets"].items():
        assert torch.equal(value, r0["nets"][name])


def test_resume_two_ranks_exact_and_one_rank_continues(run):
    teacher, out_dir, _, tmp_path_factory = run
    s0, s1 = _spawn(teacher, out_dir, tmp_path_factory.mktemp("resumed"), iterations=5, resume=True)
    straight_dir = tmp_path_factory.mktemp("straight")
    t0, t1 = _spawn(teacher, straight_dir, tmp_path_factory.mktemp("straight_results"), iterations=5)
    assert s0["iteration"] == 5 and s0["samples"] == 5 * WORLD_SIZE * NUM_WORLDS * HORIZON
    _assert_same(s0, s1)
    _assert_same(s0, t0)
    assert torch.equal(s0["env_pos"], t0["env_pos"]) and torch.equal(s1["env_pos"], t1["env_pos"])
    split = [json.loads(x) for x in (out_dir / "metrics.jsonl").read_text().splitlines()]
    straight = [json.loads(x) for x in (straight_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["loss/loss"] for r in split] == [r["loss/loss"] for r in straight]
    # one process goes on from the two-rank checkpoint with rank 0's envs
    torch.manual_seed(123)
    single = PulseDistiller(SelfGoalEnv(NUM_WORLDS), load_teacher(teacher), _cfg(out_dir, 6, True),
                            evaluator=_failing_clips)
    single.learn()
    assert single.iteration == 6 and single.samples == s0["samples"] + NUM_WORLDS * HORIZON


def test_vq_codebook_restarts_stay_identical_across_ranks(run):
    teacher, _, _, tmp_path_factory = run
    out_dir = tmp_path_factory.mktemp("vq")
    r0, r1 = _spawn(teacher, out_dir, tmp_path_factory.mktemp("vq_results"), iterations=2, latent="vq")
    _assert_same(r0, r1)  # codebook included: rank 0's restart values were broadcast
    rows = [json.loads(x) for x in (out_dir / "metrics.jsonl").read_text().splitlines()]
    assert sum(r["vq_restarted"] for r in rows) >= 1
    assert float(r0["nets"]["codebook"].abs().max()) < 100.0


def test_two_ranks_resume_a_one_process_run_with_the_miners_weights(run):
    # no per-rank state in a one-process checkpoint: both ranks start fresh envs, which must sample
    # the clips by the restored miner's weights, not uniformly (no iteration runs after the load)
    teacher, _, _, tmp_path_factory = run
    out_dir = tmp_path_factory.mktemp("single")
    torch.manual_seed(123)
    single = PulseDistiller(SelfGoalEnv(NUM_WORLDS), load_teacher(teacher), _cfg(out_dir, 2, False),
                            evaluator=_failing_clips)
    single.learn()
    expected = single.env.clip_weights.clone()
    assert torch.equal(expected > 0, torch.tensor([False, True, True, False]))
    r0, r1 = _spawn(teacher, out_dir, tmp_path_factory.mktemp("single_results"), iterations=2, resume=True)
    assert r0["iteration"] == 2
    assert torch.equal(r0["clip_weights"], expected) and torch.equal(r1["clip_weights"], expected)
