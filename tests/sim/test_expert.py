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
                {"noise_std": -1.0}, {"inattentive_prob": 2.0}, {"inattentive_steps": (0, 4)}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            ExpertConfig(**bad)


def _drive_episode(scenario: str, seed: int, cfg: ExpertConfig, steps: int = 400) -> tuple[list, list]:
    """(executed actions, clean labels, inattentive flags) and the events of one expert-driven episode."""
    env = make_env(scenario, render_cameras=False)
    try:
        env.reset(seed=seed)
        world = env.unwrapped.world
        expert = Expert(cfg)
        expert.reset(world, seed)
        rows, events = [], []
        for _ in range(steps):
            a = expert.act(world)
            rows.append((a.copy(), expert.clean_action.copy(), expert.inattentive_left > 0))
            _, _, term, trunc, info = env.step(a)
            events += [e["type"] for e in info["events"]]
            if term or trunc:
                break
        return rows, events
    finally:
        env.close()


def test_inattention_bursts_drive_into_a_parked_car_the_label_still_avoids():
    """An inattention burst holds lane and speed, blind to the parked car ahead; the expert's plan does not move
    while it lasts, the label is the attentive decision from there (it brakes as the gap closes), and the episode ends
    in the collision the expert alone never has."""
    cfg = ExpertConfig(inattentive_prob=1.0, inattentive_steps=(60, 61))
    rows, events = _drive_episode("ParkedObstacle", 0, cfg)
    assert "collision" in events
    burst = [(a, lab) for a, lab, on in rows if on]
    assert len(burst) >= 10
    assert max(abs(float(a[0])) for a, _ in burst) < 0.05  # kept the lane
    assert min(float(lab[1]) for _, lab in burst) < -0.5  # the label brakes hard before the parked car
    assert min(float(a[1]) for a, _ in burst) > -0.2
    clean, clean_events = _drive_episode("ParkedObstacle", 0, ExpertConfig())
    assert "collision" not in clean_events and not any(on for _, _, on in clean)


def test_inattention_starts_only_with_something_ahead():
    """No road user within range ahead, no burst (and no random number drawn: the episode is bit for bit the one
    without inattention)."""
    plain, _ = _drive_episode("HighwayExit", 0, ExpertConfig(noise_std=0.05), steps=60)
    rows, _ = _drive_episode("HighwayExit", 0, ExpertConfig(noise_std=0.05, inattentive_prob=1.0), steps=60)
    first = next((k for k, (_, _, on) in enumerate(rows) if on), len(rows))
    for (a, _, _), (b, _, _) in zip(plain[:first], rows[:first]):
        np.testing.assert_array_equal(a, b)


def test_surge_bursts_close_on_the_car_ahead_the_label_does_not():
    """A surge burst holds the executed pedal at +surge_level while a road user is close ahead; the label stays the
    expert's decision (it does not accelerate into the car), the gap closes faster than the attentive expert's, and
    with surge_prob = 0 nothing changes (no number drawn)."""
    def drive(cfg, steps=120):
        env = make_env("HardBrake", render_cameras=False)
        try:
            env.reset(seed=0)
            world = env.unwrapped.world
            expert = Expert(cfg)
            expert.reset(world, 0)
            rows = []
            for _ in range(steps):
                a = expert.act(world)
                rows.append((a.copy(), expert.clean_action.copy(), expert.surge_left > 0 or a[1] == cfg.surge_level,
                             expert.lead_gap))
                _, _, term, trunc, _ = env.step(a)
                if term or trunc:
                    break
            return rows
        finally:
            env.close()

    cfg = ExpertConfig(surge_prob=1.0, surge_steps=(20, 21))
    rows = drive(cfg)
    burst = [r for r in rows if r[2]]
    assert len(burst) >= 10
    assert all(float(a[1]) == pytest.approx(cfg.surge_level) for a, _, _, _ in burst)
    assert min(float(lab[1]) for _, lab, _, _ in burst) < float(cfg.surge_level) - 0.3  # the label brakes/eases
    assert all(g is not None and g < 20.0 for *_, g in burst[:1])  # it started with a road user close ahead
    plain = drive(ExpertConfig())
    zero = drive(ExpertConfig(surge_prob=0.0))
    for (a, *_), (b, *_) in zip(plain, zero):
        np.testing.assert_array_equal(a, b)
    gaps = lambda rs: [g for *_, g in rs if g is not None]  # noqa: E731
    assert min(gaps(rows)) < min(gaps(plain))
    with pytest.raises(ValueError, match="surge_prob"):
        ExpertConfig(surge_prob=1.5)
