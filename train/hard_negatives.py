"""Progressive hard-negative mining: clip sampling weights from periodic full-training-set evaluations.

As the released code (ZhengyiLuo/PHC phc/learning/im_amp.py `eval`, phc/utils/motion_lib_base.py
`update_soft_sampling_weight` / `update_hard_sampling_weight`):
- "soft" (auto_pmcp_soft, the default): every failed clip's counter goes up by one per evaluation;
  sampling weight is proportional to the cumulative count (clips that never failed get 0). An
  evaluation with no failure switches to uniform sampling; the counts are kept, so the next
  evaluation with failures returns to the cumulative weights.
- "hard" (auto_pmcp): uniform over the clips that failed in the latest evaluation; uniform over
  all clips when none failed.

Q_hard is the support of the mined distribution: the clips with weight > 0, or empty while the
uniform fallback is in use (before any evaluation or after one with no failure), so that the
logged size of Q_hard reads as "how many clips are hard", not the clip count.

Per-update failure masks are kept so the hard set for the next primitive (failures of the last
few evaluation rounds, ZhengyiLuo/PHC scripts/pmcp) can be read with `failed_in_last`.
The weights go to the env through `env.set_clip_weights(miner.weights())`.

`uniform_mix` (0 by default, as the released code) keeps that fraction of the sampling mass uniform
over the support while mined weights are in use; a setting, so a resumed run takes the one it is
given, not the checkpoint's. With the runner's frequent evaluations the
cumulative counts soon put every sample on the clips that keep failing and none on the others,
which are then forgotten (docs/training.md, the mining A/B of 2026-12-21).

`support` (optional (num_clips,) bool) restricts mining to a subset of the clips: a later PHC+
primitive trains on the clips its predecessor failed, so failures outside the subset are not
counted and the uniform fallback is uniform over the subset.
"""

from __future__ import annotations

import torch

MODES = ("soft", "hard")


class HardNegativeMiner:
    def __init__(self, num_clips: int, device=None, mode: str = "soft", support: torch.Tensor | None = None,
                 uniform_mix: float = 0.0):
        if num_clips < 1:
            raise ValueError(f"HardNegativeMiner: num_clips must be >= 1, got {num_clips}")
        if mode not in MODES:
            raise ValueError(f"HardNegativeMiner: unknown mode {mode!r}; expected one of {MODES}")
        _check_uniform_mix(uniform_mix)
        self.num_clips, self.mode, self.uniform_mix = num_clips, mode, float(uniform_mix)
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        if support is None:
            support = torch.ones(num_clips, dtype=torch.bool)
        support = torch.as_tensor(support)
        if support.shape != (num_clips,) or support.dtype != torch.bool or not bool(support.any()):
            raise ValueError(f"HardNegativeMiner: 'support' must be a bool tensor of shape ({num_clips},) with at "
                             f"least one True, got {support.dtype} {tuple(support.shape)}")
        self.support = support.to(self.device).clone()
        self.failure_counts = torch.zeros(num_clips, dtype=torch.long, device=self.device)
        self.latest_failed = torch.zeros(num_clips, dtype=torch.bool, device=self.device)
        self.failed_history: list[torch.Tensor] = []  # one (clips,) bool mask per update
        self.history: list[tuple[int, int]] = []  # (update index, size of Q_hard after it)
        self.num_updates = 0

    def update(self, failed: torch.Tensor) -> None:
        """Record one evaluation round: failed is a (num_clips,) bool tensor, True = clip failed."""
        if failed.shape != (self.num_clips,) or failed.dtype != torch.bool:
            raise ValueError(f"HardNegativeMiner.update: 'failed' must be a bool tensor of shape ({self.num_clips},), "
                             f"got {failed.dtype} {tuple(failed.shape)}")
        failed = failed.to(self.device) & self.support  # clips outside the subset are not mined
        self.failure_counts += failed.long()
        self.latest_failed = failed.clone()
        self.failed_history.append(self.latest_failed)
        self.num_updates += 1
        # One host sync per evaluation round (not per step), for the log.
        self.history.append((self.num_updates, int(self.q_hard.numel())))

    def _mined_mass(self) -> torch.Tensor:
        """Unnormalised mined weights; all zero means 'fall back to uniform'."""
        if not bool(self.latest_failed.any()):  # nothing failed in the latest round (or no round yet)
            return torch.zeros(self.num_clips, dtype=torch.float64, device=self.device)
        if self.mode == "soft":
            return self.failure_counts.to(torch.float64)
        return self.latest_failed.to(torch.float64)

    def weights(self) -> torch.Tensor:
        """(num_clips,) float64 sampling probabilities, summing to 1."""
        mass = self._mined_mass()
        total = mass.sum()
        uniform = self.support.to(torch.float64)
        uniform = uniform / uniform.sum()  # over the subset (every clip without one)
        if total <= 0:
            return uniform
        return (1.0 - self.uniform_mix) * (mass / total) + self.uniform_mix * uniform

    @property
    def q_hard(self) -> torch.Tensor:
        """Indices (long) of the clips in the hard set; empty while sampling is uniform."""
        return torch.nonzero(self._mined_mass() > 0).flatten()

    def failed_in_last(self, rounds: int) -> torch.Tensor:
        """Indices of clips that failed in any of the last `rounds` evaluations."""
        if rounds < 1:
            raise ValueError(f"HardNegativeMiner.failed_in_last: rounds must be >= 1, got {rounds}")
        union = torch.zeros(self.num_clips, dtype=torch.bool, device=self.device)
        for mask in self.failed_history[-rounds:]:
            union |= mask
        return torch.nonzero(union).flatten()

    def state_dict(self) -> dict:
        return {
            "mode": self.mode,
            "uniform_mix": self.uniform_mix,
            "support": self.support.clone(),
            "failure_counts": self.failure_counts.clone(),
            "latest_failed": self.latest_failed.clone(),
            "failed_history": torch.stack(self.failed_history) if self.failed_history
            else torch.zeros(0, self.num_clips, dtype=torch.bool, device=self.device),
            "history": torch.tensor(self.history, dtype=torch.long).reshape(-1, 2),
            "num_updates": self.num_updates,
        }

    def load_state_dict(self, state: dict) -> None:
        counts = state["failure_counts"]
        if counts.shape != (self.num_clips,):
            raise ValueError(f"HardNegativeMiner.load_state_dict: field 'failure_counts' has shape "
                             f"{tuple(counts.shape)}, expected ({self.num_clips},)")
        if state["mode"] not in MODES:
            raise ValueError(f"HardNegativeMiner.load_state_dict: field 'mode' is {state['mode']!r}; expected one of {MODES}")
        self.mode = state["mode"]
        # uniform_mix is a sampling setting, not state: the configured value stays (a resumed
        # run may change it; the state's is a record of what the run used until then)
        if "support" in state:
            if state["support"].shape != (self.num_clips,):
                raise ValueError(f"HardNegativeMiner.load_state_dict: field 'support' has shape "
                                 f"{tuple(state['support'].shape)}, expected ({self.num_clips},)")
            self.support = state["support"].to(self.device, torch.bool).clone()
        self.failure_counts = counts.to(self.device, torch.long).clone()
        self.latest_failed = state["latest_failed"].to(self.device, torch.bool).clone()
        self.failed_history = [m.to(self.device, torch.bool).clone() for m in state["failed_history"]]
        self.history = [(int(i), int(n)) for i, n in state["history"].tolist()]
        self.num_updates = int(state["num_updates"])


def _check_uniform_mix(value: float) -> None:
    if not 0.0 <= value <= 1.0:  # NaN fails too
        raise ValueError(f"HardNegativeMiner: uniform_mix must be in [0, 1], got {value}")


def mining_round(miner: HardNegativeMiner, failed: torch.Tensor | None, env, clip_names: list[str],
                 device) -> dict:
    """One mining round after an evaluation, on every rank together: rank 0's miner takes its
    evaluation's failures (``failed``; None on the other ranks), and every rank's env gets rank
    0's weights. Returns rank 0's log entries (mining/q_hard_size, mining/q_hard_clips), {} elsewhere."""
    from train import distributed

    main = distributed.is_main()
    if main:
        miner.update(failed.to(device))
        weights = miner.weights().to(torch.float32)
    else:
        weights = torch.zeros(len(clip_names), device=device)
    if distributed.is_distributed():  # the others hold zeros: the sum is rank 0's weights
        distributed.all_reduce_sum_(weights)
    env.set_clip_weights(weights)
    if not main:
        return {}
    hard = miner.q_hard.tolist()
    return {"mining/q_hard_size": len(hard), "mining/q_hard_clips": [clip_names[i] for i in hard]}
