"""`crispdrive export RUN --format onnx --out agent.onnx`: the run's camera-only agent as one ONNX graph, with the
style s as a run-time input (crispdrive.deploy; docs/deploy.md). Drive it with `crispdrive evaluate --agent
onnx:agent.onnx`, or from your own loop with `crispdrive.deploy.runtime.OnnxAgent`.
"""

from __future__ import annotations

import argparse


def cmd_export(args) -> int:
    from ..deploy.export import check_format, export_run

    check_format(args.format)
    if args.check_steps < 0:
        raise ValueError(f"--check-steps {args.check_steps}: must be at least 0")
    m = export_run(args.run, args.format, args.out, stage=args.stage, camera_size=args.camera_size,
                   check_steps=args.check_steps)
    src = m["source"]
    print(f"exported {src.get('stage')} policy (step {src.get('step')}) of {args.run} to {args.out} "
          f"({m['world_model'].replace('_', '-')} world model, {m['num_cameras']} cameras at "
          f"{m['camera_size']}x{m['camera_size']}, stride {m['stride']}, window {m['context']} x {m['state_dim']}) "
          f"in {m['export_s']:.1f} s")
    if "check" in m:
        c = m["check"]
        print(f"  onnxruntime vs PyTorch over {c['steps']} consecutive control steps: max |action difference| "
              f"{c['max_abs_diff']:.1e}")
    print(f"  drive it: crispdrive evaluate --agent onnx:{args.out} --out EVAL_DIR")
    return 0


def register(sub) -> argparse.ArgumentParser:
    """Add `export` to a subparsers object (the `crispdrive` command's)."""
    p = sub.add_parser("export", help="export a trained run's agent for deployment (ONNX, the style as an input)")
    p.add_argument("run", help="run directory with a trained world model and policy")
    p.add_argument("--format", default="onnx", help="onnx (the only format)")
    p.add_argument("--out", required=True, help="output file, e.g. agent.onnx")
    p.add_argument("--stage", default="newest", help="newest (GRPO when fine-tuned, else PPO) | ppo | grpo")
    p.add_argument("--camera-size", type=int, default=None,
                   help="square camera resolution the graph takes (default: the VAE's; an integer multiple of it "
                        "is area-downsampled inside the graph)")
    p.add_argument("--check-steps", type=int, default=12,
                   help="control steps run on onnxruntime beside PyTorch after export (0: no check)")
    p.set_defaults(fn=cmd_export)
    return p
