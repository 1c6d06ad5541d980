"""The reward terms the simulator logs: the names here are the ones of `crispdrive.core.reward`, where the reward
formula, the raw quantities and `RewardWeights` live (one definition for NumPy and torch)."""

from ..core.reward import (RAW_NAMES, TERM_NAMES, RawRewardQuantities, RewardWeights, reward_terms,  # noqa: F401
                           total_reward)

__all__ = ["TERM_NAMES", "RAW_NAMES", "RawRewardQuantities", "RewardWeights", "reward_terms", "total_reward"]
