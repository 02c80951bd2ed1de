"""train.runner.EpisodeStats: per-iteration sums on the device, read once (hand-computed case)."""

import math

import torch

from train.runner import EpisodeStats


def test_episode_statistics_of_two_steps_of_three_worlds():
    stats = EpisodeStats(3, torch.device("cpu"))
    b = lambda *v: torch.tensor(v, dtype=torch.bool)  # noqa: E731
    # step 1: world 0 fails (terminated), world 2 diverged (flagged, reset, not a success)
    stats.add(torch.tensor([1.0, 2.0, 3.0]), b(1, 0, 1),
              {"terminated": b(1, 0, 0), "truncated": b(0, 0, 0), "diverged": b(0, 0, 1),
               "episode_length": torch.tensor([4, 0, 7], dtype=torch.int32), "contact_overflow": b(0, 1, 0)})
    # step 2: world 1 reaches its clip's end (truncated: a success)
    stats.add(torch.tensor([0.5, 0.5, 0.5]), b(0, 1, 0),
              {"terminated": b(0, 0, 0), "truncated": b(0, 1, 0), "diverged": b(0, 0, 0),
               "episode_length": torch.tensor([0, 9, 0], dtype=torch.int32), "contact_overflow": b(0, 1, 1)})
    out = stats.read()
    assert out["episodes"] == 3
    assert math.isclose(out["mean_reward"], 7.5 / 6)
    assert math.isclose(out["mean_episode_length"], (4 + 7 + 9) / 3)
    assert math.isclose(out["mean_episode_return"], (1.0 + 3.0 + 2.5) / 3)  # world 1: 2.0 + 0.5
    assert math.isclose(out["success"], 1 / 3)
    assert math.isclose(out["diverged"], 1 / 6) and math.isclose(out["contact_overflow"], 3 / 6)
