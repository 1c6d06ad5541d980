"""`crispdrive import-bench2drive` on a synthetic clip in Bench2Drive's layout, then a debug world model on it."""

from __future__ import annotations

import json

from crispdrive.cli.main import main
from tests.data.b2d_synthetic import write_clip


def test_an_imported_clip_trains_a_debug_world_model(tmp_path, capsys):
    src = tmp_path / "b2d"
    write_clip(src, frames=12, size=(160, 90))
    write_clip(src, frames=8, size=(160, 90), name="HardBreakRoute_Town01_Route7_Weather1")
    data = tmp_path / "ds"
    assert main(["import-bench2drive", str(src), "--out", str(data), "--image-size", "32", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "imported 2 Bench2Drive clips (20 frames at 10 Hz, 32x32)" in out
    run = tmp_path / "run"
    assert main(["train-world-model", "--data", str(data), "--preset", "debug", "--run", str(run), "--device", "cpu",
                 "--quiet", "--set", "steps=4", "--set", "vae_steps=4"]) == 0
    assert "trained to step 4" in capsys.readouterr().out
    wm = run / "world_model"
    assert json.loads((wm / "ckpt" / "latest.json").read_text())["stem"] and len(list(wm.glob("latents/ep-*.zip"))) == 2
    assert (wm / "images" / "rollout.png").is_file()
    # a rerun skips what is there
    assert main(["import-bench2drive", str(src), "--out", str(data), "--image-size", "32", "--quiet"]) == 0
    assert "imported 0 Bench2Drive clips (0 frames at 10 Hz, 32x32)" in capsys.readouterr().out
    assert main(["import-bench2drive", str(tmp_path / "nope"), "--out", str(data), "--quiet"]) == 2
    assert "no such directory" in capsys.readouterr().err
    assert main(["import-bench2drive", str(src), "--out", str(tmp_path / "x"), "--image-size", "33", "--quiet"]) == 2
    assert "--image-size 33" in capsys.readouterr().err
