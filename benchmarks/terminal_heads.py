"""What the world model's reward and continuation heads say where its training episodes end in a collision.

    python benchmarks/terminal_heads.py --run RUN [--style 0.5] [--window 32] [--json F]

For every episode of RUN/world_model's latent cache whose last step is a collision, the posterior over the window of
`--window` steps ending there is filtered and the heads are read at the collision step and 0.5 s (model steps) before:
the reward head at style s (its c_alpha), and sigma(continuation logit). For reference the table gives the recorded
reward of that step (the simulator's default coefficients, `crispdrive.core.reward`) and whether it is terminal.
These are the model's own training episodes: a head that says ~0 and 1.00 here has not learned what a collision is.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from crispdrive.data.dataset import WindowDataset  # noqa: E402
from crispdrive.policy.actor_critic import style_tensor  # noqa: E402
from crispdrive.core.style import check_style  # noqa: E402
from crispdrive.core.style import StyleSpace  # noqa: E402
from crispdrive.world_model.checkpoint import frame_stride, load_world_model  # noqa: E402
from crispdrive.world_model.train import step_keys  # noqa: E402


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True, help="run directory holding world_model/ and its latents")
    ap.add_argument("--style", type=float, default=0.5, help="style s in [0, 1] of the reward head (0.5)")
    ap.add_argument("--window", type=int, default=32, help="filtered steps ending at the collision (32)")
    ap.add_argument("--json", type=Path, help="also write the rows here")
    args = ap.parse_args(argv)
    style = check_style(args.style)
    if args.window < 6:
        ap.error(f"--window {args.window} must be >= 6")
    torch.set_num_threads(1)
    torch.manual_seed(0)  # the filter draws posterior samples: the same draws on every run
    wm_dir = args.run / "world_model"
    model = load_world_model(wm_dir).eval()
    keys = sorted(set(step_keys(model.cfg)) | {"rt_collision", "reward", "is_terminal"})
    # model steps (crispdrive.data.timescale), phase 0: the windows ending at each episode's last step
    ds = WindowDataset(wm_dir / "latents", seq_len=args.window, keys=keys, static_keys=["extrinsics"], stride=1,
                       frame_stride=frame_stride(model), pad_short=True)
    back = max(1, int(round(0.5 * model.cfg.model_hz)))  # model steps in 0.5 s
    _, alpha_norm = style_tensor(StyleSpace(), style)
    rows = []
    try:
        ends = {}  # episode -> index of its last window (the one ending at the episode's last step)
        for i in range(len(ds)):
            if ds.window_phase(i) == 0:
                ends[ds.window_index(i)[0]] = i  # windows are in start order within an episode
        with torch.no_grad():
            for e, i in sorted(ends.items()):
                item = ds[i]
                valid = item.get("_valid")
                last = int(valid.sum()) - 1 if valid is not None else len(item["is_terminal"]) - 1
                if last < back or not bool((item["rt_collision"][last] > 0).any()):
                    continue
                batch = {k: v[None] for k, v in item.items() if isinstance(v, torch.Tensor)}
                feats = model.decision_features(model.observe_batch(batch))
                feats = feats.reshape(-1, feats.shape[-1])
                c_alpha = model.style_embedding(alpha_norm[None]).expand(feats.shape[0], -1)
                r = model.reward(feats, c_alpha).numpy()
                cont = torch.sigmoid(model.cont(feats)).numpy()
                rows.append((ds.episode_path(e).name, float(item["reward"][last]), bool(item["is_terminal"][last]),
                             float(r[last]), float(cont[last]), float(r[last - back]), float(cont[last - back])))
    finally:
        ds.close()
    print(f"{len(rows)} collision endings in {wm_dir}/latents; heads at style {style:g}")
    print("| episode | recorded reward | terminal | reward head | continuation | reward head −0.5 s | "
          "continuation −0.5 s |\n|---|---|---|---|---|---|---|")
    for name, rec, term, r, c, r5, c5 in rows:
        print(f"| {name} | {rec:.2f} | {term} | {r:.2f} | {c:.2f} | {r5:.2f} | {c5:.2f} |")
    if rows:
        a = np.asarray([row[1:] for row in rows], float)
        print(f"mean: recorded {a[:, 0].mean():.2f}, reward head {a[:, 2].mean():.2f}, continuation "
              f"{a[:, 3].mean():.2f} (0.5 s before: {a[:, 4].mean():.2f}, {a[:, 5].mean():.2f})")
    fields = ("episode", "recorded_reward", "terminal", "reward_head", "continuation", "reward_head_before",
              "continuation_before")
    out = {"run": str(args.run), "style": style, "window": args.window, "back_model_steps": back,
           "rows": [dict(zip(fields, row)) for row in rows]}
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
