"""Route seeds: data collection and evaluation draw from disjoint ranges, so no evaluation route is ever trained on."""

from __future__ import annotations

TRAIN_SEEDS = range(0, 1_000_000)
EVAL_SEEDS = range(1_000_000, 2_000_000)


def is_eval_seed(seed: int) -> bool:
    return int(seed) in EVAL_SEEDS


def check_train_seed(seed: int) -> int:
    seed = int(seed)
    if seed not in TRAIN_SEEDS:
        raise ValueError(f"seed {seed} is not a training seed: data collection uses seeds in "
                         f"[{TRAIN_SEEDS.start}, {TRAIN_SEEDS.stop}); [{EVAL_SEEDS.start}, {EVAL_SEEDS.stop}) "
                         "is reserved for evaluation")
    return seed
