"""How closely a trained policy follows the expert on the world model's own training steps, per scenario type.

For every valid start state of RUN's latent cache (the steps the expert-action term imitates), the policy's mean
action in the style the episode's expert drove (moderate where none is recorded) against the expert's label:
the steering correlation, the mean |steer| of both on the steps where the expert steers (|steer| > 0.1), the mean
steer on the steps where it steers to the positive side, and the mean pedal. An in-sample fit: what the policy
could learn, not how it generalises (BENCHMARKS.md, "Overtaking").

    python benchmarks/imitation_by_scenario.py --run RUN [--stage ppo|grpo|newest] [--json F]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from crispdrive.core.style import StyleSpace  # noqa: E402
from crispdrive.policy.actor_critic import style_tensor  # noqa: E402
from crispdrive.policy.imagination import StartStates, model_rate_sequences  # noqa: E402
from crispdrive.policy.ppo import load_policy  # noqa: E402
from crispdrive.world_model.checkpoint import frame_stride, load_world_model, policy_latents  # noqa: E402

STEERING = 0.1  # |expert steer| above which a step counts as steering


def measure(run: Path, stage: str = "newest", chunk: int = 2048) -> dict:
    model = load_world_model(run / "world_model", device="cpu").eval()
    ac, cfg, _ = load_policy(run, stage)
    ac.eval()
    lat = policy_latents(run / "world_model")
    starts = StartStates.build(model, lat, cfg.context, recurrence=cfg.start_states)
    keys = ["lat_mean", "prev_action", "is_first", "speed", "command", "target_point"]
    scenario: list[str] = []  # StartStates.build's order (model_rate_sequences' docstring)
    for rec, _, w in model_rate_sequences(lat, frame_stride(model), cfg.context, keys,
                                          extra=("expert_action", "action")):
        scenario += [str(rec.meta.get("scenario", "?"))] * len(w["is_first"])
    if len(scenario) != len(starts.actions):
        raise RuntimeError(f"{len(scenario)} scenario labels for {len(starts.actions)} start states")
    idx, space, means = starts.valid, StyleSpace(), []
    with torch.no_grad():
        for i in range(0, len(idx), chunk):
            j = idx[i:i + chunk]
            s = starts.imitation_styles(j, torch.full((len(j),), 0.5), "auto")
            _, alpha = style_tensor(space, s)
            feat = starts.decision_features(model, j, cfg.policy_input, cfg.obs_measurements)
            means.append(ac.dist(ac.policy_feature(feat, alpha)).mean())
    pol, exp = torch.cat(means).numpy(), starts.actions[idx].numpy()
    scen = np.asarray(scenario)[idx.numpy()]
    rows = []
    for name in sorted(set(scen)):
        m = scen == name
        e, p = exp[m], pol[m]
        steer, pos = np.abs(e[:, 0]) > STEERING, e[:, 0] > STEERING
        corr = float(np.corrcoef(e[:, 0], p[:, 0])[0, 1]) if m.sum() > 1 and e[:, 0].std() > 0 and p[:, 0].std() > 0 \
            else float("nan")

        def mean(x) -> float:
            return float(x.mean()) if len(x) else float("nan")

        rows.append({"scenario": str(name), "steps": int(m.sum()), "steer_corr": corr, "steering_steps": int(steer.sum()),
                     "expert_abs_steer": mean(np.abs(e[steer, 0])), "policy_abs_steer": mean(np.abs(p[steer, 0])),
                     "positive_steps": int(pos.sum()), "expert_positive_steer": mean(e[pos, 0]),
                     "policy_positive_steer": mean(p[pos, 0]), "expert_pedal": mean(e[:, 1]),
                     "policy_pedal": mean(p[:, 1])})
    return {"run": str(run), "stage": stage, "start_states": int(len(idx)), "rows": rows}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, help="a run with world_model/ and a trained policy")
    ap.add_argument("--stage", default="newest", choices=("newest", "ppo", "grpo"))
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args(argv)
    run = Path(args.run)
    if not (run / "world_model").is_dir():
        ap.error(f"--run {run}: no world_model/ there")
    torch.set_num_threads(min(2, torch.get_num_threads()))
    out = measure(run, args.stage)
    print(f"{'scenario':26s} {'steps':>6s} {'corr':>5s} | steering: {'n':>5s} {'exp':>5s} {'pol':>5s} | "
          f"positive: {'n':>5s} {'exp':>5s} {'pol':>5s} | pedal exp  pol")
    for r in out["rows"]:
        print(f"{r['scenario']:26s} {r['steps']:6d} {r['steer_corr']:5.2f} | {r['steering_steps']:15d} "
              f"{r['expert_abs_steer']:5.2f} {r['policy_abs_steer']:5.2f} | {r['positive_steps']:15d} "
              f"{r['expert_positive_steer']:5.2f} {r['policy_positive_steer']:5.2f} | {r['expert_pedal']:+.2f} "
              f"{r['policy_pedal']:+.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
