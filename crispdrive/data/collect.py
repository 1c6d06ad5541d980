"""Data collection: the privileged expert drives scenario routes; each finished episode is written atomically.

Jobs are (scenario, seed) pairs on training seeds, spread round-robin over scenario types. A rerun into the same
directory skips the episodes already on disk (resumable) and never writes one twice (the format refuses a second file
of one (scenario, seed, style), see `crispdrive.data.format`); Ctrl-C or a kill leaves only complete episode files
(the format writes through a temporary file and renames it).

The directory's `dataset.json` records the settings that define its episodes (`collect_settings`: cameras, image
size, semantic masks, the expert's noise and inattention, max_steps, ...; not the job list: episodes, scenarios,
seed_start, workers). A rerun with other settings is refused before any work, naming each setting and both values.

The jobs run on a backend (`crispdrive.utils.backends`: `local` worker processes, the default, or Ray actors with
`backend="ray"`); either gives the same episodes. A worker that dies mid-episode is replaced and its episode driven
again. The local workers die with this process (a `kill -9` leaves none writing) and ignore Ctrl-C: the first Ctrl-C
cancels the queued jobs, ends the workers (the episodes in flight are lost, never half-written) and raises
`Interrupted`, whose message says how many episodes were written.

`expert_styles="uniform"` has the expert drive each episode in its own style s ~ U[0, 1], drawn from the
(scenario, seed) pair so a resumed or re-run collection draws the same; the episode's meta records it as
`expert_style` (None: the unchanged expert) for the policy's style-conditioned expert-action term.

`driver` (default "expert") names who drives. Any other value is an agent spec (`crispdrive.eval.agents.make_agent`:
a policy run `RUN#ppo`, `sb3:PATH`, `onnx:FILE`, ...): that camera-only agent drives every episode in the episode's
style (moderate, 0.5, when the expert's is None) while the expert rides along unseen, so `action` is the agent's and
`expert_action` is the expert's decision in the state the agent reached (a DAgger-style label). These are the
world model's examples of what actions that are not the expert's reaction to the scene do to the road ahead
(issue 19). This package cannot build agents (evaluation is above it): `collect` takes the factory, `make_driver`,
from its caller; `driver` is the spec recorded in the directory's settings and in each episode's meta.
"""

from __future__ import annotations

import time
import uuid
import zlib
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from ..core.agent import Agent, CameraObservation
from ..sim.config import SimConfig
from ..sim.expert import Expert, ExpertConfig
from ..sim.scenarios import parse_scenarios
from ..sim.seeds import check_train_seed
from ..utils.settings import check_same_settings, normalise, with_defaults
from ..utils.backends import BackendSpec, check_backend, make_backend
from ..utils.workers import Interrupted, one_torch_thread
from .format import (cleanup_partial, episode_identity, find_episode, open_dataset, read_header, scan_episodes,
                     update_dataset_info, write_episode)

EXPERT_STYLES = ("none", "uniform")
EXPERT_DRIVER = "expert"
DEFAULT_AGENT_STYLE = 0.5  # an agent driver's style when the episode has no expert style (moderate)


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
    driver: str = EXPERT_DRIVER  # or an agent spec: that agent drives, the expert labels (module docstring)

    def __post_init__(self) -> None:
        if not isinstance(self.driver, str) or not self.driver.strip():
            raise ValueError(f"driver={self.driver!r}: 'expert' or an agent spec (a policy run RUN#ppo, sb3:PATH, "
                             "onnx:FILE)")
        if self.expert_styles not in EXPERT_STYLES:
            raise ValueError(f"expert_styles={self.expert_styles!r}; allowed: {', '.join(EXPERT_STYLES)}")
        if self.episodes < 1:
            raise ValueError(f"episodes={self.episodes} must be >= 1")
        if self.workers < 1:
            raise ValueError(f"workers={self.workers} must be >= 1")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps={self.max_steps} must be >= 1 (or None: drive each route to its end)")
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


def run_episode(scenario: str, seed: int, cfg: CollectConfig, out: str | None = None,
                driver: Agent | None = None, collection: str | None = None) -> dict:
    """Drive one route with the expert, or with `driver` (an agent, required when `cfg.driver` is not "expert") as
    the expert labels each step; write it under `out` (if given) and return a summary. `collection` (the id of the
    `collect` call that runs this job) is recorded in the file's header as its writer (`EpisodeHeader.writer`)."""
    from ..sim import make_env
    from .recorder import EpisodeRecorder

    if driver is None and cfg.driver != EXPERT_DRIVER:
        raise ValueError(f"driver={cfg.driver!r}: run_episode needs that agent (driver=...)")
    if driver is not None and cfg.driver == EXPERT_DRIVER:
        raise ValueError("run_episode(driver=...) with driver='expert': name the agent's spec in CollectConfig.driver")
    env = make_env(scenario, config=cfg.sim, render_semantic=cfg.record_semantic or cfg.sim.render_semantic)
    try:
        obs, info = env.reset(seed=seed)
        world = env.unwrapped.world
        expert_cfg = replace(cfg.expert, style=episode_style(scenario, seed, cfg))
        expert = Expert(expert_cfg)
        expert.reset(world, seed)
        agent_style = None
        if driver is not None:
            agent_style = DEFAULT_AGENT_STYLE if expert_cfg.style is None else float(expert_cfg.style)
            driver.setup(agent_style)
            driver.reset(f"{scenario}/{seed}", seed)
            extr, intr = env.unwrapped.rig.extrinsics(), env.unwrapped.rig.intrinsics()
        rec = EpisodeRecorder(env, record_semantic=cfg.record_semantic)
        rec.start(obs, info)
        terminated = truncated = False
        steps = 0
        t0 = time.perf_counter()
        while not (terminated or truncated):
            action = expert.act(world)  # the expert decides every step: its state stays current, its label is kept
            if driver is not None:
                cam = CameraObservation(obs["images"], extr, intr, float(obs["speed"][0]), int(obs["command"]),
                                        obs["target_point"], world.time)
                action = np.clip(np.nan_to_num(np.asarray(driver.act(cam), np.float32), nan=0.0), -1.0, 1.0)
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
                "driver": cfg.driver, "driver_style": agent_style,
                "description": world.scenario.description}
        episode = rec.finish(terminated=terminated, meta=meta)
        path = write_episode(out, episode, writer=collection) if out is not None else None
        return _summary(scenario, seed, steps, path, meta, rec.events, steps_per_s=steps / max(elapsed, 1e-9))
    finally:
        env.close()


def _summary(scenario: str, seed: int, steps: int, path, meta: dict, events: list,
             steps_per_s: float | None = None) -> dict:
    """What `run_episode` returns for an episode of `steps` steps written at `path` (None: not written)."""
    return {"scenario": scenario, "seed": int(seed), "steps": steps, "path": str(path) if path else None,
            "completion": meta.get("route_completion"), "end_reason": meta.get("end_reason"),
            "steps_per_s": steps_per_s, "collisions": sum(e.get("type") == "collision" for e in events)}


def written_summary(scenario: str, seed: int, cfg: CollectConfig, out: str | Path, collection: str) -> dict | None:
    """The summary of the episode of this job that the same `collect` call (`collection`) already wrote into `out` (as
    `run_episode` returns it, with `"found": True`), or None. A job is run again when its worker died; the episode may
    have been written before the worker died, and writing it twice is refused (`DuplicateEpisodeError`), so the job is
    done. An episode another writer put there meanwhile is not this call's: the write refuses it as before."""
    path = find_episode(out, {"scenario": scenario, "seed": int(seed),
                              "expert_style": episode_style(scenario, seed, cfg)})
    if path is None:
        return None
    h = read_header(path)
    if not collection or h.writer != collection:
        return None
    # the header's length counts the first observation too
    return {**_summary(scenario, seed, h.length - 1, path, h.meta, h.meta.get("events") or []), "found": True}


def _worker(args):
    scenario, seed, cfg, out, make_driver, collection = args
    found = written_summary(scenario, seed, cfg, out, collection)
    if found is not None:
        return found
    if make_driver is None:
        return run_episode(scenario, seed, cfg, out, collection=collection)
    driver = make_driver()
    try:
        return run_episode(scenario, seed, cfg, out, driver=driver, collection=collection)
    finally:
        driver.close()


# ------------------------------------------------------------------------------------------- the directory's settings
JOB_FIELDS = ("episodes", "scenarios", "seed_start", "workers")  # which jobs run, and how: not what an episode holds
SETTING_FLAGS = {"record_semantic": "--semantic", "max_steps": "--max-steps", "expert_styles": "--expert-styles",
                 "sim.image_width": "--image-size", "sim.image_height": "--image-size", "sim.num_cameras": "--cameras",
                 "sim.rig": "--rig", "expert.noise_std": "--noise", "expert.perturb_prob": "--perturb",
                 "expert.brake_prob": "--brake-perturb", "expert.inattentive_prob": "--inattention",
                 "expert.surge_prob": "--surge", "driver": "--agent"}


def collect_settings(cfg: CollectConfig) -> dict:
    """The settings that define a collection's episodes (everything but `JOB_FIELDS`), as recorded in JSON."""
    return {k: v for k, v in normalise(asdict(cfg)).items() if k not in JOB_FIELDS}


def check_collect_settings(out: Path, cfg: CollectConfig) -> None:
    """Create `out` recording `cfg`, or check that the collection there was made with the same settings (a setting
    an older crispdrive did not record counts as its default). ValueError naming each difference otherwise."""
    info = open_dataset(out, create=True, info={"kind": "expert-episodes", "collect": asdict(cfg)}).info
    recorded = info.get("collect")
    if recorded is None:
        n = len(scan_episodes(out))
        if n:
            raise ValueError(f"{out} holds {n} episodes whose collection settings are not recorded (its dataset.json "
                             "has no 'collect' entry): choose another --out")
        update_dataset_info(out, {**info, "kind": "expert-episodes", "collect": asdict(cfg)})
        return
    recorded = with_defaults({k: v for k, v in recorded.items() if k not in JOB_FIELDS},
                             collect_settings(CollectConfig()))
    check_same_settings(recorded, collect_settings(cfg), f"the collection in {out}", SETTING_FLAGS)


# ------------------------------------------------------------------------------------------------------- collecting
def job_identity(scenario: str, seed: int, cfg: CollectConfig) -> tuple:
    """The identity (`crispdrive.data.format.episode_identity`) the episode of a job will have."""
    return episode_identity({"scenario": scenario, "seed": seed, "expert_style": episode_style(scenario, seed, cfg)})


def _on_disk(out: Path) -> set[tuple]:
    return {episode_identity(r.meta) for r in scan_episodes(out)}


def collect(out: str | Path, cfg: CollectConfig, progress: bool = True,
            backend: BackendSpec | str | None = None, make_driver: Callable[[], Agent] | None = None) -> list[dict]:
    """Collect `cfg.episodes` episodes into `out` on `backend` (default local; `crispdrive.utils.backends`); returns
    one summary per episode written in this call. `make_driver` (a picklable factory, e.g.
    `functools.partial(crispdrive.agents.make_agent, cfg.driver)`) builds the agent that drives in each worker; it is
    required exactly when `cfg.driver` is not "expert". Ctrl-C raises `Interrupted` (a KeyboardInterrupt) once the
    workers are gone; the finished episodes stay."""
    backend = check_backend(backend)
    if (make_driver is None) != (cfg.driver == EXPERT_DRIVER):
        raise ValueError(f"driver={cfg.driver!r}: collect(make_driver=...) builds the agent that drives, and is "
                         "required exactly when the driver is not 'expert'")
    out = Path(out)
    check_collect_settings(out, cfg)
    cleanup_partial(out)
    before = _on_disk(out)
    jobs = [j for j in job_list(cfg) if job_identity(*j, cfg) not in before]
    results: list[dict] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc="collect", unit="ep")
    try:
        # an agent driver: one torch thread per worker, as evaluation's workers (utils.workers.one_torch_thread)
        init = None if make_driver is None else one_torch_thread
        with make_backend(backend, cfg.workers, initializer=init, what="collection") as pool:
            collection = uuid.uuid4().hex  # this call's id, its episode files' writer (`written_summary`)
            for _, summary in pool.map_unordered(_worker, [(sc, sd, cfg, str(out), make_driver, collection)
                                                           for sc, sd in jobs]):
                results.append(summary)
                if bar:
                    bar.update(1)
                    bar.set_postfix_str(f"{summary['scenario']} seed={summary['seed']}")
        cleanup_partial(out)  # every job done: a temporary file left by a worker that died mid-write goes too
    except KeyboardInterrupt:
        cleanup_partial(out)  # the temporary files of the episodes that were in flight
        raise Interrupted(_interrupted_message(out, before, len(jobs))) from None
    except BaseException:  # a failed job: nothing queued runs, no worker outlives this call
        cleanup_partial(out)
        raise
    finally:
        if bar:
            bar.close()
    return results


def _interrupted_message(out: Path, before: set[tuple], n_jobs: int) -> str:
    new = len(_on_disk(out) - before)
    return (f"{new} new episode{'s' if new != 1 else ''} written into {out}, {n_jobs - new} not collected "
            "(a rerun with the same settings collects them)")
