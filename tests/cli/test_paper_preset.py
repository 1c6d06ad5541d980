"""The `paper` preset runs every stage end to end from the command line: collect → train-world-model (the pixel
path: VAE pretraining, then the dynamics trained jointly with it) → train-policy (PPO from start states encoded with
the fine-tuned VAE, the policy reading h = [e~; c]) → finetune (GRPO) → evaluate — on the CPU, with `--set`
shortening each stage to a few steps and small batches. Every network keeps the paper preset's sizes."""

from __future__ import annotations

import json

from crispdrive.cli.main import main
from crispdrive.policy.config import get_preset as policy_preset
from crispdrive.world_model.config import get_preset as wm_preset


def _sets(*pairs: str) -> list[str]:
    return [x for p in pairs for x in ("--set", p)]


def test_every_stage_runs_on_the_paper_preset(tmp_path, capsys):
    data, run, ev = tmp_path / "ds", tmp_path / "run", tmp_path / "eval"
    size = wm_preset("paper").image_size
    assert main(["collect", "--scenarios", "HardBrake", "--episodes", "1", "--out", str(data), "--image-size",
                 str(size), "--max-steps", "60", "--quiet"]) == 0
    assert main(["train-world-model", "--data", str(data), "--preset", "paper", "--run", str(run), "--device", "cpu",
                 "--quiet", *_sets("steps=2", "vae.steps=1", "vae_batch=6", "seq_len=8", "batch_size=2")]) == 0
    assert "prior/recon" in capsys.readouterr().out  # the paper's L_w has no posterior recon term to print
    wm = run / "world_model"
    stored = json.loads((wm / "config.json").read_text())
    assert stored["recon_target"] == "pixels" and stored["encoder"]["d_v"] == wm_preset("paper").encoder.d_v
    assert stored["loss"]["free_nats"] == 0 and stored["loss"]["posterior_head_weight"] == 0
    assert stored["vae"]["steps"] == 1 and stored["vae"]["batch"] == 6  # a section key and a flat name
    assert not (wm / "latents").exists()  # no latent cache: the pixel path trains on the frames

    assert main(["train-policy", "--run", str(run), "--preset", "paper", "--device", "cpu", "--quiet",
                 *_sets("updates=1", "batch=16")]) == 0
    pol = json.loads((run / "policy" / "config.json").read_text())
    assert pol["policy_input"] == "e_tilde" and pol["bc"]["coef"] == 0 and pol["hidden"] == policy_preset("paper").hidden
    assert json.loads((run / "policy" / "metrics.json").read_text())["updates"] == 1
    assert any(p.name.startswith("latents-step-") for p in wm.iterdir())  # start states via the fine-tuned VAE

    assert main(["finetune", "--run", str(run), "--preset", "paper", "--workers", "1", "--quiet",
                 *_sets("grpo_updates=1", "groups_per_update=1", "group_size=2", "grpo_max_steps=8")]) == 0
    assert json.loads((run / "grpo" / "metrics.json").read_text())["updates"] == 1

    assert main(["evaluate", "--agent", str(run), "--out", str(ev), "--seeds", "1000000", "--max-steps", "8",
                 "--scenarios", "HardBrake", "--quiet"]) == 0
    summary = json.loads((ev / "summary.json").read_text())
    assert summary["num_routes"] == 1 and 0 <= summary["driving_score"] <= 100
    assert "1 routes" in capsys.readouterr().out
