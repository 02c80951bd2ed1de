"""Hard-negative mining in the runner: each periodic clip evaluation feeds the miner, whose
weights reach env.set_clip_weights; |Q_hard| and the clip names are in metrics.jsonl; the
miner's state travels in the checkpoint; a clip subset (a later primitive) is respected."""

import dataclasses
import json

import pytest
import torch

from fake_tracking_env import FakeTrackingEnv, tiny_config
from train.config import MiningConfig
from train.hard_negatives import HardNegativeMiner
from train.runner import Runner

SCRIPT = [[1, 3], [3], [], [0, 3]]  # failed clips of evaluations 1..4 (of 4 clips)


class ScriptedEvaluator:
    """Stands in for ClipEvaluator: the failures of the n-th call are SCRIPT[n] (policy ignored)."""

    def __init__(self, start: int = 0):
        self.calls = start

    def __call__(self, policy):
        assert policy(torch.zeros(2, 4)).shape == (2, 2)
        failed = torch.zeros(4, dtype=torch.bool)
        failed[SCRIPT[self.calls]] = True
        self.calls += 1
        return {"succ": 1.0 - failed.float().mean().item(), "failed": failed}


def mining_config(out_dir, **run_fields):
    cfg = tiny_config(out_dir, num_worlds=32, eval_every=1, **run_fields)
    return dataclasses.replace(cfg, mining=MiningConfig(enabled=True))


def _mask(ids, n=4):
    m = torch.zeros(n, dtype=torch.bool)
    m[ids] = True
    return m


def test_miner_weights_reach_the_env_and_the_log(tmp_path):
    torch.manual_seed(0)
    env = FakeTrackingEnv(32)
    runner = Runner(env, mining_config(tmp_path, max_iterations=4), evaluator=ScriptedEvaluator())
    runner.learn()
    reference = HardNegativeMiner(4)
    expected = [reference.weights().float()]  # the fresh run starts from the miner's (uniform) weights
    for failed in SCRIPT:
        reference.update(_mask(failed))
        expected.append(reference.weights().float())
    assert len(env.clip_weight_calls) == 5
    for got, want in zip(env.clip_weight_calls, expected):
        torch.testing.assert_close(got, want)
    torch.testing.assert_close(env.clip_weights, torch.tensor([0.2, 0.2, 0.0, 0.6]))  # counts 1, 1, 0, 3

    lines = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["mining/q_hard_size"] for r in lines] == [2, 2, 0, 3]
    assert [r["mining/q_hard_clips"] for r in lines] == [["clip1", "clip3"], ["clip1", "clip3"], [],
                                                          ["clip0", "clip1", "clip3"]]
    assert [r["eval/succ"] for r in lines] == [0.5, 0.75, 1.0, 0.5]
    ckpt = torch.load(tmp_path / "latest.pt", weights_only=True)
    assert ckpt["mining"]["failure_counts"].tolist() == [1, 1, 0, 3]


def test_uniform_mix_reaches_the_env(tmp_path):
    torch.manual_seed(0)
    env = FakeTrackingEnv(32)
    cfg = tiny_config(tmp_path, num_worlds=32, eval_every=1, max_iterations=4)
    cfg = dataclasses.replace(cfg, mining=MiningConfig(enabled=True, uniform_mix=0.5))
    Runner(env, cfg, evaluator=ScriptedEvaluator()).learn()
    # counts 1, 1, 0, 3 (as above): half of [0.2, 0.2, 0, 0.6] and half uniform
    torch.testing.assert_close(env.clip_weights, torch.tensor([0.225, 0.225, 0.125, 0.425]))
    with pytest.raises(ValueError, match="uniform_mix"):
        MiningConfig(enabled=True, uniform_mix=2.0)


def test_mining_resume_keeps_the_counts(tmp_path):
    torch.manual_seed(0)
    Runner(FakeTrackingEnv(32), mining_config(tmp_path, max_iterations=2), evaluator=ScriptedEvaluator()).learn()
    torch.manual_seed(0)
    env = FakeTrackingEnv(32)
    runner = Runner(env, mining_config(tmp_path, max_iterations=4, resume=True), evaluator=ScriptedEvaluator(2))
    runner.learn()
    assert runner.miner.failure_counts.tolist() == [1, 1, 0, 3] and runner.miner.num_updates == 4
    torch.testing.assert_close(env.clip_weights, torch.tensor([0.2, 0.2, 0.0, 0.6]))


def test_mining_within_a_subset(tmp_path):
    torch.manual_seed(0)
    env = FakeTrackingEnv(32)
    support = _mask([0, 1])
    Runner(env, mining_config(tmp_path, max_iterations=2), evaluator=ScriptedEvaluator(),
           mining_support=support).learn()
    torch.testing.assert_close(env.clip_weight_calls[0], torch.tensor([0.5, 0.5, 0.0, 0.0]))
    torch.testing.assert_close(env.clip_weight_calls[1], torch.tensor([0.0, 1.0, 0.0, 0.0]))  # 3 is outside


def test_mining_needs_the_evaluation(tmp_path):
    cfg = dataclasses.replace(tiny_config(tmp_path, num_worlds=8), mining=MiningConfig(enabled=True))
    with pytest.raises(ValueError, match="eval_every"):
        Runner(FakeTrackingEnv(8), cfg)
    with pytest.raises(ValueError, match="MiningConfig.mode"):
        MiningConfig(mode="medium")


def test_best_eval_checkpoint_is_the_peak_of_the_evaluations(tmp_path):
    from train.runner import best_eval_checkpoint, checkpoint_name

    torch.manual_seed(0)
    assert best_eval_checkpoint(tmp_path) is None  # no run yet
    cfg = tiny_config(tmp_path, num_worlds=32, eval_every=1, max_iterations=4, checkpoint_every=1)
    Runner(FakeTrackingEnv(32), cfg, evaluator=ScriptedEvaluator()).learn()
    # eval/succ 0.5, 0.75, 1.0, 0.5 (SCRIPT): the peak is iteration 3, not the latest
    assert best_eval_checkpoint(tmp_path) == tmp_path / checkpoint_name(3)
    peak_at_end = tmp_path / "again"
    cfg = tiny_config(peak_at_end, num_worlds=32, eval_every=1, max_iterations=3, checkpoint_every=1)
    Runner(FakeTrackingEnv(32), cfg, evaluator=ScriptedEvaluator()).learn()
    assert best_eval_checkpoint(peak_at_end) is None  # the peak is the last iteration: latest.pt
    (tmp_path / checkpoint_name(3)).unlink()  # not kept: the best of those on disk, iteration 2
    assert best_eval_checkpoint(tmp_path) == tmp_path / checkpoint_name(2)
    (tmp_path / checkpoint_name(2)).unlink()  # 1 (0.5) ties with 4, the last: latest.pt holds it
    assert best_eval_checkpoint(tmp_path) is None
    metrics = tmp_path / "metrics.jsonl"
    lines = metrics.read_text().splitlines()
    with open(metrics, "a") as f:
        f.write('{"iteration": 5, "eval/su')  # a killed writer's half line: skipped
    assert best_eval_checkpoint(tmp_path) is None
    metrics.write_text("\n".join([lines[0], "{not json", *lines[1:]]) + "\n")  # damage inside: refused
    with pytest.raises(ValueError, match=r"metrics.jsonl:2: not a JSON record"):
        best_eval_checkpoint(tmp_path)
    # NaN never wins, a later record on a tie does
    ties = tmp_path / "ties"
    ties.mkdir()
    for it in (1, 2, 3):
        (ties / checkpoint_name(it)).write_bytes(b"x")
    (ties / "metrics.jsonl").write_text("".join(json.dumps({"iteration": it, "eval/succ": v}) + "\n" for it, v in
                                                ((1, float("nan")), (2, 0.5), (3, 0.5), (4, 0.25))))
    assert best_eval_checkpoint(ties) == ties / checkpoint_name(3)


def test_a_resumed_run_takes_the_uniform_mix_it_is_given(tmp_path):
    torch.manual_seed(0)
    Runner(FakeTrackingEnv(32), mining_config(tmp_path, max_iterations=2), evaluator=ScriptedEvaluator()).learn()
    cfg = mining_config(tmp_path, max_iterations=4, resume=True)
    cfg = dataclasses.replace(cfg, mining=MiningConfig(enabled=True, uniform_mix=0.5))
    env = FakeTrackingEnv(32)
    runner = Runner(env, cfg, evaluator=ScriptedEvaluator(2))
    runner.learn()
    assert runner.miner.uniform_mix == 0.5 and runner.miner.failure_counts.tolist() == [1, 1, 0, 3]
    torch.testing.assert_close(env.clip_weights, torch.tensor([0.225, 0.225, 0.125, 0.425]))
