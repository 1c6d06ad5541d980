"""The speed of this checkout against an earlier commit, measured in one run (issue 25, item 5).

    python benchmarks/against_commit.py --commit e2cbc63 [--what train,imagine] [--preset demo] [--rounds 3]
                                        [--train-updates 6] [--batch 1024] [--profile] [--json out.json]

The commit's tree is exported (`git archive`, nothing of the working tree touched) into a temporary folder; then, for
`--rounds` rounds, each measurement runs once in the commit's tree and once in this checkout, each in a fresh Python
process, alternating, so that a change of machine load hits both alike. Reported: the median of each side, each
round's ratio (this checkout's speed over the commit's) and the median of those ratios — the figure — with their range;
for training also the ratio by process CPU time (less sensitive to time the machine gives to other jobs).

- **train**: seconds per world-model update (loss, backward, Adam) of the two-branch model on a synthetic batch of the
  preset's shapes (`bench_world_model.train_rates`, the median over `--train-updates` updates after 2 warm-up
  updates), as sequence steps/s.
- **imagine**: PPO's imagined steps/s at `--batch`, τ of the preset, rollout with the policy in the loop
  (`bench_policy.bench_imagination`, the median of 3 rollouts after a warm-up).

- **--profile**: where the time goes on each side, once: ms of the world-model update's parts (encoder, filter,
  the rest) and the PPO rollout, and the rollout's five costliest operators.

Both sides run the measurement functions of their own tree, so the commit must have them (any commit since
2026-12-12 does).
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import tempfile
from pathlib import Path
from statistics import median

ROOT = Path(__file__).resolve().parents[1]

SNIPPETS = {
    "train": ("import json, sys; sys.path[:0] = ['.', 'benchmarks']\n"
              "from bench_world_model import train_rates\n"
              "rows = [r for r in train_rates({preset!r}, {updates}, 2) if r['model'] == 'two-branch']\n"
              "print('RESULT', json.dumps([rows[0]['sequence_steps_per_s'],\n"
              "                            rows[0]['batch'] * rows[0]['seq_len'] / rows[0]['cpu_s_per_update']]))\n"),
    "imagine": ("import json, sys; sys.path[:0] = ['.', 'benchmarks']\n"
                "from bench_policy import bench_imagination\n"
                "r = bench_imagination({batch}, 3, {preset!r})\n"
                "print('RESULT', json.dumps([r['imagined_steps_per_s_rollout'], None]))\n"),
}
# where the time goes, on each side: ms of the world-model update's parts (forward + backward) and the PPO rollout's
# five costliest operators (torch.profiler, self CPU time)
PROFILE = """
import json, sys, time; sys.path[:0] = ['.', 'benchmarks']
import torch
from bench_world_model import synthetic_batch
from bench_policy import demo_parts, synthetic_starts
from crispdrive.core.style import StyleSpace
from crispdrive.policy.config import get_preset as policy_preset
from crispdrive.policy.imagination import imagine_batch
from crispdrive.policy.ppo import build_actor_critic
from crispdrive.world_model.config import get_preset
from crispdrive.world_model.losses import batch_measurements, world_model_loss
from crispdrive.world_model.model import WorldModel

def ms(fn, n=5):
    fn()
    ts = []
    for _ in range(n):
        t0 = time.perf_counter(); fn(); ts.append(time.perf_counter() - t0)
    return 1000 * sorted(ts)[n // 2]

cfg = get_preset({preset!r}); torch.manual_seed(0)
m = WorldModel(cfg, cfg.image_size // 8)
batch = synthetic_batch(cfg, cfg.batch_size, cfg.seq_len)
lat, ext = batch['lat_mean'].float(), batch['extrinsics'].float()
pa, isf, meas = batch['prev_action'].float(), batch['is_first'].bool(), batch_measurements(batch)
v = m.encoder.encode_window(lat, ext, pa, isf, meas).detach().requires_grad_()
def filt():
    tr = m.filter(v, pa, isf)
    sum(x.sum() for x in (tr.h_ego, tr.h_env, tr.z_env, tr.zr_env, tr.prior_env.mean, tr.post_env.std)).backward()
parts = {{'encoder': ms(lambda: m.encoder.encode_window(lat, ext, pa, isf, meas).sum().backward()),
          'filter (recurrence, prior, temporal)': ms(filt),
          'whole update (loss forward + backward)': ms(lambda: world_model_loss(m, batch, StyleSpace(),
                                                        torch.Generator().manual_seed(0)).total.backward())}}
parts['rest (heads, decoder, decision, losses)'] = (parts['whole update (loss forward + backward)']
                                                    - parts['encoder'] - parts['filter (recurrence, prior, temporal)'])
model, _ = demo_parts({preset!r})
for p in model.parameters():
    p.requires_grad_(False)
pc = policy_preset({preset!r}).override(batch={batch})
ac = build_actor_critic(model, pc)
starts = synthetic_starts(model, context=pc.context)
def roll():
    with torch.no_grad():
        imagine_batch(model, ac, starts, StyleSpace(), {batch}, pc.horizon, pc.policy_input,
                      torch.Generator().manual_seed(0), pc.obs_measurements)
parts['PPO rollout'] = ms(roll, 3)
from torch.profiler import ProfilerActivity, profile
with profile(activities=[ProfilerActivity.CPU]) as prof:
    roll()
ops = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)[:5]
top = [[e.key, e.self_cpu_time_total / 1000, e.count] for e in ops]
print('RESULT', json.dumps([parts, top]))
"""
UNITS = {"train": "sequence steps/s", "imagine": "imagined steps/s"}


def export_tree(commit: str, dest: Path) -> str:
    """`git archive` of `commit` into dest; returns the full hash. A bad commit is refused by name."""
    try:
        full = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--verify", f"{commit}^{{commit}}"], check=True,
                              capture_output=True, text=True).stdout.strip()
    except subprocess.CalledProcessError:
        raise SystemExit(f"--commit {commit!r}: not a commit of {ROOT}") from None
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", full], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)
    return full


def run_snippet(tree: Path, code: str, what: str):
    """Run `code` in a fresh Python process in `tree`; the JSON after its last "RESULT " line."""
    p = subprocess.run([sys.executable, "-c", code], cwd=tree, capture_output=True, text=True)
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
    if p.returncode or not lines:
        raise SystemExit(f"{what} in {tree} failed (exit {p.returncode}):\n{p.stderr[-2000:]}")
    return json.loads(lines[-1][len("RESULT "):])


def measure(tree: Path, what: str, args) -> tuple[float, float | None]:
    """(rate by wall time, rate by process CPU time or None) of one measurement in a fresh process in `tree`."""
    code = SNIPPETS[what].format(preset=args.preset, updates=args.train_updates, batch=args.batch)
    wall, cpu = run_snippet(tree, code, what)
    return float(wall), None if cpu is None else float(cpu)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--commit", required=True, help="the earlier commit (hash, tag or branch)")
    ap.add_argument("--what", default="train,imagine", help=f"comma-separated, of {', '.join(SNIPPETS)}")
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--train-updates", type=int, default=6)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--profile", action="store_true",
                    help="also where the time goes on each side (one run each, after the rounds)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    what = [w for w in args.what.split(",") if w]
    bad = [w for w in what if w not in SNIPPETS]
    if bad or not what:
        ap.error(f"--what {args.what!r}: allowed {', '.join(SNIPPETS)}")
    for name in ("rounds", "train_updates", "batch"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    with tempfile.TemporaryDirectory(prefix="crispdrive-against-") as tmp:
        old_tree = Path(tmp)
        full = export_tree(args.commit, old_tree)
        here = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True).stdout
        dirty = bool(subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
                                    capture_output=True, text=True).stdout.strip())
        res = {"machine": platform.node(), "commit": full, "checkout": here.strip() + (" + changes" if dirty else ""),
               "preset": args.preset, "rounds": args.rounds, "results": {}}
        for w in what:
            old, new = [], []
            for r in range(args.rounds):
                old.append(measure(old_tree, w, args))
                new.append(measure(ROOT, w, args))
                print(f"{w} round {r + 1}: commit {old[-1][0]:,.0f}  checkout {new[-1][0]:,.0f} {UNITS[w]} "
                      f"(×{new[-1][0] / old[-1][0]:.2f})", flush=True)
            ratios = [n[0] / o[0] for o, n in zip(old, new)]
            row = {"unit": UNITS[w], "commit": [o[0] for o in old], "checkout": [n[0] for n in new],
                   "commit_median": median(o[0] for o in old), "checkout_median": median(n[0] for n in new),
                   "round_ratios": ratios, "ratio": median(ratios)}
            if old[0][1] is not None:  # by process CPU time: less sensitive to time the machine gives elsewhere
                row["cpu_ratio"] = median(n[1] / o[1] for o, n in zip(old, new))
            res["results"][w] = row
        if args.profile:
            res["profile"] = {side: run_snippet(tree, PROFILE.format(preset=args.preset, batch=args.batch), "profile")
                              for side, tree in (("commit", old_tree), ("checkout", ROOT))}
    for w, r in res["results"].items():
        cpu = f"; by CPU time ×{r['cpu_ratio']:.2f}" if "cpu_ratio" in r else ""
        print(f"{w}: {r['checkout_median']:,.0f} against {r['commit_median']:,.0f} {r['unit']} (medians); "
              f"×{r['ratio']:.2f} (median of the {args.rounds} rounds' ratios; range ×{min(r['round_ratios']):.2f}"
              f"–×{max(r['round_ratios']):.2f}){cpu}")
    if "profile" in res:
        (pc, top_c), (pn, top_n) = res["profile"]["commit"], res["profile"]["checkout"]
        print("\n| part (forward + backward, ms) | commit | checkout |\n|---|---|---|")
        for k in pc:
            print(f"| {k} | {pc[k]:.0f} | {pn[k]:.0f} |")
        for side, top in (("commit", top_c), ("checkout", top_n)):
            print(f"\nPPO rollout, {side}: " + "; ".join(f"{k} {t:.0f} ms ({n} calls)" for k, t, n in top))
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    main()
