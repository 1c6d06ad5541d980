"""The world-model presets: bench is the demo plus the recipe BENCHMARKS.md measured best, nothing else."""

from crispdrive.world_model.config import PRESETS


def _flat(d, pre=""):
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{pre}{k}.") if isinstance(v, dict) else {pre + k: v})
    return out


def test_bench_is_the_demo_with_the_long_vae_and_the_road_user_map():
    demo, bench = _flat(PRESETS["demo"].to_dict()), _flat(PRESETS["bench"].to_dict())
    changed = {k: (demo[k], bench[k]) for k in demo if demo[k] != bench[k]}
    assert changed == {"vae.steps": (600, 2400), "loss.alpha_agent_map": (0.0, 10.0),
                       "loss.agent_recon_weight": (0.0, 10.0)}
    assert PRESETS["bench"].needs_semantic and not PRESETS["demo"].needs_semantic  # collect --semantic for bench
