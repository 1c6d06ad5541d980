"""The expert's driving styles: s = 0.5 is the expert unchanged; towards 0 it drives slower with longer gaps,
towards 1 faster and closer; bad styles are refused where they are given."""

from __future__ import annotations

import math
from dataclasses import fields

import numpy as np
import pytest

from crispdrive.eval.agents import ExpertAgent
from crispdrive.sim import make_env
from crispdrive.sim.expert import (AGGRESSIVE_DRIVING, CONSERVATIVE_DRIVING, MODERATE_DRIVING, Expert, ExpertConfig,
                                   driving_style)


def test_style_anchors_and_interpolation():
    assert driving_style(None) == MODERATE_DRIVING == driving_style(0.5)
    assert driving_style(0.0) == CONSERVATIVE_DRIVING and driving_style(1.0) == AGGRESSIVE_DRIVING
    mid = driving_style(0.25)
    for f in fields(mid):
        lo, hi = getattr(CONSERVATIVE_DRIVING, f.name), getattr(MODERATE_DRIVING, f.name)
        assert math.isclose(getattr(mid, f.name), 0.5 * (lo + hi))
    grid = [driving_style(s) for s in np.linspace(0, 1, 11)]
    for a, b in zip(grid, grid[1:]):  # monotone: faster, harder, closer, narrower towards aggressive
        assert a.speed_factor < b.speed_factor and a.accel < b.accel and a.lat_accel < b.lat_accel
        assert a.time_gap > b.time_gap and a.min_gap > b.min_gap and a.margin_extra > b.margin_extra


@pytest.mark.parametrize("bad", [-0.1, 1.5, float("nan"), float("inf"), "fast", True])
def test_bad_styles_are_refused(bad):
    with pytest.raises(ValueError, match="expert style"):
        driving_style(bad)
    with pytest.raises(ValueError, match="expert style"):
        ExpertConfig(style=bad)


def _drive(style, scenario="CutIn", seed=3, steps=120):
    env = make_env(scenario, render_cameras=False)
    try:
        env.reset(seed=seed)
        world = env.unwrapped.world
        expert = Expert(ExpertConfig(style=style))
        expert.reset(world, seed)
        speeds, actions = [], []
        for _ in range(steps):
            a = expert.act(world)
            actions.append(a)
            _, _, terminated, truncated, _ = env.step(a)
            speeds.append(world.ego.speed)
            if terminated or truncated:
                break
        return np.array(speeds), np.array(actions)
    finally:
        env.close()


def test_moderate_is_the_unchanged_expert_and_styles_order_the_speed():
    v_none, a_none = _drive(None)
    v_mid, a_mid = _drive(0.5)
    np.testing.assert_array_equal(a_none, a_mid)  # bit for bit: data collected before the styles stays valid
    v_con, _ = _drive(0.0)
    v_agg, _ = _drive(1.0)
    assert v_con.mean() < v_none.mean() - 1.0 < v_agg.mean() - 2.0  # 10.6 / 12.9 / 15.2 m/s when written


def test_expert_agent_drives_in_the_style_it_is_set_up_with():
    agent = ExpertAgent()
    agent.setup(0.0)
    assert agent.expert.style == CONSERVATIVE_DRIVING
    agent.setup(None)
    assert agent.expert.style == MODERATE_DRIVING


def test_brake_bursts_hold_the_executed_pedal_and_keep_the_clean_label():
    """Collection's brake bursts: the executed pedal is held at -brake_level for a burst, the label (`clean_action`)
    stays the expert's own decision — after a burst that slowed the car it is the expert pulling away."""
    env = make_env("HighwayMerge", render_cameras=False)
    try:
        env.reset(seed=1)
        world = env.unwrapped.world
        expert = Expert(ExpertConfig(brake_prob=0.05, brake_steps=(10, 11), brake_level=0.8))
        expert.reset(world, 1)
        held, labels_after = 0, []
        for _ in range(150):
            a = expert.act(world)
            if a[1] == -0.8:
                held += 1
                assert expert.clean_action[1] != -0.8
            elif held:
                labels_after.append(float(expert.clean_action[1]))
            env.step(a)
        assert held >= 10 and max(labels_after) > 0.2
    finally:
        env.close()


def test_no_brake_burst_without_brake_prob_and_bad_settings_are_refused():
    assert ExpertConfig().brake_prob == 0.0
    for bad in ({"brake_prob": 1.5}, {"brake_level": -0.1}, {"brake_steps": (5, 5)}, {"perturb_prob": -0.2},
                {"noise_std": -1.0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            ExpertConfig(**bad)
