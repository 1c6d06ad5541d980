"""Data collection: the privileged expert drives scenario routes; each finished episode is written atomically.

Jobs are (scenario, seed) pairs on training seeds, spread round-robin over scenario types. A rerun into the same
directory skips the pairs already on disk (resumable); Ctrl-C or a kill leaves only complete episode files (the
format writes through a temporary file and renames it).

`expert_styles="uniform"` has the expert drive each episode in its own style s ~ U[0, 1], drawn from the
(scenario, seed) pair so a resumed or re-run collection draws the same; the episode's meta records it as
`expert_style` (None: the unchanged expert) for the policy's style-conditioned expert-action term.
"""

from __future__ import annotations

import multiprocessing as mp
import time
import zlib
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from ..sim.config import SimConfig
from ..sim.expert import Expert, ExpertConfig
from ..sim.scenarios import parse_scenarios
from ..sim.seeds import check_train_seed
from .format import cleanup_partial, open_dataset, scan_episodes, write_episode

EXPERT_STYLES = ("none", "uniform")


@dataclass(frozen=True)
class CollectConfig:
    episodes: int = 15
    scenarios: tuple[str, ...] = ()  # empty = all scenario types
    seed_start: int = 0
    workers: int = 1
    record_semantic: bool = False
    max_steps: int | None = None  # cut episodes short (debug); None = run to the end
    sim: SimConfig = field(default_factory=SimConfig)
    expert: ExpertConfig = field(default_factory=lambda: ExpertConfig(noise_std=0.05, perturb_prob=0.02,
                                                                      brake_prob=0.004, inattentive_prob=0.05))
    expert_styles: str = "none"  # "uniform": each episode's expert drives in its own style s ~ U[0, 1]

    def __post_init__(self) -> None:
        if self.expert_styles not in EXPERT_STYLES:
            raise ValueError(f"expert_styles={self.expert_styles!r}; allowed: {', '.join(EXPERT_STYLES)}")
        if self.episodes < 1:
            raise ValueError(f"episodes={self.episodes} must be >= 1")
        if self.workers < 1:
            raise ValueError(f"workers={self.workers} must be >= 1")
        check_train_seed(self.seed_start)


def job_list(cfg: CollectConfig) -> list[tuple[str, int]]:
    names = list(cfg.scenarios) or parse_scenarios(None)
    jobs = []
    for k in range(cfg.episodes):
        name = names[k % len(names)]
        seed = check_train_seed(cfg.seed_start + k // len(names))
        jobs.append((name, seed))
    return jobs


def episode_style(scenario: str, seed: int, cfg: CollectConfig) -> float | None:
    """The expert's style for one (scenario, seed) job: None (`expert_styles="none"`: ExpertConfig.style as given)
    or a U[0, 1] draw fixed by the job, rounded to 3 decimals."""
    if cfg.expert_styles == "none":
        return cfg.expert.style
    rng = np.random.default_rng([zlib.crc32(scenario.encode()), int(seed), 0x5717E])
    return round(float(rng.uniform()), 3)


def run_episode(scenario: str, seed: int, cfg: CollectConfig, out: str | None = None) -> dict:
    """Drive one route with the expert; write it under `out` (if given) and return a summary."""
    from ..sim import make_env
    from .recorder import EpisodeRecorder

    env = make_env(scenario, config=cfg.sim, render_semantic=cfg.record_semantic or cfg.sim.render_semantic)
    try:
        obs, info = env.reset(seed=seed)
        world = env.unwrapped.world
        expert_cfg = replace(cfg.expert, style=episode_style(scenario, seed, cfg))
        expert = Expert(expert_cfg)
        expert.reset(world, seed)
        rec = EpisodeRecorder(env, record_semantic=cfg.record_semantic)
        rec.start(obs, info)
        terminated = truncated = False
        steps = 0
        t0 = time.perf_counter()
        while not (terminated or truncated):
            action = expert.act(world)
            obs, reward, terminated, truncated, info = env.step(action)
            rec.step(action, obs, reward, info, expert_action=expert.clean_action)
            steps += 1
            if cfg.max_steps is not None and steps >= cfg.max_steps:
                break
        elapsed = time.perf_counter() - t0
        reason = next((e["type"] for e in reversed(rec.events) if e["type"] in
                       ("route_completed", "collision", "route_deviation", "agent_blocked", "route_timeout",
                        "tick_cap")), "max_steps")
        meta = {"scenario": scenario, "seed": int(seed), "abilities": list(world.scenario.abilities),
                "route_completion": float(info["route"]["completion"]), "end_reason": reason,
                "expert": asdict(expert_cfg), "expert_style": expert_cfg.style,
                "description": world.scenario.description}
        episode = rec.finish(terminated=terminated, meta=meta)
        path = write_episode(out, episode) if out is not None else None
        return {"scenario": scenario, "seed": int(seed), "steps": steps, "path": str(path) if path else None,
                "completion": meta["route_completion"], "end_reason": reason, "steps_per_s": steps / max(elapsed, 1e-9),
                "collisions": sum(e["type"] == "collision" for e in rec.events)}
    finally:
        env.close()


def _worker(args):
    scenario, seed, cfg, out = args
    return run_episode(scenario, seed, cfg, out)


def collect(out: str | Path, cfg: CollectConfig, progress: bool = True) -> list[dict]:
    """Collect `cfg.episodes` episodes into `out`; returns one summary per episode written in this call."""
    out = Path(out)
    open_dataset(out, create=True, info={"kind": "expert-episodes", "collect": asdict(cfg)})
    cleanup_partial(out)
    done = {(r.scenario, r.seed) for r in scan_episodes(out)}
    jobs = [j for j in job_list(cfg) if j not in done]
    results: list[dict] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc="collect", unit="ep")
    try:
        if cfg.workers == 1:
            for scenario, seed in jobs:
                results.append(run_episode(scenario, seed, cfg, str(out)))
                if bar:
                    bar.update(1)
                    bar.set_postfix_str(f"{scenario} seed={seed}")
        else:
            ctx = mp.get_context("spawn")  # GL contexts must not be inherited through fork
            with ProcessPoolExecutor(max_workers=cfg.workers, mp_context=ctx) as pool:
                pending = {pool.submit(_worker, (s, sd, cfg, str(out))) for s, sd in jobs}
                while pending:
                    finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                    for f in finished:
                        results.append(f.result())
                        if bar:
                            bar.update(1)
    finally:
        if bar:
            bar.close()
    return results
