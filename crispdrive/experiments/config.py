"""Typed configuration of `crispdrive experiment`: the budget every row of a table shares, with named presets.

One ExperimentConfig fixes the data, the world-model and policy presets (plus overrides), the training seeds, the
evaluation routes and the open-loop set — so every row of a table (and every table run into the same directory)
trains and is evaluated under the same budget; only the row's own switches differ (crispdrive/experiments/tables.py).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

from ..core.style import NAMED_STYLES

STYLES = tuple(NAMED_STYLES)  # the named styles, conservative to aggressive (crispdrive.core.style)


@dataclass(frozen=True)
class ExperimentConfig:
    wm_preset: str = "demo"
    policy_preset: str = "demo"
    wm: dict = field(default_factory=dict)  # overrides on top of the world-model preset, for every row
    policy: dict = field(default_factory=dict)  # overrides on top of the policy preset, for every row
    episodes: int = 60  # expert episodes collected for training (when no --data is given)
    collect_max_steps: int | None = None
    seeds: tuple[int, ...] = (0,)  # training seeds: each row is trained once per seed; mean +- std over them
    eval_seeds: tuple[int, ...] = (1_000_000,)  # crisp-bench evaluation seeds (each = the 15 scenario types)
    eval_scenarios: tuple[str, ...] = ()  # empty = every scenario type
    eval_max_steps: int | None = None
    styles: tuple[str, ...] = STYLES
    workers: int = 2
    # open-loop rollout metrics (FID / FVD / NTA-IoU / NTL-IoU; crispdrive/eval/openloop.py)
    openloop_episodes: int = 6  # held-out expert episodes with semantic masks, validation seeds
    openloop_train_episodes: int = 8  # episodes with semantic masks the segmenter / feature extractor learns from
    openloop_seed_start: int = 900_000  # training-range seeds no training episode uses (data starts at 0)
    segmenter_steps: int = 600
    horizons_s: tuple[float, ...] = (1.0, 3.0, 5.0, 10.0)
    latency_repeats: int = 30

    def __post_init__(self) -> None:
        if not self.seeds:
            raise ValueError("ExperimentConfig.seeds: give at least one training seed")
        if not self.eval_seeds:
            raise ValueError("ExperimentConfig.eval_seeds: give at least one evaluation seed")
        for name in ("episodes", "workers", "openloop_episodes", "openloop_train_episodes", "segmenter_steps",
                     "latency_repeats"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"ExperimentConfig.{name}={getattr(self, name)!r} must be >= 1")
        bad = [s for s in self.styles if s not in STYLES]
        if bad or len(self.styles) < 2:
            raise ValueError(f"ExperimentConfig.styles={self.styles!r}: two or more of {', '.join(STYLES)}")

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(asdict(self)))

    def override(self, **kw: Any) -> "ExperimentConfig":
        known = {f.name: f for f in fields(self)}
        bad = set(kw) - set(known)
        if bad:
            raise ValueError(f"unknown experiment options {sorted(bad)}; known: {sorted(known)}")
        for k in ("seeds", "eval_seeds", "eval_scenarios", "styles", "horizons_s"):
            if k in kw and not isinstance(kw[k], tuple):
                v = kw[k]
                kw[k] = tuple(v) if isinstance(v, (list, tuple)) else (v,)
        return replace(self, **kw)


PRESETS: dict[str, ExperimentConfig] = {
    # Seconds: the smoke tests (tiny models, a few short routes).
    "debug": ExperimentConfig(wm_preset="debug", policy_preset="debug", episodes=4, collect_max_steps=40,
                              eval_scenarios=("HighwayMerge", "PedestrianCrossing"), eval_max_steps=20, workers=1,
                              openloop_episodes=2, openloop_train_episodes=2, segmenter_steps=5,
                              horizons_s=(1.0, 1.5), latency_repeats=3, policy={"grpo_max_steps": 10}),
    # Minutes per row on 2 CPU cores: every table at demo scale in one sitting. A shorter world-model and policy
    # budget than `crispdrive demo` (which trains one system, not a dozen): 250 dynamics steps, 30 PPO updates,
    # 2 GRPO updates, one evaluation seed (15 routes x 3 styles), one training seed.
    "demo": ExperimentConfig(wm={"steps": 250}, policy={"updates": 30, "grpo_updates": 2, "groups_per_update": 2,
                                                        "group_size": 4, "grpo_max_steps": 150}),
    # The budget issue 24 asks for: the bench world-model and policy presets (the recipe of the headline), 3 training
    # seeds per row, the whole crisp-bench (the 5 evaluation seeds: 75 routes) in the 3 styles. `crispdrive
    # experiment TABLE --preset bench --out D --plan` counts what a table needs; on 2 CPU cores it is hours per
    # table, not the 2.5 (BENCHMARKS.md "The bench experiment budget").
    "bench": ExperimentConfig(wm_preset="bench", policy_preset="bench", seeds=(0, 1, 2),
                              eval_seeds=(1_000_000, 1_000_001, 1_000_002, 1_000_003, 1_000_004)),
    # The paper's protocol for GPU users: paper presets, 5 training seeds, the 5 crisp-bench evaluation seeds.
    "paper": ExperimentConfig(wm_preset="paper", policy_preset="paper", episodes=2000, seeds=(0, 1, 2, 3, 4),
                              eval_seeds=(1_000_000, 1_000_001, 1_000_002, 1_000_003, 1_000_004), workers=8,
                              openloop_episodes=50, openloop_train_episodes=100, segmenter_steps=20_000),
}


def get_preset(name: str) -> ExperimentConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown experiment preset {name!r}; known presets: {', '.join(PRESETS)}") from None
