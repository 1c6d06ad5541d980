"""`crispdrive config RUN`: the resolved configs of a run's stages, the run's overrides against a preset."""

from __future__ import annotations

import json

from crispdrive.cli.main import main
from crispdrive.policy.config import get_preset as policy_preset
from crispdrive.world_model.config import get_preset as wm_preset


def _run(tmp_path):
    run = tmp_path / "run"
    for stage, cfg in (("world_model", wm_preset("demo").override(alpha_agent_map=10.0, vae_n_down=2)),
                       ("policy", policy_preset("demo").override(seed=3))):
        (run / stage).mkdir(parents=True)
        (run / stage / "config.json").write_text(json.dumps(cfg.to_dict(), indent=1))
    return run


def test_config_prints_every_stage_and_the_overrides_against_a_preset(tmp_path, capsys):
    run = _run(tmp_path)
    assert main(["config", str(run)]) == 0
    out = capsys.readouterr().out
    assert "world_model.loss.alpha_agent_map = 10.0" in out and "policy.seed = 3" in out
    assert "world_model.vae.steps = 600" in out and "policy.bc.coef = 1.0" in out  # the sections, dotted
    assert "world_model.image_size = 64" in out  # every field, not only the changed ones
    assert main(["config", str(run), "--diff", "demo"]) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if not ln.startswith("#")]
    assert sorted(lines) == ["policy.seed = 3", "world_model.loss.alpha_agent_map = 10.0", "world_model.vae.n_down = 2"]
    assert main(["config", str(run), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["world_model"]["vae"]["n_down"] == 2
    # a run stored flat (before the sections) prints in sections too
    flat = wm_preset("demo").override(vae_n_down=2).flat()
    (run / "world_model" / "config.json").write_text(json.dumps(flat))
    assert main(["config", str(run), "--diff", "demo"]) == 0
    assert "world_model.vae.n_down = 2" in capsys.readouterr().out


def test_config_refuses_what_is_not_a_run(tmp_path, capsys):
    assert main(["config", str(tmp_path / "missing")]) == 2
    assert "no such run directory" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["config", str(tmp_path / "empty")]) == 2
    assert "no stage config found" in capsys.readouterr().err
    run = _run(tmp_path)
    assert main(["config", str(run), "--diff", "huge"]) == 2
    assert "--diff 'huge'" in capsys.readouterr().err
    (run / "policy" / "config.json").write_text("{not json")
    assert main(["config", str(run)]) == 2
    assert "not a readable config" in capsys.readouterr().err
