"""`crispdrive experiment`: train, evaluate and tabulate the rows of the paper's tables under one shared budget.

Layout of an experiment directory (every part resumes; nothing is trained twice):

    OUT/experiment.json           the resolved ExperimentConfig (a rerun with another budget is refused)
    OUT/shared/data               expert episodes (or --data)        OUT/shared/vae, latents   the frozen camera VAE
    OUT/shared/openloop_{train,eval}, segmenter.safetensors          open-loop metrics' data and networks
    OUT/wm/<key>/world_model      one world model per distinct (world-model switches, seed)
    OUT/runs/<key>/               one policy run per distinct (world model, policy switches, GRPO or not, seed);
                                  world_model/ (and policy/ for a GRPO run) are links to the runs it builds on
    OUT/eval/<key>/               crispdrive evaluate outputs;  OUT/units/<key>.json  cached measurements
    OUT/<table>.json, <table>.md  the tables (schema in docs/experiments.md)

The camera VAE is trained once per experiment and shared by every row and seed: it is the frozen perception
front-end, so the rows differ only in what the table varies (docs/experiments.md).

Why one module of this length: the workspace (what rows share) and the row runner are one resumable job, and the
directory layout above is the contract between them.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import shutil
import statistics
import time
from pathlib import Path

import numpy as np

from .config import ExperimentConfig
from .tables import (ABILITY_COLUMNS, CLOSED_LOOP_COLUMNS, COLUMNS, OPENLOOP_COLUMNS, SAFETY_COLUMNS, Row,
                     Table)

FORMAT = "crispdrive-experiment"
VERSION = 1


def _key(prefix: str, obj) -> str:
    digest = hashlib.sha1(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:10]
    return f"{prefix}-{digest}"


def _link(target: Path, link: Path) -> None:
    """A relative symlink `link -> target` (replaced when it points elsewhere)."""
    link.parent.mkdir(parents=True, exist_ok=True)
    rel = os.path.relpath(target, link.parent)
    if link.is_symlink():
        if os.readlink(link) == rel:
            return
        link.unlink()
    elif link.exists():
        raise ValueError(f"{link} exists and is not a link to {target}; move it away")
    os.symlink(rel, link)


@contextlib.contextmanager
def _locked(out: Path, name: str):
    """An exclusive advisory lock OUT/locks/<name>.lock: experiment processes run side by side into one directory
    (e.g. two tables at once) wait for each other instead of training the same artefact twice."""
    path = out / "locks" / f"{name}.lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _write_json(path: Path, obj) -> None:
    from ..utils.atomic import atomic_write_text

    atomic_write_text(path, json.dumps(obj, indent=1, default=float))


class RunKeys:
    """Where each (row, seed)'s world model and policy runs live in an experiment directory — pure functions of the
    budget and the row's switches, shared by the runner (Workspace) and the plan (`plan`), which trains nothing."""

    def __init__(self, out: str | Path, cfg: ExperimentConfig):
        self.out, self.cfg = Path(out), cfg

    def wm_config(self, row: Row, seed: int):
        from ..world_model.config import get_preset

        return get_preset(self.cfg.wm_preset).override(**{**self.cfg.wm, **row.wm, "seed": seed})

    def policy_config(self, row: Row, seed: int):
        from ..policy.config import get_preset

        return get_preset(self.cfg.policy_preset).override(**{**self.cfg.policy, **row.policy, "seed": seed,
                                                               "workers": self.cfg.workers})

    def wm_dir(self, row: Row, seed: int) -> Path:
        return self.out / "wm" / _key("wm", _wm_key_dict(self.wm_config(row, seed))) / "world_model"

    def ppo_dir(self, row: Row, seed: int) -> Path:
        key = _key("ppo", {"wm": str(self.wm_dir(row, seed)), "policy": _key_dict(self.policy_config(row, seed))})
        return self.out / "runs" / key

    @staticmethod
    def ppo_row(row: Row) -> Row:
        """The row whose PPO run a GRPO row (or an imagination latency) builds on: its PPO switches only."""
        return Row(row.name, wm=row.wm, policy={k: v for k, v in row.policy.items() if k in PPO_FIELDS})

    def grpo_dir(self, row: Row, seed: int) -> Path:
        ppo = self.ppo_dir(self.ppo_row(row), seed)
        return self.out / "runs" / _key("grpo", {"ppo": str(ppo), "policy": _key_dict(self.policy_config(row, seed))})

    def policy_dir(self, row: Row, seed: int) -> tuple[Path, str]:
        return (self.grpo_dir(row, seed), "grpo") if row.grpo else (self.ppo_dir(row, seed), "ppo")


class Workspace(RunKeys):
    """Builds (or finds) every artefact a row needs: data, VAE, world models, policies, evaluations, measurements."""

    def __init__(self, out: str | Path, cfg: ExperimentConfig, device: str = "auto", progress: bool = True,
                 data: str | Path | None = None, vae_from: str | Path | None = None):
        from ..utils.device import resolve_device

        super().__init__(out, cfg)
        self.progress = progress
        self.device = resolve_device(device)
        self.out.mkdir(parents=True, exist_ok=True)
        self._check_config()
        self.shared = self.out / "shared"
        self._data_arg = Path(data) if data else None
        self._vae_from = Path(vae_from) if vae_from else None
        self._data: Path | None = None
        self._vae: tuple[Path, Path] | None = None
        self._openloop: tuple[Path, Path, Path] | None = None
        if self._data_arg is not None and not self._data_arg.is_dir():
            raise ValueError(f"--data {self._data_arg}: no such directory")
        if self._vae_from is not None and not (self._vae_from / "vae.safetensors").is_file():
            raise ValueError(f"--vae-from {self._vae_from}: expected a directory holding vae.safetensors "
                             "(RUN/world_model/vae of a latent-path run)")

    # ------------------------------------------------------------------------------------------------ configs
    def _check_config(self) -> None:
        path = self.out / "experiment.json"
        mine = self.cfg.to_dict()
        if path.exists():
            prev = json.loads(path.read_text())
            if prev.get("config") != mine:
                diff = sorted(k for k in set(prev.get("config", {})) | set(mine)
                              if prev.get("config", {}).get(k) != mine.get(k))
                raise ValueError(f"{path}: this directory was run with another experiment budget (differs in "
                                 f"{', '.join(diff)}); use another --out or the same settings")
        else:
            _write_json(path, {"format": FORMAT, "version": VERSION, "config": mine})

    def sim(self):
        from ..sim.config import SimConfig

        size = self.wm_config(Row("base"), self.cfg.seeds[0]).image_size
        return SimConfig(image_width=size, image_height=size)

    # ------------------------------------------------------------------------------------------------ shared
    def stage(self, text: str) -> None:
        if self.progress:
            print(f"\n== {text} ==", flush=True)

    def data(self) -> Path:
        if self._data_arg is not None:
            return self._data_arg
        if self._data is not None:
            return self._data
        from ..data.collect import CollectConfig, collect

        d = self.shared / "data"
        with _locked(self.out, "data"):
            self.stage(f"collect {self.cfg.episodes} expert episodes")
            # masks when the world model's training reads them (WorldModelConfig.needs_semantic)
            semantic = self.wm_config(Row("base"), 0).needs_semantic
            collect(d, CollectConfig(episodes=self.cfg.episodes, workers=self.cfg.workers, sim=self.sim(),
                                     max_steps=self.cfg.collect_max_steps, record_semantic=semantic),
                    progress=self.progress)
        self._data = d
        return d

    def vae_and_latents(self) -> tuple[Path, Path]:
        """The experiment's frozen camera VAE (pretrained once, or taken from --vae-from) and its latent cache."""
        if self._vae is not None:
            return self._vae
        data = self.data()
        with _locked(self.out, "vae"):
            self._vae = self._vae_and_latents(data)
        return self._vae

    def _vae_and_latents(self, data: Path) -> tuple[Path, Path]:
        from ..world_model.latent_cache import build_latent_cache, check_cache
        from ..world_model.vae_train import pretrain_vae_for

        base = self.wm_config(Row("base"), 0)
        vae_dir = self.shared / "vae"
        vae_path = vae_dir / "vae.safetensors"
        vae_dir.mkdir(parents=True, exist_ok=True)
        if self._vae_from is not None:
            if not vae_path.exists():
                for f in self._vae_from.iterdir():
                    if f.is_file() and f.name.startswith("vae."):
                        shutil.copy2(f, vae_dir / f.name)
            got = json.loads((vae_dir / "vae.json").read_text())["config"]
            want = {"image_size": base.image_size, "base_ch": base.vae_base_ch, "latent_ch": base.vae_latent_ch,
                    "n_down": base.vae_n_down}
            bad = {k: (got.get(k), v) for k, v in want.items() if got.get(k) != v}
            if bad:
                raise ValueError(f"--vae-from {self._vae_from}: its VAE differs from the {self.cfg.wm_preset} "
                                 f"world model's ({', '.join(f'{k} {a} != {b}' for k, (a, b) in bad.items())})")
        else:  # pretrains, resumes an interrupted pretraining, or finds it finished
            self.stage("camera VAE (shared by every row)")
            from ..world_model.vae_checkpoint import VAECheckpointError

            try:
                pretrain_vae_for(base, data, vae_path, seed=0, device=self.device, progress=self.progress)
            except VAECheckpointError as e:  # e.g. a workspace whose VAE was trained before it got the preset's terms
                raise ValueError(f"the shared VAE of {self.out} was trained with other settings than the "
                                 f"{self.cfg.wm_preset} preset's ({e}); experiment workspaces made before 2026-12-17 "
                                 "trained it without the preset's salient term — run into a new --out, or keep that "
                                 f"VAE with --vae-from {vae_path.parent}") from None
        latents = self.shared / "latents"
        build_latent_cache(data, vae_path, latents, device=self.device, progress=self.progress)
        check_cache(latents, vae_path)
        return vae_dir, latents

    # ------------------------------------------------------------------------------------------------ stages
    def world_model(self, row: Row, seed: int) -> Path:
        from ..world_model.train import train_dynamics

        cfg = self.wm_config(row, seed)
        if cfg.recon_target != "latent":
            raise ValueError("crispdrive experiment trains latent-path world models (recon_target=latent): the "
                             "rows share one frozen VAE and its latent cache")
        wm_dir = self.wm_dir(row, seed)
        key = wm_dir.parent.name
        if (wm_dir / "metrics.json").exists():
            return wm_dir
        vae_dir, latents = self.vae_and_latents()
        with _locked(self.out, key):
            if not (wm_dir / "metrics.json").exists():
                _link(vae_dir, wm_dir / "vae")
                _link(latents, wm_dir / "latents")
                self.stage(f"world model {key} ({_describe(row.wm) or 'full'}, seed {seed})")
                metrics = train_dynamics(latents, wm_dir, cfg, self.device, progress=self.progress)
                _write_json(wm_dir / "metrics.json", metrics)
        return wm_dir

    def ppo(self, row: Row, seed: int) -> Path:
        from ..policy.ppo import train_policy

        wm_dir = self.world_model(row, seed)
        cfg = self.policy_config(row, seed)
        run = self.ppo_dir(row, seed)
        key = run.name
        with _locked(self.out, key):
            _link(wm_dir, run / "world_model")
            if not (run / "policy" / "metrics.json").exists() or _updates(run / "policy") < cfg.ppo_updates:
                self.stage(f"PPO {key} ({_describe(row.policy) or 'default'}, seed {seed})")
                train_policy(run, cfg, self.device, progress=self.progress)
        return run

    def grpo(self, row: Row, seed: int) -> Path:
        from ..policy.grpo import finetune

        ppo_run = self.ppo(self.ppo_row(row), seed)
        cfg = self.policy_config(row, seed)
        run = self.grpo_dir(row, seed)
        key = run.name
        with _locked(self.out, key):
            _link(ppo_run / "world_model", run / "world_model")
            _link(ppo_run / "policy", run / "policy")
            if not (run / "grpo" / "metrics.json").exists() or _updates(run / "grpo") < cfg.grpo_updates:
                self.stage(f"GRPO {key} ({_describe(row.policy) or 'default'}, seed {seed})")
                finetune(run, cfg, progress=self.progress, sim=self.sim())
        return run

    def policy_run(self, row: Row, seed: int) -> tuple[Path, str]:
        return (self.grpo(row, seed), "grpo") if row.grpo else (self.ppo(row, seed), "ppo")

    def _unit(self, key: str, fn):
        path = self.out / "units" / f"{key}.json"
        if not path.exists():
            with _locked(self.out, f"unit-{key}"):
                if not path.exists():
                    _write_json(path, fn())
        return json.loads(path.read_text())

    def closed_loop(self, row: Row, seed: int) -> dict:
        from ..eval.bench import Bench, get_bench
        from ..eval.diversity import per_style_table, style_diversity
        from ..eval.runner import evaluate

        run, stage = self.policy_run(row, seed)
        key = f"{run.name}-{stage}"

        def measure() -> dict:
            bench = get_bench("crisp-bench").with_seeds(list(self.cfg.eval_seeds))
            if self.cfg.eval_scenarios:
                bench = Bench(bench.name, bench.version,
                              tuple(r for r in bench.routes if r.scenario in self.cfg.eval_scenarios))
            self.stage(f"evaluate {key} ({len(bench.routes)} routes x {len(self.cfg.styles)} styles)")
            out = self.out / "eval" / key
            summ = evaluate(f"{run}#{stage}", bench, out, styles=list(self.cfg.styles), workers=self.cfg.workers,
                            sim=self.sim(), progress=self.progress, max_steps=self.cfg.eval_max_steps)
            records = json.loads((out / "results.json").read_text())["_checkpoint"]["records"]
            per = summ["styles_results"]
            return {"eval_dir": str(out), "routes": len(bench.routes),
                    "styles": {s: {"DS": b["driving_score"], "SR": b["success_rate"], "DE": b["efficiency"],
                                   "Comf": 100.0 * b["comfort"], **{a: b["abilities"].get(a) for a in ABILITY_COLUMNS},
                                   "style_quantities": b["style_quantities"]} for s, b in per.items()},
                    "diversity": style_diversity(records), "per_style": per_style_table(records)}

        return self._unit(f"closed-{key}", measure)

    def openloop_sets(self) -> tuple[Path, Path, Path]:
        """Held-out expert episodes with semantic masks, and the segmenter trained on another such set."""
        if self._openloop is not None:
            return self._openloop
        train_dir, eval_dir = self.shared / "openloop_train", self.shared / "openloop_eval"
        with _locked(self.out, "openloop"):
            self._openloop = self._openloop_sets(train_dir, eval_dir)
        return self._openloop

    def _openloop_sets(self, train_dir: Path, eval_dir: Path) -> tuple[Path, Path, Path]:
        from ..data.collect import CollectConfig, collect
        from ..eval.segmentation import train_segmenter

        c = self.cfg
        self.stage("open-loop sets (expert episodes with semantic masks)")
        collect(train_dir, CollectConfig(episodes=c.openloop_train_episodes, workers=c.workers, sim=self.sim(),
                                         record_semantic=True, seed_start=c.openloop_seed_start,
                                         max_steps=c.collect_max_steps), progress=self.progress)
        collect(eval_dir, CollectConfig(episodes=c.openloop_episodes, workers=c.workers, sim=self.sim(),
                                        record_semantic=True, seed_start=c.openloop_seed_start + 50_000,
                                        max_steps=c.collect_max_steps), progress=self.progress)
        seg = self.shared / "segmenter.safetensors"
        if not seg.exists():
            self.stage("segmenter / frame feature extractor")
            train_segmenter(train_dir, seg, steps=c.segmenter_steps, seed=0, device=self.device,
                            progress=self.progress)
        return train_dir, eval_dir, seg

    def openloop(self, row: Row, seed: int) -> dict:
        from ..eval.openloop import openloop_metrics
        from ..eval.segmentation import load_segmenter

        wm_dir = self.world_model(row, seed)

        def measure() -> dict:
            _, eval_dir, seg = self.openloop_sets()
            self.stage(f"open-loop metrics {wm_dir.parent.name}")
            return openloop_metrics(wm_dir, eval_dir, load_segmenter(seg, device=self.device),
                                    horizons_s=self.cfg.horizons_s, episodes=self.cfg.openloop_episodes, seed=0,
                                    device=self.device, progress=self.progress)

        return self._unit(f"openloop-{wm_dir.parent.name}", measure)

    def latency_step(self, row: Row, seed: int) -> dict:
        run, stage = self.policy_run(row, seed)
        return self._unit(f"latency-step-{run.name}-{stage}",
                          lambda: agent_step_latency(run, stage, self.sim(), self.cfg.latency_repeats))

    def latency_imagined_step(self, row: Row, seed: int) -> dict:
        run = self.ppo(self.ppo_row(row), seed)
        cfg = self.policy_config(row, seed)
        return self._unit(f"latency-imag-step-{run.name}",
                          lambda: imagined_step_latency(run, cfg, self.cfg.latency_repeats))

    def latency_imagination(self, row: Row, seed: int) -> dict:
        run = self.ppo(self.ppo_row(row), seed)
        cfg = self.policy_config(row, seed)
        return self._unit(f"latency-imag-{run.name}",
                          lambda: imagination_latency(run, cfg, self.cfg.latency_repeats))


# Fields that change the PPO stage; a GRPO row shares the PPO run of every row that agrees on these.
PPO_FIELDS = {"policy_input", "obs_measurements", "start_states", "hidden", "layers", "d_style", "horizon", "context",
              "batch", "gamma", "lam", "clip_eps", "epochs", "minibatches", "lr", "entropy_coef", "value_coef",
              "grad_clip", "updates", "adv_norm", "bc_coef", "bc_final", "bc_turn_weight", "bc_keyframe_weight", "bc_dims",
              "bc_keep_starts", "bc_min_speed", "bc_label_clip", "bc_style", "variant", "longer_factor", "checkpoint_every"}


# Config fields added after experiment directories existed, with the value they behave as when absent: left out of
# run keys at that value, so adding a switch does not orphan (and retrain) every run made before it.
ADDED_FIELDS = {"start_states": "samples", "bc_turn_weight": 0.0, "obs_measurements": False, "bc_dims": "both",
                "bc_keep_starts": False, "bc_label_clip": 1.0, "bc_style": "auto", "lead_penalty": 0.0,
                "lead_margin": 10.0, "lead_gap": "readout", "bc_keyframe_weight": 0.0}


def _wm_key_dict(cfg) -> dict:
    """A world model's run key: its config and, unless they are the first anchors (runs made before the record),
    the style space its reward head learns — new anchors train new world models instead of reusing refused ones."""
    from ..core.style import StyleSpace

    space = StyleSpace()  # the flat record (cfg.flat()): the keys of runs made before the configs had sections
    return cfg.flat() if space == StyleSpace.legacy() else {**cfg.flat(), "style_space": space.record()}


def _key_dict(cfg) -> dict:
    d = cfg.flat()  # as _wm_key_dict
    return {k: v for k, v in d.items() if not (k in ADDED_FIELDS and v == ADDED_FIELDS[k])}


def _describe(overrides: dict) -> str:
    return ", ".join(f"{k}={v}" for k, v in overrides.items())


def _updates(stage_dir: Path) -> int:
    try:
        return int(json.loads((stage_dir / "metrics.json").read_text()).get("updates") or 0)
    except (OSError, ValueError):
        return 0


# ---------------------------------------------------------------------------------------------------- latencies
def _median_ms(fn, repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(1e3 * (time.perf_counter() - t0))
    return float(np.median(times))


class _OneThread:
    def __enter__(self):
        import torch

        self.n = torch.get_num_threads()
        torch.set_num_threads(1)

    def __exit__(self, *exc):
        import torch

        torch.set_num_threads(self.n)


def agent_step_latency(run: Path, stage: str, sim, repeats: int) -> dict:
    """Median ms of one control step of the camera-only agent (images -> action) at batch 1 on one CPU thread."""
    from ..core.agent import CameraObservation
    from ..policy.agent import PolicyAgent
    from ..sim import make_env

    env = make_env("HighwayMerge", config=sim)
    try:
        obs, _ = env.reset(seed=0)
        rig = env.unwrapped.rig
        cam = CameraObservation(obs["images"], rig.extrinsics(), rig.intrinsics(), float(obs["speed"][0]),
                                int(obs["command"]), obs["target_point"], 0.0)
    finally:
        env.close()
    agent = PolicyAgent(run, stage)
    agent.setup(0.5)
    agent.reset("latency", 0)
    with _OneThread():
        ms = _median_ms(lambda: agent.act(cam), repeats)
    agent.close()
    return {"ms": ms, "repeats": repeats, "threads": 1, "what": "camera-only agent control step, batch 1"}


def _imagination_parts(run: Path):
    """What timing imagination needs: the run's world model, its PPO policy and config, and its start states."""
    from ..policy.imagination import StartStates
    from ..policy.ppo import load_policy
    from ..world_model.checkpoint import load_world_model

    model = load_world_model(run / "world_model").eval()
    ac, pcfg, _ = load_policy(run, "ppo")
    starts = StartStates.build(model, run / "world_model" / "latents", pcfg.context, progress=False)
    return model, ac, pcfg, starts


def imagination_latency(run: Path, cfg, repeats: int) -> dict:
    """Median ms of imagining one PPO batch of tau-step rollouts (the policy samples every step)."""
    import torch

    from ..core.style import StyleSpace
    from ..policy.imagination import imagine_batch

    model, ac, pcfg, starts = _imagination_parts(run)
    gen, space = torch.Generator().manual_seed(0), StyleSpace()
    with torch.no_grad():
        ms = _median_ms(lambda: imagine_batch(model, ac, starts, space, pcfg.batch, pcfg.horizon, pcfg.policy_input,
                                              gen, pcfg.obs_measurements), max(3, repeats // 5), warmup=1)
    return {"ms": ms, "batch": pcfg.batch, "horizon": pcfg.horizon, "threads": torch.get_num_threads(),
            "what": "imagine one PPO batch of tau-step rollouts"}


def imagined_step_latency(run: Path, cfg, repeats: int) -> dict:
    """Median ms of one imagined step at batch 1 on one CPU thread — prior, temporal refinement (where the temporal
    module runs: the driving agent's posterior update never runs it), relevance, e~, the policy's sample, reward,
    continuation and critic: the tau-step rollout of one start state, divided by tau."""
    import torch

    from ..core.style import StyleSpace
    from ..policy.imagination import imagine_batch

    model, ac, pcfg, starts = _imagination_parts(run)
    gen, space = torch.Generator().manual_seed(0), StyleSpace()
    with torch.no_grad(), _OneThread():
        ms = _median_ms(lambda: imagine_batch(model, ac, starts, space, 1, pcfg.horizon, pcfg.policy_input, gen,
                                              pcfg.obs_measurements), repeats)
    return {"ms": ms / pcfg.horizon, "batch": 1, "horizon": pcfg.horizon, "threads": 1, "repeats": repeats,
            "what": "one imagined step (prior, temporal refinement, policy, heads), batch 1"}


# ---------------------------------------------------------------------------------------------------- a plan
def plan(out: str | Path, cfg: ExperimentConfig, tables: list[Table], rows: list[str] | None = None) -> dict:
    """What running `tables` (or the named rows of one) into `out` under budget `cfg` would train and measure, without
    doing any of it or writing anything: the distinct world models, PPO and GRPO runs, closed-loop evaluations (with
    the routes x styles each drives) and open-loop measurements — a unit shared by rows, seeds or tables counted
    once, and one already in `out` marked done. Times are not estimated here: multiply by the per-unit times of
    BENCHMARKS.md on the machine at hand."""
    from ..eval.bench import get_bench

    keys = RunKeys(out, cfg)
    bench = get_bench("crisp-bench").with_seeds(list(cfg.eval_seeds))
    n_routes = sum(1 for r in bench.routes if not cfg.eval_scenarios or r.scenario in cfg.eval_scenarios)
    units: dict[str, dict[str, dict]] = {k: {} for k in ("world_models", "ppo", "grpo", "evaluations", "openloop")}

    def note(kind: str, path: Path, done: bool, what: str, **extra) -> None:
        u = units[kind].setdefault(path.name if kind != "world_models" else path.parent.name,
                                   {"done": done, "for": [], **extra})
        if what not in u["for"]:
            u["for"].append(what)

    def world_model(row: Row, seed: int, what: str) -> None:
        d = keys.wm_dir(row, seed)
        note("world_models", d, (d / "metrics.json").exists(), what)

    def ppo(row: Row, seed: int, what: str) -> Path:
        world_model(row, seed, what)
        d = keys.ppo_dir(row, seed)
        note("ppo", d, (d / "policy" / "metrics.json").exists(), what)
        return d

    def policy(row: Row, seed: int, what: str) -> tuple[Path, str]:
        if not row.grpo:
            return ppo(row, seed, what), "ppo"
        ppo(keys.ppo_row(row), seed, what)
        d = keys.grpo_dir(row, seed)
        note("grpo", d, (d / "grpo" / "metrics.json").exists(), what)
        return d, "grpo"

    for table in tables:
        cols = set(table.columns)
        closed = cols & CLOSED_LOOP_COLUMNS
        for row in [table.row(r) for r in rows] if rows else table.rows:
            for seed in cfg.seeds:
                what = f"{table.key}: {row.name} (seed {seed})"
                if (cols & set(SAFETY_COLUMNS)) or (closed and row.closed_loop) or \
                        ("Lat_step_ms" in cols and row.closed_loop):
                    run, stage = policy(row, seed, what)
                    unit = Path(f"closed-{run.name}-{stage}")
                    note("evaluations", unit, (keys.out / "units" / f"{unit}.json").exists(), what,
                         routes=n_routes, styles=len(cfg.styles))
                if cols & OPENLOOP_COLUMNS:
                    world_model(row, seed, what)
                    unit = Path(f"openloop-{keys.wm_dir(row, seed).parent.name}")
                    note("openloop", unit, (keys.out / "units" / f"{unit}.json").exists(), what)
                if cols & {"Lat_imag_step_ms", "Lat_imag_ms"}:
                    ppo(keys.ppo_row(row), seed, what)
    todo = {k: sum(not u["done"] for u in v.values()) for k, v in units.items()}
    return {"out": str(out), "config": cfg.to_dict(), "tables": [t.key for t in tables], "units": units,
            "to_do": todo, "done": {k: len(v) - todo[k] for k, v in units.items()},
            "routes_to_drive": sum(u["routes"] * u["styles"] for u in units["evaluations"].values()
                                   if not u["done"]),
            "shared": "the camera VAE and the data once per directory (shared/), done: "
                      f"{(Path(out) / 'shared' / 'vae').is_dir()}"}


def plan_markdown(p: dict) -> str:
    names = {"world_models": "world models (dynamics training)", "ppo": "PPO runs", "grpo": "GRPO runs",
             "evaluations": "closed-loop evaluations", "openloop": "open-loop measurements"}
    lines = [f"Plan for {', '.join(p['tables'])} into {p['out']} (nothing has been run):", "",
             "| unit | to do | already done |", "|---|---|---|"]
    lines += [f"| {names[k]} | {p['to_do'][k]} | {p['done'][k]} |" for k in names]
    lines += ["", f"Routes to drive: {p['routes_to_drive']:,} (each evaluation: routes x styles). {p['shared']}."]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------- a table
def measure_row(ws: Workspace, table: Table, row: Row, seed: int) -> dict[str, float | None]:
    """The row's value in every column of `table`, for one training seed."""
    values: dict[str, float | None] = {}
    cols = set(table.columns)
    closed = cols & CLOSED_LOOP_COLUMNS
    if cols & set(SAFETY_COLUMNS):
        st = ws.closed_loop(row, seed)["per_style"][row.style]
        values.update({"Success": st["success_rate"], "Coll": st["collision_rate"], "Dist": st["min_clearance_m"],
                       "Jerk": st["mean_abs_jerk"]})
    if closed and row.closed_loop:
        cl = ws.closed_loop(row, seed)
        styles = [row.style] if row.style else list(cl["styles"])
        for c in closed - {"Diversity"}:
            vals = [cl["styles"][s].get(c) for s in styles]
            vals = [v for v in vals if v is not None]
            values[c] = float(np.mean(vals)) if vals else None
        if "Diversity" in cols:
            values["Diversity"] = cl["diversity"]["diversity"]
    if cols & OPENLOOP_COLUMNS:
        ol = ws.openloop(row, seed)
        for c in cols & OPENLOOP_COLUMNS:
            values[c] = _openloop_value(ol, c)
    if "Lat_step_ms" in cols and row.closed_loop:
        values["Lat_step_ms"] = ws.latency_step(row, seed)["ms"]
    if "Lat_imag_step_ms" in cols:
        values["Lat_imag_step_ms"] = ws.latency_imagined_step(row, seed)["ms"]
    if "Lat_imag_ms" in cols:
        values["Lat_imag_ms"] = ws.latency_imagination(row, seed)["ms"]
    return values


def _openloop_value(ol: dict, col: str) -> float | None:
    """FID_10s -> ol['horizons']['10s']['fid']['value'] (crispdrive/eval/openloop.py); NTA/NTL at 10 s (the paper's
    horizon for them), else at the longest horizon measured."""
    hz = ol.get("horizons", {})
    if col.startswith(("FID", "FVD")):
        name, h = col.split("_")
        entry = _horizon(hz, float(h.rstrip("s")))
        v = None if entry is None else entry.get(name.lower())
        return v.get("value") if isinstance(v, dict) else v
    entry = _horizon(hz, 10.0) or _horizon(hz, max((_seconds(k) for k in hz), default=0.0))
    return None if entry is None else entry.get({"NTA_IoU": "nta_iou", "NTL_IoU": "ntl_iou"}[col])


def _seconds(key: str) -> float:
    return float(str(key).rstrip("s"))


def _horizon(hz: dict, h: float) -> dict | None:
    for k, v in hz.items():
        if abs(_seconds(k) - h) < 1e-6:
            return v
    return None


def _mean_std(vals: list[float | None]) -> dict:
    xs = [float(v) for v in vals if v is not None and np.isfinite(v)]
    return {"mean": float(np.mean(xs)) if xs else None,
            "std": float(statistics.stdev(xs)) if len(xs) > 1 else None, "n": len(xs)}


def run_table(ws: Workspace, table: Table, rows: list[str] | None = None, command: str = "",
              scale: str = "") -> dict:
    """Every (row, seed) of `table` (or the named rows), then the table's JSON and Markdown in ws.out."""
    selected = [table.row(r) for r in rows] if rows else list(table.rows)
    path = ws.out / f"{table.key}.json"
    previous = json.loads(path.read_text()) if path.exists() else {}
    done_rows = {r["name"]: r for r in previous.get("rows", [])}
    result_rows = []
    for row in table.rows:
        if row not in selected:
            if row.name in done_rows:
                result_rows.append(done_rows[row.name])
            continue
        per_seed, route_ds = {}, {}
        for seed in ws.cfg.seeds:
            per_seed[seed] = measure_row(ws, table, row, seed)
            if _pairable(table, row):
                route_ds[str(seed)] = route_scores(ws.closed_loop(row, seed)["eval_dir"])
        values = {c: _mean_std([per_seed[s].get(c) for s in per_seed]) for c in table.columns}
        entry = {"name": row.name, "switches": {"world_model": row.wm, "policy": row.policy,
                                                "grpo": row.grpo, "style": row.style},
                 "values": values, "per_seed": {str(k): v for k, v in per_seed.items()},
                 "paper": {c: row.paper.get(c) for c in table.columns}}
        if route_ds:
            entry["route_ds"] = route_ds
        result_rows.append(entry)
        _write_table(ws, table, result_rows, command, scale)
    return _write_table(ws, table, result_rows, command, scale)


def _pairable(table: Table, row: Row) -> bool:
    """A row whose driving score is compared route by route with the table's reference row."""
    return table.reference is not None and "DS" in table.columns and row.closed_loop and row.style is None


def route_scores(eval_dir: str | Path) -> dict[str, float]:
    """Each route's driving score in one `crispdrive evaluate` directory, averaged over the styles it was driven in
    (the table's DS column is that mean over the routes)."""
    from ..eval.seeds import load_records

    by: dict[str, list[float]] = {}
    for r in load_records(eval_dir):
        by.setdefault(r["route_id"], []).append(float(r["scores"]["score_composed"]))
    return {k: float(np.mean(v)) for k, v in sorted(by.items())}


def row_verdicts(table: Table, rows: list[dict]) -> dict[str, dict]:
    """For every row with per-route scores other than the reference: the reference's driving score minus the row's,
    paired by training seed and route, and its verdict (eval.seeds.claim_verdict: "better" = the reference, the
    paper's "ours", drives better). Seeds and routes are those both rows hold; a row without a common seed is left
    out."""
    from ..eval.seeds import claim_verdict

    ref = next((r for r in rows if r["name"] == table.reference and r.get("route_ds")), None)
    if ref is None:
        return {}
    out = {}
    for r in rows:
        if r is ref or not r.get("route_ds"):
            continue
        seeds = sorted(set(ref["route_ds"]) & set(r["route_ds"]), key=int)
        if not seeds:
            continue
        routes = sorted(set.intersection(*(set(x["route_ds"][s]) for x in (ref, r) for s in seeds)))
        if not routes:
            continue
        d = [[ref["route_ds"][s][k] - r["route_ds"][s][k] for k in routes] for s in seeds]
        out[r["name"]] = {"against": table.reference, "metric": "DS", "difference": "reference - row",
                          "seeds_used": [int(s) for s in seeds], **claim_verdict(d)}
    return out


def _extractor_note(ws: Workspace) -> list[str]:
    notes = []
    for p in sorted((ws.out / "units").glob("openloop-*.json")):
        ex = json.loads(p.read_text()).get("extractor")
        if ex and ex not in notes:
            notes.append(ex)
    return [f"FID/FVD features: {e}" for e in notes]


def _write_table(ws: Workspace, table: Table, rows: list[dict], command: str, scale: str) -> dict:
    from .markdown import table_markdown

    c = ws.cfg
    notes = list(table.notes) + [
        f"Scale: {scale or 'custom'} — world model {c.wm_preset} {_describe(c.wm)}, policy {c.policy_preset} "
        f"{_describe(c.policy)}; training seeds {list(c.seeds)}; evaluation seeds {list(c.eval_seeds)} "
        f"({'all scenario types' if not c.eval_scenarios else ', '.join(c.eval_scenarios)}), styles "
        f"{', '.join(c.styles)} (closed-loop columns are means over the styles).",
        "mean ± std over training seeds (n = seeds measured); the paper's numbers are on CARLA / Bench2Drive with "
        "its own models and budget, ours on crisp-bench — compare directions, not magnitudes."]
    if set(table.columns) & OPENLOOP_COLUMNS:
        notes += _extractor_note(ws)
    doc = {"format": FORMAT, "version": VERSION, "table": table.key, "title": table.title,
           "paper_label": table.paper_label, "columns": list(table.columns),
           "column_headers": {k: COLUMNS[k][0] for k in table.columns},
           "higher_is_better": {k: COLUMNS[k][1] for k in table.columns},
           "rows": rows, "verdicts": row_verdicts(table, rows), "notes": notes, "command": command, "scale": scale,
           "config": c.to_dict(),
           "complete": len(rows) == len(table.rows), "written": time.strftime("%Y-%m-%d %H:%M:%S")}
    _write_json(ws.out / f"{table.key}.json", doc)
    from ..utils.atomic import atomic_write_text

    atomic_write_text(ws.out / f"{table.key}.md", table_markdown(doc))
    return doc
