"""Environments over the Simulator; the trainer contract is ``protocol.py``."""

from warp_sim.envs.config import ImitationConfig, eval_config
from warp_sim.envs.imitation import ImitationEnv

__all__ = ["ImitationConfig", "ImitationEnv", "eval_config"]
