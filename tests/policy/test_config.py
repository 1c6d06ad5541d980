"""The policy presets: bench is the demo plus the readout penalty in imagination, nothing else."""

from crispdrive.policy.config import PRESETS


def test_bench_is_the_demo_with_the_readout_penalty():
    demo, bench = PRESETS["demo"].to_dict(), PRESETS["bench"].to_dict()
    assert bench["ppo"].pop("lead_penalty") == 4.0 and demo["ppo"].pop("lead_penalty") == 0.0
    assert bench == demo
