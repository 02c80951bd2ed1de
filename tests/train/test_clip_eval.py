"""The training-time clip evaluator agrees with the evaluation CLI's metrics on the same rollouts."""

import numpy as np
import torch

from tests.warp_sim.envs.test_imitation import motions_path  # noqa: F401 (fixture)


def test_clip_evaluator_matches_eval_metrics(motions_path):  # noqa: F811
    from eval.imitation import evaluate
    from train.clip_eval import ClipEvaluator
    from warp_sim.data.library import MotionLibrary
    from warp_sim.envs import ImitationConfig, ImitationEnv, eval_config

    lib = MotionLibrary.load(motions_path, device="cpu")
    cfg = eval_config(ImitationConfig(action_mode="residual"))

    def policy(obs):  # replay the reference open loop: some clips fail, some may not
        return torch.zeros(obs.shape[0], 69)

    env = ImitationEnv(lib, lib.num_clips, device="cpu", config=cfg)
    steps = torch.floor(lib.clip_durations / cfg.control_dt + 1e-4).long()
    assert torch.equal(steps, torch.as_tensor(lib.data.clip_len.astype(np.int64) - 1))
    result = ClipEvaluator(env, steps)(policy)

    metrics = evaluate(policy, lib, lambda n: ImitationEnv(lib, n, device="cpu", config=cfg), lib.num_clips, "cpu")
    failed_cli = {row["clip_id"] for row in metrics["per_clip"] if not row["success"]}
    failed_eval = set(torch.nonzero(result["failed"]).flatten().tolist())
    assert failed_eval == failed_cli
    assert result["succ"] == 1.0 - len(failed_cli) / lib.num_clips
    assert 0.0 < result["mean_episode_fraction"] <= 1.0
