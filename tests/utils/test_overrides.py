"""One typed `--set KEY=VALUE` parser for every stage's config (crispdrive.utils.overrides), and the commands that use
it refusing a bad pair before any work starts."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest

from crispdrive.cli.main import main
from crispdrive.experiments.config import ExperimentConfig
from crispdrive.policy.config import PolicyConfig
from crispdrive.utils.overrides import cast_value, parse_overrides
from crispdrive.world_model.config import WorldModelConfig


@dataclass(frozen=True)
class _Cfg:
    steps: int = 10
    lr: float = 1e-3
    on: bool = True
    name: str = "x"
    cap: int | None = None
    seeds: tuple[int, ...] = (0,)
    pair: tuple[float, float] = (0.0, 1.0)
    extra: dict = field(default_factory=lambda: {"keep": 1})


def test_values_are_cast_to_their_fields_types():
    got = parse_overrides(["steps=2e3", "lr=1e-4", "on=false", "name=12", "cap=none", "seeds=0,1, 2",
                           "pair=0.5,2", "extra.depth=3", "extra.kind=gru"], _Cfg())
    assert got == {"steps": 2000, "lr": 1e-4, "on": False, "name": "12", "cap": None, "seeds": (0, 1, 2),
                   "pair": (0.5, 2.0), "extra": {"keep": 1, "depth": 3, "kind": "gru"}}
    assert type(got["steps"]) is int and type(got["lr"]) is float
    assert parse_overrides(["cap=7", "steps=1_000", "steps=5"], _Cfg) == {"cap": 7, "steps": 5}  # the later wins
    assert parse_overrides(None, _Cfg) == {}
    assert cast_value("yes", bool) is True and cast_value("0", bool) is False


@pytest.mark.parametrize("item,match", [
    ("steps", "expected KEY=VALUE"),
    ("stepz=1", "unknown option 'stepz'; known: cap, extra, lr"),
    ("steps=abc", "steps takes an int .*got 'abc'"),
    ("steps=1.5", "steps takes an int"),
    ("steps=inf", "steps takes an int"),
    ("lr=fast", "lr takes a float"),
    ("on=maybe", "expected true or false"),
    ("cap=lots", "cap takes"),
    ("seeds=0,x", "seeds takes"),
    ("pair=1,2,3", "expected 2 comma-separated values"),
    ("steps.sub=1", "steps is an int, not a section"),
])
def test_a_bad_pair_is_named_with_what_is_allowed(item, match):
    with pytest.raises(ValueError, match=match):
        parse_overrides([item], _Cfg)
    with pytest.raises(TypeError, match="not a dataclass"):
        parse_overrides(["a=1"], dict)


def test_every_stage_config_is_typed_by_it():
    wm = parse_overrides(["steps=50", "use_measurements=false", "temporal=gru", "alpha_agent_map=10"],
                         WorldModelConfig)
    assert wm == {"steps": 50, "encoder.measurements": False, "temporal.kind": "gru", "loss.alpha_agent_map": 10.0}
    got = WorldModelConfig().override(**wm)
    assert got.steps == 50 and got.encoder.measurements is False and got.temporal.kind == "gru"
    # the sections' own keys, cast by the section field's type; a section alone or an unknown field is refused
    assert parse_overrides(["vae.steps=2e3", "rssm.min_std=0.2"], WorldModelConfig) == {"vae.steps": 2000,
                                                                                        "rssm.min_std": 0.2}
    with pytest.raises(ValueError, match=r"vae is a section; set its fields as vae.FIELD=VALUE \(base_ch, "):
        parse_overrides(["vae=1"], WorldModelConfig)
    with pytest.raises(ValueError, match=r"unknown option vae.stepz; the vae section has: vae.base_ch, "):
        parse_overrides(["vae.stepz=1"], WorldModelConfig)
    with pytest.raises(ValueError, match=r"vae.steps takes an int"):
        parse_overrides(["vae_steps=many"], WorldModelConfig)
    with pytest.raises(ValueError, match=r"unknown option 'warp'; known: architecture, .*vae.steps, "):
        parse_overrides(["warp=1"], WorldModelConfig)
    assert parse_overrides(["ppo.lr=1e-4", "bc_coef=2", "grpo.group_size=3"], PolicyConfig) == {
        "ppo.lr": 1e-4, "bc.coef": 2.0, "grpo.group_size": 3}
    assert parse_overrides(["seed=3"], PolicyConfig) == {"seed": 3}
    exp = parse_overrides(["seeds=0,1,2", "eval_scenarios=HardBrake,CutIn", "wm.steps=5"], ExperimentConfig())
    assert exp == {"seeds": (0, 1, 2), "eval_scenarios": ("HardBrake", "CutIn"), "wm": {"steps": 5}}
    # sections typed by the stage config they configure
    sections = {"wm": WorldModelConfig, "policy": PolicyConfig}
    typed = parse_overrides(["policy.updates=1e2", "wm.use_measurements=false", "seeds=9007199254740993"],
                            ExperimentConfig(), sections=sections)
    assert typed == {"policy": {"updates": 100}, "wm": {"use_measurements": False}, "seeds": (9007199254740993,)}
    assert type(typed["policy"]["updates"]) is int
    with pytest.raises(ValueError, match=r"'wm.stepz=1': in section wm: unknown option 'stepz'"):
        parse_overrides(["wm.stepz=1"], ExperimentConfig(), sections=sections)
    with pytest.raises(ValueError, match=r"'policy.updates=1.5': in section policy: ppo.updates takes an int"):
        parse_overrides(["policy.updates=1.5"], ExperimentConfig(), sections=sections)
    with pytest.raises(ValueError, match="wm is a section; set its entries as wm.KEY=VALUE"):
        parse_overrides(["wm=abc"], ExperimentConfig())
    with pytest.raises(ValueError, match="seed takes an int"):
        parse_overrides(["seed=one"], PolicyConfig)


def test_commands_refuse_a_bad_pair_before_any_work(tmp_path, capsys):
    data = tmp_path / "data"
    data.mkdir()
    run = tmp_path / "run"
    assert main(["train-world-model", "--data", str(data), "--run", str(run), "--preset", "debug",
                 "--set", "steps=many"]) == 2
    assert "--set 'steps=many': steps takes an int" in capsys.readouterr().err
    assert not run.exists()  # nothing written
    # the case: lr=abc once failed with a traceback after the VAE had trained; now before any work
    assert main(["train-world-model", "--data", str(data), "--run", str(run), "--preset", "debug",
                 "--set", "lr=abc"]) == 2
    assert "--set 'lr=abc': lr takes a float" in capsys.readouterr().err
    assert not run.exists()
    assert main(["demo", "--out", str(tmp_path / "demo"), "--preset", "debug", "--set-wm", "stepz=1"]) == 2
    assert "--set-wm 'stepz=1': unknown option 'stepz'" in capsys.readouterr().err
    assert not (tmp_path / "demo").exists()
    assert main(["experiment", "table3", "--out", str(tmp_path / "exp"), "--preset", "debug",
                 "--set-policy", "seed=x"]) == 2
    assert "--set-policy 'seed=x': seed takes an int" in capsys.readouterr().err

