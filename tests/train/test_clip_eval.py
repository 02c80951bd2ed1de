"""The training-time clip evaluator agrees with the evaluation CLI's metrics on the same rollouts."""

import pathlib

import numpy as np
import pytest
import torch

from tests.warp_sim.envs.test_imitation import motions_path  # noqa: F401 (fixture)


SHIPPED_POLICY = pathlib.Path(__file__).resolve().parents[2] / "checkpoints" / "imitator" / "policy.safetensors"


def test_clip_evaluator_matches_eval_metrics(motions_path):  # noqa: F811
    from eval.imitation import evaluate, load_any_policy
    from train.clip_eval import ClipEvaluator
    from warp_sim.data.library import MotionLibrary
    from warp_sim.envs import ImitationConfig, ImitationEnv, eval_config

    lib = MotionLibrary.load(motions_path, device="cpu")
    cfg = eval_config(ImitationConfig(action_mode="residual"))
    # the shipped imitator (residual mode) tracks some of the six embedded clips and not others
    # (make demo: the bow and the left-turning walk succeed), so both outcomes are compared
    policy = load_any_policy(SHIPPED_POLICY, "cpu")

    env = ImitationEnv(lib, lib.num_clips, device="cpu", config=cfg)
    steps = torch.floor(lib.clip_durations / cfg.control_dt + 1e-4).long()
    assert torch.equal(steps, torch.as_tensor(lib.data.clip_len.astype(np.int64) - 1))
    result = ClipEvaluator(env, steps)(policy)

    metrics = evaluate(policy, lib, lambda n: ImitationEnv(lib, n, device="cpu", config=cfg), lib.num_clips, "cpu")
    failed_cli = {row["clip_id"] for row in metrics["per_clip"] if not row["success"]}
    failed_eval = set(torch.nonzero(result["failed"]).flatten().tolist())
    assert failed_eval == failed_cli
    assert 0 < len(failed_cli) < lib.num_clips, failed_cli  # both outcomes occur: the comparison means something
    # and the failing step of each clip: the share tracked before it, averaged
    n = steps.double()
    frac = [(row["fail_step"] if row["fail_step"] > 0 else int(n[row["clip_id"]])) / float(n[row["clip_id"]])
            for row in metrics["per_clip"]]
    assert result["mean_episode_fraction"] == pytest.approx(float(np.mean(frac)), abs=1e-6)
    assert result["succ"] == pytest.approx(1.0 - len(failed_cli) / lib.num_clips, abs=1e-6)
    assert 0.0 < result["mean_episode_fraction"] <= 1.0
