"""Subcommand ``import-bench2drive``: Bench2Drive-base clips -> a crispdrive dataset (crispdrive.data.bench2drive).

    crispdrive import-bench2drive SRC --out DIR [--image-size 64] [--max-frames N] [--semantic]
"""

from __future__ import annotations

__all__ = ["register", "cmd_import_bench2drive"]


def cmd_import_bench2drive(args) -> int:
    from ..data.bench2drive import import_bench2drive

    res = import_bench2drive(args.src, args.out, image_size=args.image_size, max_frames=args.max_frames,
                             semantic=args.semantic, progress=not args.quiet)
    done = [r for r in res if not r["skipped"]]
    frames = sum(r["frames"] for r in done)
    print(f"imported {len(done)} Bench2Drive clip{'s' if len(done) != 1 else ''} ({frames} frames at 10 Hz, "
          f"{args.image_size}x{args.image_size}) into {args.out}; {len(res) - len(done)} already there")
    for r in done:
        print(f"  {r['clip']}: {r['frames']} frames, route completion {100 * r['route_completion']:.0f} %, "
              f"{r['collisions']} collision{'s' if r['collisions'] != 1 else ''}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("import-bench2drive", help="convert Bench2Drive-base clips into crispdrive episodes")
    p.add_argument("src", help="a clip directory <Scenario>_<Town>_Route<N>_Weather<M>/ or a directory of them")
    p.add_argument("--out", required=True, help="dataset directory (created; a rerun skips the clips already there)")
    p.add_argument("--image-size", type=int, default=64, help="square image size S of the episodes (default 64)")
    p.add_argument("--max-frames", type=int, default=None, help="keep only the first N frames of each clip")
    p.add_argument("--semantic", action="store_true",
                   help="also import camera/semantic_<cam>/ masks (CARLA tags -> crispdrive classes; openloop's IoU)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(fn=cmd_import_bench2drive)
