"""`crispdrive demo`: the whole pipeline at demo scale — collect -> world model -> PPO -> GRPO -> evaluation of the
three styles (and the baselines on the same routes) -> a short summary. Every stage resumes, so a rerun after an
interruption continues where it stopped."""

from __future__ import annotations

import json
import time
from pathlib import Path

from ..core.style import NAMED_STYLES

STYLES = list(NAMED_STYLES)  # conservative, moderate, aggressive


def run_demo(out: Path, episodes: int, workers: int, eval_seeds: list[int], wm_preset: str = "demo",
             policy_preset: str = "demo", wm_overrides: dict | None = None, policy_overrides: dict | None = None,
             pictures: bool = True, progress: bool = True, max_steps: int | None = None,
             eval_scenarios: list[str] | None = None, expert_styles: str = "uniform") -> dict:
    from ..data.collect import CollectConfig, collect
    from ..data.format import scan_episodes
    from ..eval.bench import get_bench
    from ..eval.runner import evaluate
    from ..policy.config import get_preset as policy_preset_of
    from ..policy.grpo import finetune
    from ..policy.ppo import train_policy
    from ..sim.config import SimConfig
    from ..world_model.config import get_preset as wm_preset_of
    from ..utils.device import resolve_device
    from ..world_model.train import train_world_model
    from .snapshot import ABILITY_EXAMPLES, write_snapshot

    data, run = out / "data", out / "run"
    wm_cfg = wm_preset_of(wm_preset).override(**(wm_overrides or {}))
    pol_cfg = policy_preset_of(policy_preset).override(workers=workers, **(policy_overrides or {}))
    out.mkdir(parents=True, exist_ok=True)  # after the configs: a bad preset or --set writes nothing
    sim = SimConfig(image_width=wm_cfg.image_size, image_height=wm_cfg.image_size)
    device = resolve_device("auto")
    times: dict[str, float] = {}

    def stage(name):
        print(f"\n== {name} ==", flush=True)
        times[name] = time.time()

    def done(name):
        times[name] = time.time() - times[name]

    stage("collect")
    collect(data, CollectConfig(episodes=episodes, workers=workers, sim=sim, max_steps=max_steps,
                                expert_styles=expert_styles, record_semantic=wm_cfg.needs_semantic),
            progress=progress)
    images = []
    if pictures:
        for ability, (scenario, seed, step) in ABILITY_EXAMPLES.items():
            images.append(str(write_snapshot(scenario, seed, step, out / "images" / f"{ability}.png", 128)))
    done("collect")
    stage("world model")
    wm = train_world_model(data, run, wm_cfg, device, progress=progress)
    done("world model")
    stage("PPO in imagination")
    ppo = train_policy(run, pol_cfg, device, progress=progress)
    done("PPO in imagination")
    stage("GRPO in closed loop")
    grpo = finetune(run, pol_cfg, progress=progress, sim=sim)
    done("GRPO in closed loop")
    stage("evaluation")
    bench = get_bench("crisp-bench").with_seeds(eval_seeds)
    if eval_scenarios:
        bench = bench.with_scenarios(eval_scenarios)
    results: dict[str, dict] = {}
    pair = None
    # The GRPO policy (the system's final output) in the three styles and the baselines; PPO vs GRPO over the whole
    # bench is measured outside the demo (BENCHMARKS.md) — it would double the demo's longest stage.
    for agent, styles in ((f"{run}#grpo", STYLES), ("lane-keep", None), ("constant", None), ("random", None)):
        label = agent.replace(f"{run}#", "crisp-drive/") if "#" in agent else agent
        summ = evaluate(agent, bench, out / "eval" / label.replace("/", "-"), styles=styles, workers=workers,
                        sim=sim, progress=progress, max_steps=max_steps)
        pair = pair or summ.get("clearance_collision_free")
        for st, block in (summ.get("styles_results") or {"-": summ}).items():
            results[f"{label} ({st})" if st != "-" else label] = {
                k: block[k] for k in ("driving_score", "success_rate", "efficiency", "comfort", "style_quantities")}
    done("evaluation")
    recs = scan_episodes(data)
    summary = {
        "dataset": {"dir": str(data), "episodes": len(recs), "steps": sum(r.length for r in recs)},
        "run": str(run), "seconds": times, "total_seconds": sum(times.values()),
        "world_model": {"steps": wm.get("steps"), "last": wm.get("last")},
        "ppo": {"updates": ppo.get("updates"), "imagined_steps_per_s": ppo.get("imagined_steps_per_s"),
                "last": ppo.get("last")},
        "grpo": {k: grpo.get(k) for k in ("updates", "rollouts_per_s", "restarts", "zero_var_groups", "last")},
        "eval": {"bench": bench.name, "seeds": eval_seeds, "routes": len(bench.routes), "results": results,
                 "clearance_collision_free": pair},
        "images": images,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    (out / "summary.md").write_text(summary_markdown(summary))
    return summary


def summary_markdown(summary: dict) -> str:
    ev = summary["eval"]
    lines = [f"# crispdrive demo — {ev['routes']} crisp-bench routes (eval seeds {ev['seeds']})", "",
             "| agent (style) | DS | SR % | efficiency | comfort | min clearance m | mean abs jerk m/s³ | mean speed m/s |",
             "|---|---|---|---|---|---|---|---|"]

    def f(x, p=1):
        return "-" if x is None else f"{x:.{p}f}"

    for name, r in ev["results"].items():
        q = r.get("style_quantities") or {}
        lines.append(f"| {name} | {f(r['driving_score'])} | {f(r['success_rate'])} | {f(r['efficiency'])} | "
                     f"{f(r['comfort'], 3)} | {f(q.get('min_clearance_m'))} | {f(q.get('mean_abs_jerk'), 2)} | "
                     f"{f(q.get('mean_speed'), 2)} |")
    pair = ev.get("clearance_collision_free")
    if pair:
        lines += ["", f"Minimum clearance, conservative minus aggressive, on the {pair['routes']} routes neither style "
                  f"collided on: median {pair['median']:+.2f} m, mean {pair['mean']:+.2f} m (conservative larger on "
                  f"{pair['conservative_larger']}, aggressive on {pair['aggressive_larger']}"
                  + (f"; sign test p = {pair['sign_p']:.2f}" if "sign_p" in pair else "") + ")."]
    lines += ["", "Stage times (s): " + ", ".join(f"{k} {v:.0f}" for k, v in summary["seconds"].items()),
              f"Total: {summary['total_seconds'] / 60:.1f} min", ""]
    return "\n".join(lines)
