"""Every script in benchmarks/ runs at a tiny size and gives figures of the right form, so none can rot unseen.

Each test calls the script's main(argv) in this process (loaded by path: benchmarks/ is no package) on the tiny
inputs of conftest.py and checks what it returns and writes. The figures are never compared with a speed: only that
they exist, are finite and lie in their range.
"""

from __future__ import annotations

import json
import math

import pytest
import torch

from .conftest import SCENARIOS, load_script


def finite_positive(*xs) -> bool:
    return all(isinstance(x, (int, float)) and math.isfinite(x) and x > 0 for x in xs)


def test_bench_data(tmp_path):
    out_json = tmp_path / "data.json"
    res = load_script("bench_data").main(
        ["--episodes", "2", "--steps", "24", "--cams", "2", "--hw", "16", "--seq-len", "8", "--batch", "2",
         "--reads", "4", "--levels", "1,6", "--workers", "0", "--json", str(out_json)])
    assert sorted(res["levels"]) == [1, 6]
    for lv in res["levels"].values():
        assert finite_positive(lv["bytes_per_step"], lv["write_steps_per_s"], lv["cold_windows_per_s"])
        assert lv["ratio"] > 1  # deflate does compress rendered frames
        assert lv["image_bytes_per_step"] + lv["semantic_bytes_per_step"] < lv["bytes_per_step"]
    for reads in (res["reads_all_keys"], res["reads_some_keys"]):
        rates = {k: v for k, v in reads.items() if not k.startswith("_")}
        assert len(rates) == 5 and finite_positive(*rates.values())
        assert 0 <= reads["_warm_hit_rate"] <= 1
    assert json.loads(out_json.read_text())["read_level"] == res["read_level"] == 6


def test_bench_env(tmp_path):
    out_json = tmp_path / "env.json"
    res = load_script("bench_env").main(["--steps", "6", "--extra-vehicles", "3", "--vector-workers", "1",
                                         "--disk-episodes", "1", "--disk-max-steps", "5", "--json", str(out_json)])
    assert {"single_64", "single_64_junction", "single_128", "vector_1", "disk"} <= set(res)
    for k, steps in (("single_64", 6), ("single_64_junction", 6), ("single_128", 3)):
        r = res[k]
        assert r["steps"] == steps and finite_positive(r["env_steps_per_s"], r["render_ms_per_step"])
        assert 0 < r["render_share"] < 1 and r["render_share"] + r["sim_share"] == pytest.approx(1)
    assert res["single_64"]["mean_background_vehicles"] >= 1  # the 3 added vehicles (some may be culled)
    assert finite_positive(res["vector_1"]["total_steps_per_s"])
    assert res["disk"]["episodes"] == 1 and 1 <= res["disk"]["steps"] <= 6 and res["disk"]["bytes_per_step"] > 100
    assert json.loads(out_json.read_text())["single_128"]["image_size"] == 128


def test_bench_eval(tmp_path):
    out_json = tmp_path / "eval.json"
    res = load_script("bench_eval").main(["--scenarios", "HardBrake", "--workers", "1", "--max-steps", "10",
                                          "--json", str(out_json)])
    assert list(res) == [1]
    assert res[1]["routes"] == 1 and finite_positive(res[1]["routes_per_minute"], res[1]["seconds"])
    assert 0 <= res[1]["driving_score"] <= 100
    assert json.loads(out_json.read_text())["1"]["routes"] == 1


def test_bench_policy(policy_run, tmp_path):
    out_json = tmp_path / "policy.json"
    res = load_script("bench_policy").main(
        ["--preset", "debug", "--batches", "16", "--updates", "1", "--latency-reps", "2", "--run", str(policy_run),
         "--grpo-workers", "1", "--grpo-groups", "1", "--grpo-group-size", "2", "--grpo-max-steps", "5",
         "--json", str(out_json)])
    (im,) = res["imagination"]
    assert im["batch"] == 16 and im["horizon"] == 6
    assert finite_positive(im["imagined_steps_per_s_rollout"], im["imagined_steps_per_s_total"])
    assert im["imagined_steps_per_s_total"] < im["imagined_steps_per_s_rollout"]  # the update costs time
    lat = res["latency"]
    assert finite_positive(lat["median_ms"]) and lat["p90_ms"] >= lat["median_ms"] and lat["context"] == 4
    (g,) = res["grpo"]
    assert g["workers"] == 1 and g["rollouts"] == 2 and 2 <= g["control_steps"] <= 10
    assert finite_positive(g["rollouts_per_s"], g["control_steps_per_s"])
    assert json.loads(out_json.read_text())["preset"] == "debug"


def test_bench_render(tmp_path):
    from crispdrive.sim.render_gl import create_context

    try:
        create_context().release()
    except RuntimeError as e:  # as tests/sim/test_render.py: no EGL here
        pytest.skip(f"OpenGL/EGL unavailable: {e}")
    out_json = tmp_path / "render.json"
    res = load_script("bench_render").main(["--seconds", "0.05", "--sizes", "16", "--bev-reps", "1",
                                            "--json", str(out_json)])
    assert [(c["size"], c["semantic"]) for c in res["cameras"]] == [(16, False), (16, True)]
    assert all(finite_positive(c["frames_per_s"]) for c in res["cameras"])
    assert finite_positive(res["bev_256_ms"]) and res["triangles"] > 100 and res["boxes"] == 15
    assert json.loads(out_json.read_text())["cameras"][0]["size"] == 16


def test_bench_vae(tmp_path):
    out_json = tmp_path / "vae.json"
    res = load_script("bench_vae").main(
        ["--base-ch", "4", "--repeats", "1", "--sizes", "16", "--batch", "6", "--encode-batch", "6",
         "--e2e-episodes", "1", "--e2e-steps", "12", "--e2e-train-steps", "1", "--json", str(out_json)])
    (run,) = res["runs"]
    (sz,) = run["sizes"]
    assert sz["size"] == 16 and finite_positive(sz["train_images_per_s"], sz["encode_images_per_s"])
    (e2e,) = run["e2e"]
    assert finite_positive(e2e["pretrain_images_per_s"], e2e["cache_steps_per_s"], e2e["cache_kib_per_step"],
                           *e2e["losses"])
    assert json.loads(out_json.read_text())["batch"] == 6


def test_bench_wm_memory(tmp_path):
    out_json = tmp_path / "mem.json"
    res = load_script("bench_wm_memory").main(
        ["--preset", "debug", "--episodes", "1", "--factor", "2", "--length", "12", "--train-steps", "1",
         "--threads", "1", "--dir", str(tmp_path / "caches"), "--json", str(out_json)])
    small, large = res["runs"]
    assert (small["cache_episodes"], large["cache_episodes"]) == (1, 2) and small["steps"] == large["steps"] == 1
    assert large["windows"] > small["windows"] > 0
    for r in (small, large):
        assert r["peak_rss_mib"] >= r["floor_rss_mib"] > 50  # a torch process, measured by the parent
        assert 0 < r["chunk_cache_mib"] <= r["chunk_cache_limit_mib"]
    assert 1.5 < res["disk_ratio"] < 2.5 and finite_positive(res["peak_rss_ratio"])
    assert json.loads(out_json.read_text())["preset"] == "debug"


def test_bench_world_model(tmp_path):
    out_json = tmp_path / "wm.json"
    mod = load_script("bench_world_model")
    res = mod.main(["--train-presets", "debug", "--imagine-presets", "debug", "--steps", "1", "--warmup", "0",
                    "--imagine-batches", "1,4", "--reps", "1", "--reps-large", "1", "--json", str(out_json)])
    assert [r["model"] for r in res["train"]] == ["two-branch", "single-branch"]
    for r in res["train"]:
        assert r["batch"] == 4 and r["seq_len"] == 8 and finite_positive(r["sequence_steps_per_s"], r["params_M"])
        assert r["sequence_steps_per_s"] == pytest.approx(4 * 8 / r["s_per_update"])
    got = [(r["batch"], r["model"], r["temporal"]) for r in res["imagine"]]
    assert got == [(b, m, t) for b in (1, 4) for m, t in (("two-branch", "none"), ("two-branch", "gated_xattn"),
                                                          ("single-branch", "-"))]
    for r in res["imagine"]:
        assert r["tau"] == 6 and r["ms_per_step"] > 0 and r["ms_per_step"] == pytest.approx(r["ms_per_rollout"] / 6)
    assert "| debug | two-branch | 4 × 8 |" in mod.markdown(res)
    assert len(json.loads(out_json.read_text())["imagine"]) == 6


def test_bench_imagination(tmp_path):
    out_json = tmp_path / "imagination.json"
    mod = load_script("bench_imagination")
    res = mod.main(["--preset", "debug", "--batch", "4", "--reps", "1", "--json", str(out_json)])
    assert [r["batch"] for r in res["ppo"]] == [1, 4] and [r["batch"] for r in res["wm_step"]] == [1, 4]
    for r in res["ppo"]:
        assert finite_positive(r["steps_per_s"], r["reference_steps_per_s"], r["no_temporal_steps_per_s"])
        assert r["max_abs_diff"] < 1e-4  # the faster path computes the reference's numbers
        assert r["speedup"] == pytest.approx(r["steps_per_s"] / r["reference_steps_per_s"])
        low, high = r["temporal_share_paired_quartiles"]
        assert math.isfinite(r["temporal_share_paired"]) and low <= r["temporal_share_paired"] <= high
    for r in res["wm_step"]:
        assert sorted(r["variants"]) == ["gated_xattn", "none"]
        assert all(finite_positive(*v.values()) for v in r["variants"].values())
        assert math.isfinite(r["temporal_share"]) and math.isfinite(r["reference_temporal_share"])
    roof = res["roofline"]
    assert finite_positive(roof["flops_per_step"], roof["matmul_flops_per_s"], roof["bound_steps_per_s"])
    assert roof["bound_steps_per_s"] == pytest.approx(roof["matmul_flops_per_s"] / roof["flops_per_step"])
    assert 0 < roof["temporal_flop_share"] < 1  # gated cross-attention adds arithmetic, less than the rest
    assert "imagined steps/s" in mod.markdown(res) and json.loads(out_json.read_text())["preset"] == "debug"


def _git_checkout() -> bool:
    import subprocess

    from .conftest import BENCHMARKS

    try:
        return subprocess.run(["git", "-C", str(BENCHMARKS.parent), "rev-parse", "--verify", "HEAD"],
                              capture_output=True).returncode == 0
    except OSError:
        return False


@pytest.mark.skipif(not _git_checkout(), reason="not a git checkout: against_commit compares commits of one")
def test_against_commit_measures_both_trees(tmp_path):
    out_json = tmp_path / "against.json"
    res = load_script("against_commit").main(
        ["--commit", "HEAD", "--what", "train,imagine", "--preset", "debug", "--rounds", "1", "--train-updates", "1",
         "--batch", "4", "--profile", "--json", str(out_json)])
    for w in ("train", "imagine"):
        r = res["results"][w]
        assert finite_positive(*r["commit"], *r["checkout"], r["ratio"]) and len(r["round_ratios"]) == 1
    assert finite_positive(res["results"]["train"]["cpu_ratio"])
    for side in ("commit", "checkout"):
        parts, top = res["profile"][side]
        assert finite_positive(parts["encoder"], parts["PPO rollout"]) and len(top) == 5
    assert json.loads(out_json.read_text())["commit"] == res["commit"] and len(res["commit"]) == 40


@pytest.mark.skipif(not _git_checkout(), reason="not a git checkout: against_commit compares commits of one")
def test_against_commit_refuses_a_bad_commit_by_name(capsys):
    mod = load_script("against_commit")
    with pytest.raises(SystemExit, match="no-such-ref"):
        mod.main(["--commit", "no-such-ref", "--what", "train"])
    with pytest.raises(SystemExit) as exit_:
        mod.main(["--commit", "HEAD", "--what", "fly"])
    assert exit_.value.code == 2 and "--what" in capsys.readouterr().err


def test_policy_seeds_on_evaluate_output(eval_dirs, tmp_path, capsys):
    """On real `crispdrive evaluate` directories (tests/eval/test_seeds.py checks the figures on hand-made ones)."""
    from crispdrive.eval.seeds import CHECKS

    out_json = tmp_path / "seeds.json"
    g, p, b = (str(eval_dirs[k]) for k in ("grpo", "ppo", "baseline"))
    summary = load_script("policy_seeds").main(["--grpo", g, g, "--ppo", p, p, "--baseline", b,
                                                "--json", str(out_json)])
    assert [r["seed"] for r in summary["rows"]] == [0, 1]
    assert set(summary["grpo_driving_score"]) == {"conservative", "moderate", "aggressive"}
    for d in summary["grpo_driving_score"].values():
        assert d["n"] == 2 and 0 <= d["mean"] <= 100 and d["sd"] == 0  # the same directory twice
    assert 0 <= summary["ppo_driving_score"]["mean"] <= 100
    assert set(summary["checks_passed"]) == set(CHECKS)
    assert all(c["of"] == 2 for c in summary["checks_passed"].values())
    assert "| 0 |" in capsys.readouterr().out
    assert json.loads(out_json.read_text())["seeds"] == [0, 1]


def test_prefix_length(wm_run, tmp_path):
    """e~ over the agent's prefix against the training window's."""
    out_json = tmp_path / "p.json"
    out = load_script("prefix_length").main(["--wm", str(wm_run / "world_model"), "--context", "2",
                                             "--json", str(out_json)])
    assert out["steps"] > 0 and 0 <= out["e_tilde_rel_diff"]["median"] <= out["e_tilde_rel_diff"]["p95"]
    for k in ("features_rel_diff", "reward_abs_diff", "continuation_abs_diff"):
        assert 0 <= out[k]["median"] <= out[k]["p95"] < math.inf
    assert out["continuation_abs_diff"]["p95"] <= 1
    assert json.loads(out_json.read_text())["context"] == 2


def test_probe_world_model(wm_run, heldout, tmp_path):
    out_json = tmp_path / "probe.json"
    out = load_script("probe_world_model").main(["--wm", str(wm_run / "world_model"), "--heldout", str(heldout),
                                                 "--mlp-steps", "20", "--json", str(out_json)])
    assert out["train_steps"] > 0 and out["test_steps"] > 0 and 0 <= out["lead_present_frac"] <= 1
    assert list(out["probes"]) == ["measurements", "world-model features", "encoder output v", "VAE latents"]
    assert out["probes"]["measurements"]["dims"] == 9 and out["probes"]["VAE latents"]["dims"] == 6 * 4 * 4 * 4
    for p in out["probes"].values():
        assert p["ridge_lambda"] > 0
        for k in ("ridge_lead", "ridge_nearest", "mlp_lead", "mlp_nearest"):
            assert math.isfinite(p[k]) and p[k] <= 1  # R² on held-out steps
    assert json.loads(out_json.read_text())["test_steps"] == out["test_steps"]


def test_readout_along_routes(wm_run, tmp_path):
    out_json = tmp_path / "readout.json"
    out = load_script("readout_along_routes").main(["--run", str(wm_run), "--scenarios", "HardBrake",
                                                    "--seeds", "1000000", "--max-steps", "8", "--json", str(out_json)])
    (row,) = out["rows"]
    assert (row["scenario"], row["seed"]) == ("HardBrake", 1000000)
    assert 1 <= row["steps"] <= 8 and 0 <= row["near_steps"] <= row["steps"]
    if row["near_steps"]:
        assert 0 <= row["seen"] <= 1 and 0 <= row["mae_m"] <= 40
    assert out["summary"]["routes"] == int(row["near_steps"] > 0)
    assert json.loads(out_json.read_text())["rows"][0]["scenario"] == "HardBrake"


def test_style_calibration(wm_root, tmp_path):
    from crispdrive.data.format import scan_episodes
    from crispdrive.core.reward import TERM_NAMES

    out_json = tmp_path / "style.json"
    out = load_script("style_calibration").main([str(wm_root / "ds"), "--json", str(out_json)])
    assert out["steps"] == sum(r.length for r in scan_episodes(wm_root / "ds")) and 0 < out["moving"] <= out["steps"]
    for name in ("current", "legacy"):
        rows = out[name]["rows"]
        assert [r["s"] for r in rows] == [0.0, 0.25, 0.5, 0.75, 1.0]
        assert all(math.isfinite(r["margin"]) and all(math.isfinite(r[k]) for k in TERM_NAMES) for r in rows)
    assert json.loads(out_json.read_text())["steps"] == out["steps"]


def test_terminal_heads(wm_run, tmp_path):
    out_json = tmp_path / "terminal.json"
    out = load_script("terminal_heads").main(["--run", str(wm_run), "--window", "6", "--json", str(out_json)])
    # the ParkedObstacle episode of the fixture ends in a collision; the HardBrake one does not
    assert [r["episode"].split("-")[1] for r in out["rows"]] == ["ParkedObstacle"]
    (r,) = out["rows"]
    assert r["terminal"] is True and math.isfinite(r["recorded_reward"])
    assert 0 <= r["continuation"] <= 1 and 0 <= r["continuation_before"] <= 1
    assert math.isfinite(r["reward_head"]) and math.isfinite(r["reward_head_before"])
    assert json.loads(out_json.read_text())["rows"][0]["terminal"] is True


def test_vae_objects(wm_run, heldout, tmp_path):
    out_json, png = tmp_path / "vae.json", tmp_path / "vae.png"
    vae = wm_run / "world_model" / "vae" / "vae.safetensors"
    out = load_script("vae_objects").main(["--data", str(heldout), "--vae", str(vae), "--frames", "12",
                                           "--picture", str(png), "--scenario", SCENARIOS.split(",")[1],
                                           "--json", str(out_json)])
    assert out["frames"] == 12
    res = out["results"][str(vae)]
    assert res["all"]["pixels"] == 12 * 32 * 32 and 0 < res["all"]["mae"] < 1 and 0 <= res["all"]["kept"] <= 1
    assert res["road"]["pixels"] > 0 and sum(res[k]["pixels"] for k in res if k != "all") <= res["all"]["pixels"]
    for k, v in res.items():
        assert (v["mae"] is None) == (v["pixels"] == 0)
        if v["pixels"]:
            assert 0 <= v["mae"] <= 1 and 0 <= v["kept"] <= 1
    assert png.stat().st_size > 0
    assert json.loads(out_json.read_text())["frames"] == 12


def test_vae_objects_scores_with_a_segmenter(wm_run, heldout, tmp_path):
    """--segmenter: the segmenter's IoUs on the real frames and on the VAE's reconstructions, as openloop's reference."""
    from crispdrive.eval.segmentation import train_segmenter

    seg = tmp_path / "seg.safetensors"
    train_segmenter(heldout, seg, steps=5, batch_size=8, seed=0, width=8, progress=False)
    vae = wm_run / "world_model" / "vae" / "vae.safetensors"
    out = load_script("vae_objects").main(["--data", str(heldout), "--vae", str(vae), "--frames", "12",
                                           "--segmenter", str(seg)])
    scores = out["segmenter"]
    assert scores["path"] == str(seg) and set(scores) == {"path", "real_frames", str(vae)}
    for row in ("real_frames", str(vae)):
        for key, top in (("nta_iou", 1.0), ("ntl_iou", 100.0)):
            assert scores[row][key] is None or 0.0 <= scores[row][key] <= top
    with pytest.raises(SystemExit):
        load_script("vae_objects").main(["--data", str(heldout), "--vae", str(vae), "--segmenter",
                                         str(tmp_path / "missing.safetensors")])


@pytest.mark.parametrize("script,argv,named", [
    ("bench_data", ["--levels", "1,12"], "--levels"),
    ("bench_env", ["--vector-workers", "0"], "--vector-workers"),
    ("bench_eval", ["--scenarios", "NoSuchScenario"], "NoSuchScenario"),
    ("bench_policy", ["--batches", "0"], "--batches"),
    ("bench_policy", ["--preset", "huge"], "--preset"),
    ("bench_render", ["--sizes", "4"], "--sizes"),
    ("bench_vae", ["--sizes", "30"], "--sizes"),
    ("bench_wm_memory", ["--factor", "0"], "--factor"),
    ("bench_world_model", ["--train-presets", "huge"], "--train-presets"),
    ("bench_imagination", ["--batch", "0"], "--batch"),
    ("bench_imagination", ["--preset", "huge"], "--preset"),
    ("against_commit", ["--commit", "HEAD", "--rounds", "0"], "--rounds"),
])
def test_bad_size_arguments_are_refused_by_name(script, argv, named, capsys):
    with pytest.raises(SystemExit) as exit_:
        load_script(script).main(argv)
    assert exit_.value.code == 2 and named in capsys.readouterr().err


def test_head_refit(wm_run, tmp_path):
    out_json = tmp_path / "refit.json"
    out = load_script("head_refit").main(["--wm", str(wm_run / "world_model"), "--others", "2", "--iters", "3",
                                          "--weights", "1,5", "--json", str(out_json)])
    assert out["collision_windows"] >= 1 and out["collision_episodes"] == 1  # the fixture's ParkedObstacle episode
    assert out["target_reward_at_collision"] < 0  # a collision is priced
    for path in ("post", "prior"):
        assert 0 <= out[path]["trained_heads"]["cont_at_collision"] <= 1
        for w in ("refit_w1", "refit_w5"):
            r = out[path][w]
            assert math.isfinite(r["fitted_reward_at_collision"]) and 0 <= r["fitted_cont_at_collision"] <= 1
            assert 0 <= r["ordinary_steps_called_terminal"] <= 1
    assert json.loads(out_json.read_text())["collision_episodes"] == 1
    with pytest.raises(SystemExit):
        load_script("head_refit").main(["--wm", str(wm_run / "world_model"), "--weights", "0"])


def test_bench_torchrun(tmp_path):
    out = load_script("bench_torchrun").main(["--procs", "1", "--batch", "2", "--steps", "2", "--repeats", "1",
                                              "--episodes", "2", "--length", "12"])
    (rate,) = out["rates"]["1"]
    assert rate > 0 and out["ratio"]["1"] == 1.0
    with pytest.raises(SystemExit):
        load_script("bench_torchrun").main(["--procs", "3", "--batch", "2"])


def test_bench_torchrun_policy(wm_run):
    out = load_script("bench_torchrun").main(["--stage", "policy", "--run", str(wm_run), "--procs", "1,2",
                                              "--batch", "8", "--steps", "1", "--repeats", "1"])
    assert out["stage"] == "policy" and sorted(out["rates"]) == ["1", "2"]
    assert finite_positive(*out["rates"]["1"], *out["rates"]["2"], out["ratio"]["2"])
    assert not (wm_run / "policy").exists()  # the run's world model is linked, nothing written beside it
    with pytest.raises(SystemExit):
        load_script("bench_torchrun").main(["--stage", "policy", "--run", str(wm_run / "nothing")])


def test_bench_bench2drive(tmp_path):
    out_json = tmp_path / "b2d.json"
    out = load_script("bench_bench2drive").main(["--frames", "2", "--repeats", "1", "--json", str(out_json)])
    for k in ("preprocess_ms", "preprocess_naive_ms", "preprocess_jpeg20_ms", "route_ms", "import_frames_per_s"):
        assert math.isfinite(out[k]) and out[k] > 0, k
    assert json.loads(out_json.read_text())["threads"] == 1


def test_action_response(wm_run, tmp_path):
    out_json = tmp_path / "resp.json"
    out = load_script("action_response").main(["--wm", str(wm_run / "world_model"), "--starts", "16", "--near", "40",
                                               "--min-speed", "0", "--json", str(out_json)])
    (run,) = out["runs"]
    g = run["groups"]["all"]
    assert g["n"] == 16 and run["start_states"] > 0
    for name in ("full brake", "coast", "full throttle"):
        assert all(math.isfinite(v) for v in g[name].values()), name
        assert g[name]["gap_3s_median_m"] >= 0  # a distance (the readout clamped at 0)
    assert math.isfinite(g["throttle_minus_brake_gap_3s_m"])
    assert json.loads(out_json.read_text())["runs"][0]["groups"]["all"]["n"] == 16
    with pytest.raises(SystemExit):
        load_script("action_response").main(["--wm", str(wm_run / "nothing")])


def test_action_response_steer(wm_run):
    mod = load_script("action_response")
    out = mod.main(["--wm", str(wm_run / "world_model"), "--starts", "16", "--near", "40", "--min-speed", "0",
                    "--dim", "steer", "--steer", "0.5"])
    (run,) = out["runs"]
    g = run["groups"]["all"]
    assert run["dim"] == "steer" and g["n"] == 16
    for name in ("steer left", "straight", "steer right"):
        assert all(math.isfinite(v) for v in g[name].values()), name
    # the figures are the differences of the per-action ones
    assert g["right_minus_left_target_y_3s_m"] == pytest.approx(
        g["steer right"]["target_y_3s_mean_m"] - g["steer left"]["target_y_3s_mean_m"])
    assert "throttle_minus_brake_gap_3s_m" not in g
    assert g["swerve_minus_straight_reward_3s"] == pytest.approx(0.5 * (
        g["steer right"]["reward_3s_mean"] + g["steer left"]["reward_3s_mean"]) - g["straight"]["reward_3s_mean"])
    assert all(0.0 <= g[n]["survive_3s_mean"] <= 1.0 for n in ("steer left", "straight", "steer right"))
    r2 = g["start_target_y_r2"]
    assert r2 is None or r2 <= 1.0
    assert mod.r_squared(torch.tensor([1.0, 2.0, 3.0]), torch.tensor([1.0, 2.0, 3.0])) == pytest.approx(1.0)
    assert mod.r_squared(torch.zeros(3), torch.tensor([1.0, 2.0, 3.0])) < 0
    # the actions held: left, straight and right at coast
    assert mod.steer_actions(0.5) == {"steer left": (-0.5, 0.0), "straight": (0.0, 0.0), "steer right": (0.5, 0.0)}
    # the simulator's answer (the reference): steering right moves the target point to the ego's left (y < 0)
    ref = mod.sim_reference(0.1, scenarios=("ParkedObstacle",), warmup=10, hold=12)["ParkedObstacle"]
    assert ref["steer right"]["target_y_end_m"] < ref["straight"]["target_y_end_m"] < ref["steer left"]["target_y_end_m"]
    for bad in (["--steer", "0"], ["--steer", "1.5"], ["--dim", "wheel"]):
        with pytest.raises(SystemExit):
            mod.main(["--wm", str(wm_run / "world_model"), "--dim", "steer", *bad])


def test_imitation_by_scenario(policy_run, tmp_path):
    out_json = tmp_path / "imitation.json"
    out = load_script("imitation_by_scenario").main(["--run", str(policy_run), "--stage", "ppo",
                                                     "--json", str(out_json)])
    rows = out["rows"]
    assert rows and sum(r["steps"] for r in rows) == out["start_states"] > 0
    assert {r["scenario"] for r in rows} == set(SCENARIOS.split(","))
    for r in rows:
        assert -1 <= r["expert_pedal"] <= 1 and -1 <= r["policy_pedal"] <= 1
        assert r["steering_steps"] <= r["steps"] and r["positive_steps"] <= r["steering_steps"]
    assert json.loads(out_json.read_text())["start_states"] == out["start_states"]


def test_bench_contention(tmp_path):
    out_json = tmp_path / "contention.json"
    res = load_script("bench_contention").main(["--iters", "2", "--copies", "2", "--threads", "1",
                                                "--json", str(out_json)])
    assert set(res["variants"]) == {"default", "passive", "one_thread"}
    for v in res["variants"].values():
        assert finite_positive(v["alone_it_per_s"], v["slowdown"], v["throughput_ratio"], *v["together_it_per_s"])
        assert len(v["together_it_per_s"]) == 2
    assert json.loads(out_json.read_text())["copies"] == 2


def test_bench_threads(tmp_path):
    out_json = tmp_path / "threads.json"
    res = load_script("bench_threads").main(["--threads", "1", "--jobs", "2", "--work", str(tmp_path / "w"),
                                             "--json", str(out_json), "--", "snapshot", "--scenario", "CutIn",
                                             "--out", "{run}/snap.png", "--image-size", "32", "--step", "2"])
    assert finite_positive(res["alone_s"], res["alone_threads_s"], *res["together_s"], *res["together_threads_s"],
                           res["all_done_ratio_default"], res["all_done_ratio_threads"])
    assert len(res["together_s"]) == len(res["together_threads_s"]) == 2
    assert (tmp_path / "w" / "together_t1" / "snap.png").exists()  # each job wrote into its own run directory
    assert json.loads(out_json.read_text())["jobs"] == 2


def test_compare_rows_on_evaluate_output_and_routes_csv(eval_dirs, tmp_path, capsys):
    """Directories and their routes.csv give the same figures; a row against itself is never resolved."""
    p = eval_dirs["ppo"]
    out_json = tmp_path / "cmp.json"
    script = load_script("compare_rows")
    res = script.main(["--a", *[str(p)] * 3, "--b", *[str(p / "routes.csv")] * 3, "--json", str(out_json)])
    v = res["verdict"]
    assert v["seeds"] == 3 and v["mean"] == 0 and v["verdict"] == "not resolved"
    assert res["a"] == res["b"] and 0 <= res["a"][0]["driving_score"] <= 100
    assert "verdict: **not resolved**" in capsys.readouterr().out
    assert json.loads(out_json.read_text())["verdict"]["routes"] == v["routes"] > 0
    with pytest.raises(SystemExit, match="pick one with --style"):
        script.main(["--a", str(eval_dirs["grpo"]), "--b", str(p)])
    with pytest.raises(SystemExit, match="same number"):
        script.main(["--a", str(p), "--b", str(p), str(p)])


def test_steer_in_data(wm_root, tmp_path):
    mod = load_script("steer_in_data")
    out = mod.main(["--data", str(wm_root / "ds"), "--json", str(tmp_path / "s.json")])
    assert out["model_steps"] > 0 and math.isfinite(out["slope_m_per_steer_ms"]) and out["r2"] <= 1.0
    assert json.loads((tmp_path / "s.json").read_text())["episodes"] == out["episodes"]
    x = torch.linspace(-1, 1, 11).numpy()
    assert mod.fit_through_origin(x, -0.6 * x) == pytest.approx((-0.6, 1.0))
    with pytest.raises(SystemExit):
        mod.main(["--data", str(tmp_path / "nowhere")])


def test_kinematic_ego(wm_root, tmp_path):
    mod = load_script("kinematic_ego")
    out = mod.main(["--data", str(wm_root / "ds"), "--horizon", "2", "--max-starts", "50", "--sim-routes", "1",
                    "--json", str(tmp_path / "k.json")])
    rows = out["data"]["per_step"]
    assert [r["step"] for r in rows] == [1, 2] and all(r["n"] > 0 for r in rows)
    # the recorded actions carried by the simulator's own bicycle: the recorded speed to well under 1 m/s
    assert rows[0]["speed_err_median_ms"] < 0.5 and len(out["data"]["held"]) == 2
    assert out["sim"]["per_step"][0]["speed_err_median_ms"] < 1e-2
    assert json.loads((tmp_path / "k.json").read_text())["data"]["starts"] == out["data"]["starts"]
    with pytest.raises(SystemExit):
        mod.main(["--horizon", "2"])
