"""`crispdrive report RUN... --eval DIR... --experiments DIR --out DIR`: an offline HTML report (and Markdown).

`register(sub)` adds the subcommand to the `crispdrive` parser's subparsers; `python -m crispdrive.cli.report ...`
runs it on its own."""

from __future__ import annotations

import argparse
import sys

HELP = "write a self-contained HTML report (and Markdown) of runs, evaluations and experiment tables"
EPILOG = """examples:
  crispdrive report demo_out/run --eval demo_out/eval/* --data demo_out/data --out demo_out/report
  crispdrive report --eval runs/r1/eval runs/eval-expert --out report
  crispdrive report --experiments runs/experiments --out report
Give RUN directories before the options (--eval takes every directory that follows it)."""


def cmd_report(args) -> int:
    from ..report import build_report

    m = build_report(runs=args.runs, evals=args.eval or [], experiments=args.experiments, data=args.data,
                     out=args.out, title=args.title, horizon_s=args.horizon, world_model=not args.no_world_model,
                     max_relevance=args.relevance_scenes, progress=not args.quiet)
    print(f"report: {m['html']} ({m['figures']} figures, {m['total_seconds']:.1f} s)")
    print(f"        {m['markdown']} (+ {len(m['images'])} PNG files in {args.out}/images)")
    for s in m["skipped"]:
        print(f"  left out: {s}")
    return 0


def _positive_int(v: str) -> int:
    try:
        n = int(v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{v!r} is not an integer") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"{v!r} must be >= 0")
    return n


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("runs", nargs="*", metavar="RUN",
                   help="run directories (world_model/, policy/, grpo/): training curves, camera strips, relevance")
    p.add_argument("--eval", nargs="+", metavar="DIR", default=None,
                   help="output directories of crispdrive evaluate (summary.json, results.json)")
    p.add_argument("--experiments", metavar="DIR", default=None,
                   help="directory of <table>.json files written by crispdrive experiment")
    p.add_argument("--data", metavar="DIR", default=None,
                   help="the dataset the run's world model was trained on (real frames for the camera strip)")
    p.add_argument("--out", metavar="DIR", required=True,
                   help="output directory: report.html, report.md, images/, report.json")
    p.add_argument("--title", default=None, help="report title (default: 'Crisp-Drive report')")
    p.add_argument("--horizon", type=float, default=10.0,
                   help="seconds of imagination in the camera strip (default 10, the paper's longest horizon)")
    p.add_argument("--relevance-scenes", type=_positive_int, default=2, metavar="N",
                   help="interactive episodes to draw relevance weights for (default 2)")
    p.add_argument("--no-world-model", action="store_true",
                   help="skip the pictures that run the world model (camera strip, relevance)")
    p.add_argument("--quiet", action="store_true")


def register(sub) -> argparse.ArgumentParser:
    """Add `report` to an argparse subparsers object (`parser.add_subparsers()`)."""
    p = sub.add_parser("report", help=HELP, description=HELP, epilog=EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    p.set_defaults(fn=cmd_report)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="crispdrive")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["report", *(sys.argv[1:] if argv is None else argv)])
    try:
        return int(args.fn(args) or 0)
    except (ValueError, FileNotFoundError) as e:
        print(f"crispdrive report: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("crispdrive report: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
