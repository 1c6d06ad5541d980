"""Subcommands of the open-loop rollout metrics (docs/openloop.md): ``train-segmenter`` and ``openloop``.

``register(sub)`` adds both to an ``argparse`` subparsers object; each sets ``fn`` (called with the parsed args,
returns an exit code; bad input raises ValueError / FileNotFoundError, which ``crispdrive``'s main prints).

    crispdrive train-segmenter --data DIR --out SEG.safetensors [--steps 1500 --batch 32 --seed 0 --device auto]
    crispdrive openloop --run RUN --data HELD_OUT_DIR --segmenter SEG.safetensors [--horizons 1,3,5,10
        --episodes N --context 5 --windows 1 --inception PATH --i3d PATH --out JSON]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

__all__ = ["register", "cmd_train_segmenter", "cmd_openloop", "parse_horizons"]


def parse_horizons(text: str) -> tuple[float, ...]:
    """'1,3,5,10' -> (1.0, 3.0, 5.0, 10.0); ValueError naming --horizons otherwise."""
    try:
        hs = tuple(float(x) for x in str(text).split(",") if x.strip())
    except ValueError:
        raise ValueError(f"--horizons {text!r}: expected comma-separated seconds, e.g. 1,3,5,10") from None
    if not hs:
        raise ValueError(f"--horizons {text!r}: give at least one horizon in seconds")
    return hs


def _device(spec: str):
    from ..utils.device import resolve_device

    return resolve_device(spec)


def cmd_train_segmenter(args) -> int:
    from ..eval.segmentation import train_segmenter

    data = Path(args.data)
    if not data.is_dir():
        raise FileNotFoundError(f"--data {data}: no such dataset directory (collect one with crispdrive collect "
                                "--semantic)")
    out = Path(args.out)
    if out.suffix != ".safetensors":
        raise ValueError(f"--out {out}: the segmenter file must end with .safetensors")
    m = train_segmenter(data, out, steps=args.steps, batch_size=args.batch, seed=args.seed,
                        device=_device(args.device), image_size=args.image_size, width=args.width,
                        progress=not args.quiet)
    val = m.get("val") or {}
    ious = "  ".join(f"{k} {v:.3f}" for k, v in (val.get("iou") or {}).items() if v is not None)
    print(f"segmenter trained for {m['steps']} steps on {m['train_frames']} frames of {m['episodes']} episodes "
          f"({m['image_size']}x{m['image_size']}) in {m['seconds']:.0f} s: loss {m['loss_last50']:.3f}")
    if ious:
        print(f"  validation IoU ({val['frames']} frames of {m['val_episodes']} held-out episodes): {ious}")
    print(f"  wrote {out} and {out.with_suffix('.json')}")
    return 0


def cmd_openloop(args) -> int:
    from ..eval.openloop import format_table, openloop_metrics
    from ..utils.atomic import atomic_write_text

    run = Path(args.run)
    if not run.is_dir():
        raise FileNotFoundError(f"--run {run}: no such run directory")
    res = openloop_metrics(run, args.data, args.segmenter, horizons_s=parse_horizons(args.horizons),
                           context=args.context, episodes=args.episodes, seed=args.seed, inception=args.inception,
                           i3d=args.i3d, clip_len=args.clip_len, windows_per_episode=args.windows,
                           device=_device(args.device), progress=not args.quiet,
                           posterior_recon=args.posterior_recon)
    out = Path(args.out) if args.out else run / "openloop.json"
    atomic_write_text(out, json.dumps(res, indent=1) + "\n")
    print(format_table(res))
    print(f"  ({res['seconds']:.0f} s)  wrote {out}")
    return 0


def register(sub) -> None:
    """Add ``train-segmenter`` and ``openloop`` to the argparse subparsers object ``sub``."""
    t = sub.add_parser("train-segmenter", help="train the camera-frame segmenter (NTA/NTL-IoU; offline FID features)",
                       description="Train the small segmentation network of crispdrive.eval.segmentation on the "
                                   "semantic masks of a dataset collected with crispdrive collect --semantic.")
    t.add_argument("--data", required=True, help="dataset directory with semantic masks")
    t.add_argument("--out", required=True, help="output file, PATH.safetensors (+ PATH.json)")
    t.add_argument("--steps", type=int, default=1500, help="optimizer steps (default 1500)")
    t.add_argument("--batch", type=int, default=32, help="frames per step (default 32)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--device", default="auto", help="auto | cpu | cuda | cuda:N")
    t.add_argument("--image-size", type=int, default=None,
                   help="network input size (default: the dataset's frame size; must divide it)")
    t.add_argument("--width", type=int, default=16, help="channel width (features: 4 x width)")
    t.add_argument("--quiet", action="store_true")
    t.set_defaults(fn=cmd_train_segmenter)

    o = sub.add_parser("openloop", help="open-loop rollout metrics: FID, FVD, NTA-IoU, NTL-IoU at 1/3/5/10 s",
                       description="Open-loop imagined rollouts of RUN's world model on held-out episodes, compared "
                                   "with the real frames (docs/openloop.md).",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    o.add_argument("--run", required=True, help="run directory (RUN/world_model holds the world model)")
    o.add_argument("--data", required=True, help="held-out dataset directory collected with --semantic")
    o.add_argument("--segmenter", required=True, help="segmenter file written by crispdrive train-segmenter")
    o.add_argument("--horizons", default="1,3,5,10", help="comma-separated horizons in seconds")
    o.add_argument("--episodes", type=int, default=None, help="use at most this many episodes (default all)")
    o.add_argument("--context", type=int, default=5, help="observed steps before imagination")
    o.add_argument("--windows", type=int, default=1, help="rollout windows per episode (seeded starts)")
    o.add_argument("--clip-len", type=int, default=8, help="frames per FVD clip / FID band")
    o.add_argument("--seed", type=int, default=0)
    o.add_argument("--inception", default=None,
                   help="local TorchScript frame extractor (B,3,S,S) in [0,1] -> (B,D); default: crispdrive-seg")
    o.add_argument("--i3d", default=None,
                   help="local TorchScript clip extractor (B,3,L,S,S) in [0,1] -> (B,D); default: clip stats")
    o.add_argument("--device", default="auto", help="auto | cpu | cuda | cuda:N")
    o.add_argument("--posterior-recon", action="store_true",
                   help="also decode the posterior state at the compared steps (does the state hold the road users?)")
    o.add_argument("--out", default=None, help="output JSON (default RUN/openloop.json)")
    o.add_argument("--quiet", action="store_true")
    o.set_defaults(fn=cmd_openloop)
