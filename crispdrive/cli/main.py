"""`crispdrive` command-line tool: one subcommand per stage (more arrive with each stage)."""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

# KEY=VALUE pairs -> a config's override keywords, typed by its fields; an unknown key or a value that does not fit
# its field's type is refused, naming it (the one --set parser)
from ..utils.overrides import parse_overrides
from .boundary import describe_error, one_line_warnings, set_threads

# torchrun's own parser reads a `--run` after the script as an abbreviation of its --run-path (an error)
TORCHRUN_RUN = "whose parser takes --run for its own --run-path"


def _check_out_dir(out, flag: str = "--out") -> None:
    """An output directory argument that names an existing file (or lies under one) is refused by name."""
    p = Path(out)
    for q in (p, *p.parents):
        if q.exists():
            if not q.is_dir():
                raise ValueError(f"{flag} {out}: {q} is a file, not a directory; give a directory for the results")
            return


def _sim_config(args):
    from ..sim.config import SimConfig

    rig = None
    if getattr(args, "rig", None):
        path = Path(args.rig)
        if not path.is_file():
            raise FileNotFoundError(f"--rig {path}: no such file (expected a JSON camera rig, CameraRig.to_dict())")
        try:
            rig = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"--rig {path}: not valid JSON ({e})") from None
        from ..sim.cameras import CameraRig

        try:  # checked here, before a command creates its output directory
            CameraRig.from_dict(rig)
        except ValueError as e:
            raise ValueError(f"--rig {path}: {e}") from None
    size = args.image_size
    if size is None:  # evaluate / collect --agent: a trained run's agent sees the cameras its world model reads
        from ..sim.config import DEFAULT_IMAGE_SIZE
        from ..world_model.checkpoint import run_image_size, run_rig

        agent = getattr(args, "agent", None)
        if rig is None and agent:
            rig = run_rig(agent.split("#")[0])  # the rig of its training episodes (recorded by train-world-model)
        size = (run_image_size(agent.split("#")[0]) if agent else None) or DEFAULT_IMAGE_SIZE
    return SimConfig(num_cameras=args.cameras, image_width=size, image_height=size, rig=rig)


def _check_counts(args, *flags: str, low: int = 1) -> None:
    """Refuse a count below `low` given on the command line: ValueError naming the flag (main prints it, exit 2)."""
    for flag in flags:
        value = getattr(args, flag.lstrip("-").replace("-", "_"))
        if value is not None and value < low:
            raise ValueError(f"{flag} {value}: must be at least {low}")


def _add_sim_args(p: argparse.ArgumentParser, size_of_run: bool = False) -> None:
    """The simulator's camera options. `size_of_run`: --image-size defaults to the resolution the agent run's world
    model reads (evaluate), else to DEFAULT_IMAGE_SIZE."""
    from ..sim.config import DEFAULT_IMAGE_SIZE

    p.add_argument("--cameras", type=int, default=6, help="number of cameras (6 = Bench2Drive rig; 1..8)")
    default = (f"the resolution a RUN agent's world model reads, else {DEFAULT_IMAGE_SIZE}" if size_of_run
               else str(DEFAULT_IMAGE_SIZE))
    p.add_argument("--image-size", type=int, default=None if size_of_run else DEFAULT_IMAGE_SIZE,
                   help=f"square camera resolution in pixels (even; default {default})")
    p.add_argument("--rig", default=None, help="JSON file of a custom camera rig (overrides --cameras/--image-size)"
                   + ("; default for a RUN agent: the rig its world model was trained on" if size_of_run else ""))


def _add_backend_args(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help=f"where the {what} run: local worker processes (default) or Ray actors (pip install "
                        "'crispdrive[ray]'; docs/scaling.md, Ray)")
    p.add_argument("--ray-address", default=None,
                   help="with --backend ray: the Ray cluster to join (HOST:PORT or auto; default: RAY_ADDRESS if set, "
                        "else a local Ray on this machine)")


def _backend(args):
    from ..utils.backends import BackendSpec

    return BackendSpec(args.backend, address=args.ray_address)


def cmd_scenarios(args) -> int:
    from ..sim.scenarios import SCENARIO_TYPES

    for name, st in SCENARIO_TYPES.items():
        print(f"{name:26s} {','.join(st.abilities):28s} {st.description}")
    return 0


def cmd_collect(args) -> int:
    from ..data.collect import CollectConfig, collect
    from ..sim.expert import ExpertConfig
    from ..sim.scenarios import parse_scenarios

    _check_counts(args, "--episodes", "--workers", "--max-steps")
    _check_out_dir(args.out)
    for flag, v in (("--perturb", args.perturb), ("--brake-perturb", args.brake_perturb),
                    ("--inattention", args.inattention), ("--surge", args.surge)):
        if not 0.0 <= v <= 1.0:  # also NaN
            raise ValueError(f"{flag} {v!r}: a chance per step, in [0, 1]")
    cfg = CollectConfig(episodes=args.episodes, scenarios=tuple(parse_scenarios(args.scenarios)),
                        seed_start=args.seed_start, workers=args.workers, record_semantic=args.semantic,
                        max_steps=args.max_steps, sim=_sim_config(args),
                        expert=ExpertConfig(noise_std=args.noise, perturb_prob=args.perturb,
                                            brake_prob=args.brake_perturb, inattentive_prob=args.inattention,
                                            surge_prob=args.surge),
                        expert_styles=args.expert_styles, driver=args.agent or "expert")
    make_driver = None
    if cfg.driver != "expert":
        import functools

        from ..agents import make_agent

        probe = make_agent(cfg.driver)  # a bad spec is refused here, naming the forms, before any worker starts
        if probe.privileged:
            raise ValueError(f"--agent {cfg.driver}: a privileged agent; the expert drives by default (leave --agent "
                             "out), other drivers must be camera-only agents")
        probe.close()
        make_driver = functools.partial(make_agent, cfg.driver)
    t0 = time.time()
    results = collect(args.out, cfg, progress=not args.quiet, backend=_backend(args), make_driver=make_driver)
    steps = sum(r["steps"] for r in results)
    print(f"collected {len(results)} new episodes ({steps} steps) into {args.out} in {time.time() - t0:.1f} s")
    for r in results:
        if r["end_reason"] != "route_completed":
            print(f"  note: {r['scenario']} seed={r['seed']} ended by {r['end_reason']} "
                  f"(route completion {r['completion']:.0f} %)")
    return 0


def cmd_snapshot(args) -> int:
    from ..sim.scenarios import get_scenario
    from .snapshot import write_snapshot

    get_scenario(args.scenario)
    _check_counts(args, "--step", low=0)
    if Path(args.out).is_dir() or Path(args.out).suffix.lower() != ".png":
        raise ValueError(f"--out {args.out}: the picture's file name, ending in .png")
    path = write_snapshot(args.scenario, args.seed, args.step, Path(args.out), args.image_size, args.cameras)
    print(f"wrote {path}")
    return 0


def cmd_demo(args) -> int:
    """The whole pipeline at demo scale (crispdrive.cli.demo)."""
    from ..eval.bench import parse_seeds
    from ..policy.config import PolicyConfig
    from ..sim.scenarios import SCENARIO_NAMES
    from ..world_model.config import WorldModelConfig
    from .demo import run_demo

    _check_counts(args, "--episodes", "--workers", "--max-steps")
    unknown = [s for s in (args.eval_scenarios or "").split(",") if s and s not in SCENARIO_NAMES]
    if unknown:
        raise ValueError(f"--eval-scenarios: unknown scenario type(s) {', '.join(unknown)}; known: "
                         f"{', '.join(SCENARIO_NAMES)}")
    out = Path(args.out)
    episodes = 4 * len(SCENARIO_NAMES) if args.episodes is None else args.episodes
    eval_seeds = parse_seeds(args.eval_seeds, "--eval-seeds", override_flag=None) or [1_000_000]
    summary = run_demo(out, episodes, args.workers, eval_seeds, wm_preset=args.preset, policy_preset=args.preset,
                       wm_overrides=parse_overrides(args.set_wm, WorldModelConfig, flag="--set-wm"),
                       policy_overrides=parse_overrides(args.set_policy, PolicyConfig, flag="--set-policy"),
                       progress=not args.quiet, max_steps=args.max_steps, expert_styles=args.expert_styles,
                       eval_scenarios=args.eval_scenarios.split(",") if args.eval_scenarios else None)
    print("\n" + (out / "summary.md").read_text())
    print(f"demo done in {summary['total_seconds'] / 60:.1f} min")
    print(f"  dataset:   {out / 'data'}")
    print(f"  run:       {out / 'run'}  (world_model/, policy/, grpo/ — checkpoints, tb/, metrics.json)")
    print(f"  pictures:  {out / 'images'}, {out / 'run' / 'world_model' / 'images'}")
    print(f"  eval:      {out / 'eval'}")
    print(f"  summary:   {out / 'summary.md'}, {out / 'summary.json'}")
    return 0


def cmd_evaluate(args) -> int:
    from ..eval.bench import get_bench, parse_seeds
    from ..eval.runner import evaluate

    _check_counts(args, "--workers", "--max-steps")
    _check_out_dir(args.out)
    bench = get_bench(args.bench)
    seeds = parse_seeds(args.seeds, allow_training=args.training_seeds)
    if seeds is not None:
        bench = bench.with_seeds(seeds)
    if args.scenarios:
        try:
            bench = bench.with_scenarios([s for s in args.scenarios.split(",") if s])
        except ValueError as e:
            raise ValueError(f"--scenarios {args.scenarios!r}: {e}") from None
    styles = [s for s in args.style.split(",")] if args.style else None
    summary = evaluate(args.agent, bench, args.out, styles=styles, workers=args.workers, sim=_sim_config(args),
                       mode=args.mode, video=args.video, max_steps=args.max_steps, progress=not args.quiet,
                       backend=_backend(args))
    ab = summary["abilities"]
    print(f"{args.agent} on {bench.name} ({summary['num_routes']} routes, {summary['mode']} mode): "
          f"DS {summary['driving_score']:.1f}  SR {summary['success_rate']:.1f} %  "
          f"efficiency {summary['efficiency']:.1f}  comfort {summary['comfort']:.3f}")
    print("  abilities: " + "  ".join(f"{k} {v:.1f}" if v is not None else f"{k} -" for k, v in ab.items()))
    print(f"  results: {Path(args.out) / 'results.json'}  summary: {Path(args.out) / 'summary.json'}  "
          f"routes: {Path(args.out) / 'routes.csv'}")
    return 0


def _torchrun(device_spec: str):
    """This process's (Dist, device): the torchrun process group joined when RANK / WORLD_SIZE are set
    (crispdrive.utils.distributed; one process otherwise)."""
    from ..utils.distributed import setup

    return setup(device_spec)


def cmd_train_world_model(args) -> int:
    from ..utils.distributed import env_dist, shutdown
    from ..world_model.config import get_preset
    from ..world_model.train import train_world_model

    data = Path(args.data)
    if not data.is_dir():
        raise FileNotFoundError(f"--data {data}: no such dataset directory (make one with crispdrive collect)")
    cfg = get_preset(args.preset)
    cfg = cfg.override(**parse_overrides(args.set, cfg))
    env_dist().shard(cfg.batch_size, "batch_size")  # the global batch splits evenly (checked before joining)
    dist, device = _torchrun(args.device)
    try:
        m = train_world_model(data, args.run, cfg, device, resume=args.resume,
                              progress=not args.quiet and dist.is_main)
    finally:
        shutdown()
    if not dist.is_main:
        return 0
    last = m.get("last") or {}
    # the posterior path's reconstruction; the paper preset trains the heads on the priors only (no posterior term)
    recon = "post/recon" if "post/recon" in last else "prior/recon"
    ranks = f" x {dist.world_size} ranks" if dist.enabled else ""
    print(f"world model ({args.preset}) trained to step {m['steps']} on {device}{ranks}: total "
          f"{last.get('total', float('nan')):.3f}  {recon} {last.get(recon, float('nan')):.4f}  "
          f"({m['skipped_steps']} skipped steps)")
    print(f"  run: {Path(args.run) / 'world_model'}  (checkpoints, tb/, metrics.json, vae/vae.recon.png)")
    return 0


def cmd_train_policy(args) -> int:
    from ..policy.config import get_preset
    from ..policy.ppo import train_policy
    from ..utils.distributed import env_dist, shutdown

    cfg = get_preset(args.preset)
    cfg = cfg.override(**parse_overrides(args.set, cfg))
    env_dist().shard(cfg.batch, "batch")  # the imagined batch splits evenly (checked before joining)
    _check_run(args.run)
    dist, device = _torchrun(args.device)
    try:
        m = train_policy(args.run, cfg, device, resume=args.resume, progress=not args.quiet and dist.is_main)
    finally:
        shutdown()
    if not dist.is_main:
        return 0
    last = m.get("last") or {}
    ranks = f" x {dist.world_size} ranks" if dist.enabled else ""
    print(f"policy ({args.preset}, {cfg.variant}) trained by PPO in imagination to update {m['updates']} on "
          f"{device}{ranks}: imagined reward {last.get('imagined_reward', float('nan')):.3f}, entropy "
          f"{last.get('entropy', float('nan')):.2f}")
    print(f"  run: {Path(args.run) / 'policy'}  (checkpoints, tb/, metrics.json)")
    return 0


def cmd_finetune(args) -> int:
    from ..policy.config import get_preset
    from ..policy.grpo import finetune

    _check_counts(args, "--workers")
    cfg = get_preset(args.preset)
    cfg = cfg.override(**parse_overrides(args.set, cfg))
    if args.workers is not None:
        cfg = cfg.override(workers=args.workers)
    _check_run(args.run)
    m = finetune(args.run, cfg, resume=args.resume, progress=not args.quiet, backend=_backend(args))
    last = m.get("last") or {}
    print(f"policy fine-tuned by GRPO to update {m['updates']} ({cfg.groups_per_update} groups x K={cfg.group_size} "
          f"per update, beta_KL={cfg.beta_kl}): rollout DS {last.get('driving_score', float('nan')):.1f}, "
          f"{m['zero_var_groups']} zero-variance groups, {m['restarts']} worker restarts")
    print(f"  run: {Path(args.run) / 'grpo'}  (checkpoints, tb/, metrics.json)")
    return 0


def _check_run(run: str) -> None:
    if not (Path(run) / "world_model" / "ckpt" / "latest.json").exists():
        raise FileNotFoundError(f"--run {run}: no trained world model there (run crispdrive train-world-model "
                                f"--run {run} first)")


def _add_stage_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", "--run-dir", dest="run", required=True,
                   help="run directory holding the trained world model (--run-dir under torchrun, " + TORCHRUN_RUN + ")")
    p.add_argument("--preset", default="demo", help="debug | demo | bench | paper")
    p.add_argument("--resume", action=argparse.BooleanOptionalAction, default=True,
                   help="continue from the newest checkpoint in RUN (default on)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a config field, e.g. --set horizon=9 (repeatable)")
    p.add_argument("--quiet", action="store_true")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="crispdrive", description=__doc__)
    p.add_argument("--debug", action="store_true",
                   help="show the full traceback of an error instead of its one-line message (before the command)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads of this process (before the command; default: one per core). Two jobs side by "
                        "side on the same cores: give each a share (--threads 1 on 2 cores) — with the default both "
                        "run several times slower (BENCHMARKS.md 'Two torch processes on two cores')")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("scenarios", help="list the scenario types and their abilities")
    s.set_defaults(fn=cmd_scenarios)

    c = sub.add_parser("collect", help="drive scenario routes with the privileged expert and record episodes")
    c.add_argument("--scenarios", default=None, help="comma-separated scenario names (default: all)")
    c.add_argument("--episodes", type=int, required=True, help="number of episodes (round-robin over scenarios)")
    c.add_argument("--workers", type=int, default=1, help="parallel worker processes")
    c.add_argument("--out", required=True, help="dataset directory (created; a rerun resumes)")
    c.add_argument("--seed-start", type=int, default=0, help="first training route seed")
    c.add_argument("--semantic", action="store_true", help="also record the cameras' semantic masks")
    c.add_argument("--max-steps", type=int, default=None, help="cut each episode after this many steps")
    c.add_argument("--noise", type=float, default=0.05, help="expert action noise (std)")
    c.add_argument("--perturb", type=float, default=0.02, help="chance per step of a recovery perturbation")
    c.add_argument("--brake-perturb", type=float, default=0.004,
                   help="chance per step of a brake burst (the car slows, often to a stop, and the expert pulls away)")
    c.add_argument("--inattention", type=float, default=0.05,
                   help="chance per step, while a road user is close ahead, of an inattention burst (1.5-4 s "
                        "keeping lane and speed, blind to it: the data gets collisions and late recoveries; the "
                        "label stays the expert's decision)")
    c.add_argument("--surge", type=float, default=0.0,
                   help="chance per step, while a road user is close ahead, of a surge burst (0.8-2.5 s of throttle "
                        "towards it: the data's examples of what throttle does to the gap; the label stays the "
                        "expert's decision; default 0)")
    c.add_argument("--expert-styles", choices=("none", "uniform"), default="none",
                   help="uniform: the expert drives each episode in its own style s ~ U[0, 1] (recorded in the "
                        "episode; the policy's expert-action term imitates it in that style)")
    c.add_argument("--agent", default=None,
                   help="a camera-only agent drives instead of the expert (a policy run RUN#ppo, sb3:PATH, onnx:FILE) "
                        "while the expert labels every step: the recorded action is the agent's, the imitation label "
                        "the expert's (the world model's examples of actions that are not the expert's reaction)")
    c.add_argument("--quiet", action="store_true")
    _add_backend_args(c, "episodes")
    _add_sim_args(c, size_of_run=True)
    c.set_defaults(fn=cmd_collect)

    n = sub.add_parser("snapshot", help="write a PNG of the camera views, masks and BEV of a scenario")
    n.add_argument("--scenario", required=True)
    n.add_argument("--seed", type=int, default=0)
    n.add_argument("--step", type=int, default=60, help="expert steps to drive before the picture")
    n.add_argument("--out", required=True, help="output PNG path")
    _add_sim_args(n)
    n.set_defaults(fn=cmd_snapshot, image_size=128)

    e = sub.add_parser("evaluate", help="closed-loop evaluation on a bench with Bench2Drive's metrics")
    e.add_argument("--agent", required=True,
                   help="expert | random | constant | lane-keep | RUN (its newest policy; RUN#ppo or RUN#grpo) | "
                        "sb3:PATH (the model-free camera PPO baseline) | onnx:FILE (an exported agent, crispdrive "
                        "export)")
    e.add_argument("--bench", default="crisp-bench")
    e.add_argument("--out", required=True, help="output directory (a rerun resumes)")
    e.add_argument("--style", default=None,
                   help="conservative | moderate | aggressive | a number in [0, 1]; comma-separate several")
    e.add_argument("--workers", type=int, default=1)
    e.add_argument("--seeds", default=None, help="replace the bench's seeds: every scenario type x each seed")
    e.add_argument("--scenarios", default=None, help="comma-separated scenario types: only their routes (default all)")
    e.add_argument("--training-seeds", action="store_true",
                   help="allow --seeds below 1000000 (training routes: the score is not an evaluation)")
    e.add_argument("--mode", default="bench2drive", choices=["bench2drive", "corrected"],
                   help="comfort computed as Bench2Drive's script does (default) or corrected")
    e.add_argument("--video", action="store_true", help="write a GIF of cameras and BEV per route")
    e.add_argument("--max-steps", type=int, default=None, help="cut routes after this many steps (debug)")
    e.add_argument("--quiet", action="store_true")
    _add_backend_args(e, "routes")
    _add_sim_args(e, size_of_run=True)
    e.set_defaults(fn=cmd_evaluate)

    w = sub.add_parser("train-world-model", help="stage 1: VAE, latent cache and the Crisp-Drive world model")
    w.add_argument("--data", required=True, help="dataset directory written by crispdrive collect")
    w.add_argument("--preset", default="demo", help="debug | demo | bench | paper")
    w.add_argument("--run", "--run-dir", dest="run", required=True,
                   help="run directory (later stages add to it); --run-dir under torchrun (" + TORCHRUN_RUN + ")")
    w.add_argument("--resume", action=argparse.BooleanOptionalAction, default=True,
                   help="continue from the newest checkpoint in RUN (default on)")
    w.add_argument("--device", default="auto", help="auto | cpu | cuda | cuda:N")
    w.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a config field, e.g. --set temporal=gru --set steps=500 (repeatable)")
    w.add_argument("--quiet", action="store_true")
    w.set_defaults(fn=cmd_train_world_model)

    t = sub.add_parser("train-policy", help="stage 2a: PPO on imagined rollouts of the frozen world model")
    _add_stage_args(t)
    t.add_argument("--device", default="auto", help="auto | cpu | cuda | cuda:N")
    t.set_defaults(fn=cmd_train_policy)

    f = sub.add_parser("finetune", help="stage 2b: GRPO on parallel closed-loop rollouts from the PPO policy")
    _add_stage_args(f)
    f.add_argument("--workers", type=int, default=None, help="rollout worker processes (default: the preset's)")
    _add_backend_args(f, "rollouts")
    f.set_defaults(fn=cmd_finetune)

    d = sub.add_parser("demo", help="run the main job at demo scale")
    d.add_argument("--out", default="demo_out")
    d.add_argument("--episodes", type=int, default=None, help="episodes to collect (default: four per scenario)")
    d.add_argument("--workers", type=int, default=2)
    d.add_argument("--preset", default="demo", help="the world-model and policy stages' preset (debug | demo | bench)")
    d.add_argument("--eval-seeds", default=None, help="crisp-bench evaluation seeds (default: 1000000)")
    d.add_argument("--set-wm", action="append", metavar="KEY=VALUE", help="world-model config override")
    d.add_argument("--set-policy", action="append", metavar="KEY=VALUE", help="policy config override")
    d.add_argument("--eval-scenarios", default=None, help="comma-separated scenario types to evaluate (default all)")
    d.add_argument("--max-steps", type=int, default=None, help="cut episodes and evaluation routes (smoke tests)")
    d.add_argument("--expert-styles", choices=("none", "uniform"), default="uniform",
                   help="the collection's expert styles (crispdrive collect --expert-styles); default uniform")
    d.add_argument("--quiet", action="store_true")
    d.set_defaults(fn=cmd_demo)

    from . import baseline, bench2drive, experiment, export, openloop, report, show_config

    bench2drive.register(sub)
    openloop.register(sub)
    export.register(sub)
    baseline.register(sub)
    experiment.register(sub)
    report.register(sub)
    show_config.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from ..utils.backends import MissingExtraError
    from ..utils.errors import StageFailed

    python_format = warnings.formatwarning
    if not args.debug:
        warnings.formatwarning = one_line_warnings(args.command)
    try:
        if args.threads is not None:
            set_threads(args.threads)
        return int(args.fn(args) or 0)
    except (ValueError, OSError, MissingExtraError, MemoryError, StageFailed) as e:  # anticipated: bad input,
        # paths, disk, memory, a stage that gave up (diverged, workers crashing; crispdrive.utils.errors)
        if args.debug:
            raise
        print(f"crispdrive {args.command}: error: {describe_error(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:
        from ..utils.workers import Interrupted

        detail = (str(e) if isinstance(e, Interrupted) and str(e)
                  else "what was finished is kept; a rerun with the same settings resumes")
        print(f"crispdrive {args.command}: interrupted; {detail}", file=sys.stderr)
        return 130
    finally:
        warnings.formatwarning = python_format


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
