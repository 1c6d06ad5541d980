"""`crispdrive train-model-free`: the model-free PPO baseline from the cameras (stable-baselines3; docs/baselines.md).

`register(sub)` adds the subcommand to a `crispdrive` subparsers object; evaluate the result with
`crispdrive evaluate --agent sb3:RUN`.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def cmd_train_model_free(args) -> int:
    from ..baselines import require_sb3

    require_sb3()
    from ..baselines.model_free import get_preset, parse_overrides, train_model_free

    cfg = get_preset(args.preset)
    overrides = parse_overrides(args.set)
    if args.style is not None:
        overrides["style"] = args.style
    if args.envs is not None:
        if args.envs < 1:
            raise ValueError(f"--envs {args.envs} must be >= 1")
        overrides["n_envs"] = args.envs
    cfg = cfg.override(**overrides)
    m = train_model_free(args.out, cfg, device=args.device, resume=args.resume, progress=not args.quiet)
    out = Path(args.out)
    if m.get("steps_this_session", 0) == 0:
        print(f"model-free PPO in {out} is already trained to {m.get('num_timesteps')} steps "
              f"(total_timesteps={cfg.total_timesteps}); raise it with --set total_timesteps=N --resume to go on")
        return 0
    last = m.get("last_100_episodes") or {}
    print(f"model-free PPO ({args.preset}, style {cfg.style}) trained to {m['num_timesteps']} steps on {m['device']} "
          f"with {cfg.n_envs} envs: {m['steps_per_s']:.0f} steps/s this session ({m['elapsed_s'] / 60:.1f} min)")
    if last.get("episodes"):
        print(f"  last {last['episodes']} training episodes: style return {last['style_return']:.1f}, "
              f"route completion {last['route_completion']:.1f} %, collisions {100 * last['collision_rate']:.0f} %, "
              f"completed {100 * last['success_rate']:.0f} %")
    print(f"  run: {out}  (config.json, ckpt/, model.zip, tb/, metrics.json)")
    print(f"  evaluate: crispdrive evaluate --agent sb3:{out} --bench crisp-bench --out {out}/eval")
    return 0


def register(sub) -> argparse.ArgumentParser:
    """Add `train-model-free` to a subparsers object (the `crispdrive` command's)."""
    p = sub.add_parser("train-model-free",
                       help="baseline: model-free PPO (stable-baselines3) from the cameras on the crisp simulator")
    p.add_argument("--out", required=True, help="run directory (config.json, ckpt/, model.zip, tb/, metrics.json)")
    p.add_argument("--preset", default="demo", help="debug | demo | paper")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a config field, e.g. --set total_timesteps=20000 (repeatable)")
    p.add_argument("--style", default=None,
                   help="the fixed reward style: conservative | moderate (default) | aggressive | a number in [0, 1]")
    p.add_argument("--envs", type=int, default=None, help="parallel environments (default: the preset's)")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda | cuda:N")
    p.add_argument("--resume", action="store_true",
                   help="continue from the newest checkpoint in --out up to total_timesteps")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(fn=cmd_train_model_free)
    return p
