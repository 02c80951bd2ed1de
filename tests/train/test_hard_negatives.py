"""Hard-negative mining from scripted failure lists: cumulative (soft) and latest-only (hard)
weights, uniform fallback, Q_hard and its history, state round trip."""

import pytest
import torch

from train.hard_negatives import HardNegativeMiner


def _mask(num_clips, failed_ids):
    mask = torch.zeros(num_clips, dtype=torch.bool)
    mask[list(failed_ids)] = True
    return mask


def test_soft_weights_follow_cumulative_failures():
    miner = HardNegativeMiner(5)
    torch.testing.assert_close(miner.weights(), torch.full((5,), 0.2, dtype=torch.float64))  # no evaluation yet
    assert miner.q_hard.numel() == 0

    script = [[1, 3], [3], [], [0, 3]]
    # Expected after each round, by hand: counts [0,1,0,1,0] -> [0,1,0,2,0] -> uniform -> [1,1,0,3,0].
    expected = [
        [0, 0.5, 0, 0.5, 0],
        [0, 1 / 3, 0, 2 / 3, 0],
        [0.2] * 5,
        [0.2, 0.2, 0, 0.6, 0],
    ]
    expected_q = [[1, 3], [1, 3], [], [0, 1, 3]]
    for failed_ids, w, q in zip(script, expected, expected_q):
        miner.update(_mask(5, failed_ids))
        torch.testing.assert_close(miner.weights(), torch.tensor(w, dtype=torch.float64))
        assert miner.q_hard.tolist() == q
    assert miner.failure_counts.tolist() == [1, 1, 0, 3, 0]
    assert miner.history == [(1, 2), (2, 2), (3, 0), (4, 3)]
    assert miner.failed_in_last(2).tolist() == [0, 3]
    assert miner.failed_in_last(10).tolist() == [0, 1, 3]


def test_hard_mode_is_uniform_over_latest_failures():
    miner = HardNegativeMiner(4, mode="hard")
    miner.update(_mask(4, [0, 1, 2]))
    miner.update(_mask(4, [2]))
    torch.testing.assert_close(miner.weights(), torch.tensor([0, 0, 1.0, 0], dtype=torch.float64))
    assert miner.q_hard.tolist() == [2]
    miner.update(_mask(4, []))
    torch.testing.assert_close(miner.weights(), torch.full((4,), 0.25, dtype=torch.float64))
    assert miner.history == [(1, 3), (2, 1), (3, 0)]


def test_state_dict_round_trip_and_bad_input():
    miner = HardNegativeMiner(3)
    miner.update(_mask(3, [2]))
    miner.update(_mask(3, [1, 2]))
    restored = HardNegativeMiner(3)
    restored.load_state_dict(miner.state_dict())
    torch.testing.assert_close(restored.weights(), miner.weights())
    assert restored.history == miner.history and restored.num_updates == 2
    assert restored.failed_in_last(1).tolist() == [1, 2]
    restored.update(_mask(3, [0]))  # keeps accumulating from the restored counts
    assert restored.failure_counts.tolist() == [1, 1, 2]

    with pytest.raises(ValueError, match="failure_counts"):
        HardNegativeMiner(4).load_state_dict(miner.state_dict())
    with pytest.raises(ValueError, match="bool tensor of shape"):
        miner.update(torch.zeros(3))
    with pytest.raises(ValueError, match="unknown mode"):
        HardNegativeMiner(3, mode="medium")


def test_support_restricts_mining_to_a_subset():
    # a later primitive mines only among the clips its predecessor failed: clips 1, 2, 4 of 5
    support = _mask(5, [1, 2, 4])
    miner = HardNegativeMiner(5, support=support)
    torch.testing.assert_close(miner.weights(), torch.tensor([0, 1 / 3, 1 / 3, 0, 1 / 3], dtype=torch.float64))
    miner.update(_mask(5, [0, 2, 3]))  # 0 and 3 lie outside the subset: not counted
    torch.testing.assert_close(miner.weights(), torch.tensor([0, 0, 1.0, 0, 0], dtype=torch.float64))
    assert miner.q_hard.tolist() == [2] and miner.history == [(1, 1)]
    miner.update(_mask(5, [0]))  # only an outside clip failed: uniform over the subset again
    torch.testing.assert_close(miner.weights(), torch.tensor([0, 1 / 3, 1 / 3, 0, 1 / 3], dtype=torch.float64))
    restored = HardNegativeMiner(5)
    restored.load_state_dict(miner.state_dict())
    assert torch.equal(restored.support, support)
    with pytest.raises(ValueError, match="support"):
        HardNegativeMiner(5, support=torch.zeros(5, dtype=torch.bool))


def test_uniform_mix_keeps_a_share_of_samples_on_every_clip():
    # counts [0, 1, 0, 3] of 4 clips, a quarter of the mass uniform (by hand: 0.75 * [0, 1/4, 0, 3/4]
    # + 0.25 * [1/4] * 4)
    miner = HardNegativeMiner(4, uniform_mix=0.25)
    miner.update(_mask(4, [1, 3]))
    miner.update(_mask(4, [3]))
    miner.update(_mask(4, [3]))
    torch.testing.assert_close(miner.weights(),
                               torch.tensor([0.0625, 0.25, 0.0625, 0.625], dtype=torch.float64))
    assert miner.q_hard.tolist() == [1, 3]  # the hard set is still the mined one
    mined_state = miner.state_dict()
    miner.update(_mask(4, []))  # nothing failed: uniform, as without the mix
    torch.testing.assert_close(miner.weights(), torch.full((4,), 0.25, dtype=torch.float64))

    # within a subset the uniform share goes to the subset only
    subset = HardNegativeMiner(4, support=_mask(4, [0, 1]), uniform_mix=0.5)
    subset.update(_mask(4, [1]))
    torch.testing.assert_close(subset.weights(), torch.tensor([0.25, 0.75, 0, 0], dtype=torch.float64))

    # a setting, not state: a resumed miner keeps the mix it is given, with the restored counts
    restored = HardNegativeMiner(4, uniform_mix=0.5)
    restored.load_state_dict(mined_state)
    assert restored.uniform_mix == 0.5 and mined_state["uniform_mix"] == 0.25
    torch.testing.assert_close(restored.weights()[3], torch.tensor(0.5 * 0.75 + 0.5 * 0.25, dtype=torch.float64))
    old_state = miner.state_dict()
    del old_state["uniform_mix"]  # a checkpoint written before the field loads
    HardNegativeMiner(4).load_state_dict(old_state)
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="uniform_mix must be in"):
            HardNegativeMiner(4, uniform_mix=bad)
