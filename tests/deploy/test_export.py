"""The deployment export: `crispdrive export RUN --format onnx`, the onnxruntime driver behind the evaluation agent
interface, parity with the PyTorch agent on recorded steps, the style as a run-time input, and clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("onnx", reason="the onnx extra is not installed (pip install -e '.[onnx]')")
pytest.importorskip("onnxruntime", reason="the onnx extra is not installed (pip install -e '.[onnx]')")

from crispdrive.cli.main import main  # noqa: E402
from crispdrive.data.format import EpisodeReader  # noqa: E402
from crispdrive.deploy.export import compare_agents, export_onnx, synthetic_observations, untrained_agent  # noqa: E402
from crispdrive.deploy.runtime import OnnxAgent, OnnxPolicy  # noqa: E402
from crispdrive.eval.agents import CameraObservation, make_agent  # noqa: E402
from crispdrive.policy.agent import PolicyAgent  # noqa: E402

TOL = 1e-4


def recorded_observations(run: Path) -> list[CameraObservation]:
    """Every step of the run's longest recorded episode, as the runner hands them to an agent."""
    path = max((run.parent / "ds").glob("ep-*.zip"), key=lambda p: EpisodeReader(p).header.length)
    with EpisodeReader(path) as r:
        n = r.header.length
        w = r.window(0, n, ["images", "speed", "command", "target_point"])
        ext, intr = r.read_static("extrinsics"), r.read_static("intrinsics")
    return [CameraObservation(w["images"][k], ext, intr, float(w["speed"][k]), int(w["command"][k]),
                              w["target_point"][k], 0.1 * k) for k in range(n)]


def sharpen(agent: PolicyAgent, gain: float = 100.0) -> PolicyAgent:
    """Undo the actor's small initial output layer (x 0.01) in memory, so the actions respond to the input as much as
    a long-trained policy's do; the tiny test policy's barely move (a parity check on near-constants is weak)."""
    with torch.no_grad():
        agent.ac.actor[-1].weight.mul_(gain)
    return agent


def lockstep(torch_agent: PolicyAgent, onnx_agent: OnnxAgent, observations, style: float) -> dict:
    """Both agents step together from a fresh episode; the largest differences of the actions and of the stepping
    phase's recurrent state (every valid window row: h and the posterior means), and the PyTorch actions."""
    fields = [name for name, _ in onnx_agent.policy.meta["state_fields"]]
    da, ds, acts = 0.0, 0.0, []
    for ag in (torch_agent, onnx_agent):
        ag.setup(style)
        ag.reset("", 0)
    for t, obs in enumerate(observations):
        a_t, a_o = torch_agent.act(obs), onnx_agent.act(obs)
        acts.append(a_t)
        da = max(da, float(np.abs(a_t - a_o).max()))
        window = torch_agent.slots[t % torch_agent.stride]
        rows = np.stack([torch.cat([getattr(st, f) for f in fields], -1)[0].numpy() for st in window])
        state, valid = onnx_agent.slots[t % onnx_agent.stride]
        assert int(valid.sum()) == len(window) and valid[-len(window):].all()
        ds = max(ds, float(np.abs(state[-len(window):] - rows).max()))
    return {"action": da, "state": ds, "actions": np.stack(acts)}


def test_export_matches_pytorch_on_recorded_steps(policy_run, exported, tmp_path):
    path, out = exported
    assert "max |action difference|" in out and f"onnx:{path}" in out
    onnx_agent = make_agent(f"onnx:{path}")  # the spec `crispdrive evaluate --agent` takes
    assert isinstance(onnx_agent, OnnxAgent)
    meta = onnx_agent.policy.meta
    assert (meta["stride"], meta["context"], meta["policy_input"], meta["obs_measurements"]) == (5, 4, "features_road",
                                                                                                  True)
    assert meta["source"]["stage"] == "ppo" and onnx_agent.identity["ckpt_id"] == meta["source"]["ckpt_id"]
    n = meta["stride"] * (meta["context"] + 1) + 2  # every phase's window fills, then rolls
    obs = recorded_observations(policy_run)[:n]
    assert len(obs) == n
    res = lockstep(PolicyAgent(policy_run), onnx_agent, obs, 0.7)
    assert res["action"] <= TOL and res["state"] <= TOL, (res["action"], res["state"])
    assert all(slot is not None and slot[1].all() for slot in onnx_agent.slots)  # windows full at the end
    # the same checkpoint with a responsive actor, exported through the same function: the actions move
    sharp = sharpen(PolicyAgent(policy_run))
    export_onnx(sharp, tmp_path / "sharp.onnx")
    res = lockstep(sharp, OnnxAgent(tmp_path / "sharp.onnx"), obs, 0.4)
    assert res["action"] <= TOL and res["state"] <= TOL, (res["action"], res["state"])
    assert np.ptp(res["actions"], axis=0).min() > 0.01, np.ptp(res["actions"], axis=0)  # 100 x the tolerance
    # the recurrent state matters: the last observation from a fresh state gives another action
    fresh = OnnxAgent(tmp_path / "sharp.onnx")
    fresh.setup(0.4)
    assert np.abs(fresh.act(obs[-1]) - res["actions"][-1]).max() > 1e-3


def test_the_style_input_changes_the_control(policy_run, exported, tmp_path):
    path, _ = exported
    obs = recorded_observations(policy_run)[:12]
    sharp = tmp_path / "sharp.onnx"
    export_onnx(sharpen(PolicyAgent(policy_run)), sharp)
    # the trained checkpoint as it is (a two-update policy: the style moves its near-constant actions by ~1e-4; a
    # disconnected input would give exactly 0), and with a responsive actor
    for f, big in ((path, 1e-5), (sharp, 2e-3)):
        agent = OnnxAgent(f, threads=1)
        acts = {}
        for s in (0.0, 0.5, 1.0):
            agent.setup(s)
            agent.reset("", 0)
            acts[s] = np.stack([agent.act(o) for o in obs])
        assert np.abs(acts[0.0] - acts[1.0]).max() > big and np.abs(acts[0.5] - acts[1.0]).max() > big / 10
    # the graph's g_style(s) and normalisation are the PyTorch agent's style_tensor: parity at s=1 too
    res = compare_agents(sharpen(PolicyAgent(policy_run)), agent, obs, 1.0)
    assert res["max_abs_diff"] <= TOL and np.abs(res["onnx"] - acts[1.0]).max() == 0.0


def test_single_branch_model_and_larger_frames_export(tmp_path):
    """The single-branch world model (Base WM) exports too; frames twice the VAE's size are area-downsampled
    in the graph exactly as prepare_images does for the PyTorch agent."""
    for arch, size in (("single_branch", 32), ("two_branch", 64)):
        torch_agent = sharpen(untrained_agent("debug", "debug", arch, obs_measurements=True))
        f = tmp_path / f"{arch}.onnx"
        meta = export_onnx(torch_agent, f, camera_size=size)
        assert meta["world_model"] == arch and meta["camera_size"] == size
        obs = synthetic_observations(2 * torch_agent.stride + 3, 6, size, seed=1)
        res = compare_agents(torch_agent, OnnxAgent(f), obs, 0.3)
        assert res["max_abs_diff"] <= TOL and np.ptp(res["torch"], axis=0).min() > 0.01, (arch, res["max_abs_diff"])


def test_bad_input_is_refused_naming_it(policy_run, exported, tmp_path, capsys):
    path, _ = exported
    assert main(["export", str(tmp_path / "nope"), "--out", str(tmp_path / "a.onnx")]) == 2
    assert "no such run directory" in capsys.readouterr().err
    assert main(["export", str(policy_run), "--format", "tflite", "--out", str(tmp_path / "a.onnx")]) == 2
    assert "--format 'tflite': allowed: onnx" in capsys.readouterr().err
    assert main(["export", str(policy_run), "--stage", "best", "--out", str(tmp_path / "a.onnx")]) == 2
    assert "--stage 'best'" in capsys.readouterr().err
    assert main(["export", str(policy_run), "--camera-size", "48", "--out", str(tmp_path / "a.onnx")]) == 2
    assert "camera size 48" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["export", str(empty), "--out", str(tmp_path / "a.onnx")]) == 2
    assert "no trained world model" in capsys.readouterr().err
    assert not (tmp_path / "a.onnx").exists()

    pol = OnnxPolicy(path)
    state, valid = pol.empty_state()
    good = dict(images=np.zeros((6, 32, 32, 3), np.uint8), extrinsics=np.zeros((6, 3, 4)), speed=1.0, command=2,
                target_point=[10.0, 0.0], prev_action=[0.0, 0.0], style=0.5, state=state, valid=valid)
    assert pol.step(**good)[0].shape == (1, 2)
    for bad, msg in ((dict(images=np.zeros((6, 64, 64, 3), np.uint8)),
                      r"input 'images': shape \(6, 64, 64, 3\); the model takes \(6, 32, 32, 3\)"),
                     (dict(images=np.zeros((6, 32, 32, 3), np.float32)), "input 'images': dtype float32.*uint8"),
                     (dict(state=np.zeros((3, state.shape[1]))), r"input 'state': shape \(3, \d+\)"),
                     (dict(target_point=[1.0, 2.0, 3.0]), r"input 'target_point': shape \(3,\)"),
                     (dict(command=7), "input 'command' = 7: must be in 0..5"),
                     (dict(style=1.5), r"input 'style' = 1.5 must be finite and in \[0, 1\]"),
                     (dict(speed=float("nan")), "input 'speed' contains NaN")):
        with pytest.raises(ValueError, match=msg):
            pol.step(**{**good, **bad})
    with pytest.raises(ValueError, match=r"inputs \['valid'\] missing"):
        pol.step(**{k: v for k, v in good.items() if k != "valid"})
    with pytest.raises(ValueError, match=r"style 2 must be finite and in \[0, 1\]"):
        OnnxAgent(path).setup(2)
    with pytest.raises(FileNotFoundError, match="no such ONNX file"):
        make_agent(f"onnx:{tmp_path / 'missing.onnx'}")
    with pytest.raises(ValueError, match="give a path after 'onnx:'"):
        make_agent("onnx:")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model")
    with pytest.raises(ValueError, match="not a loadable ONNX model"):
        OnnxPolicy(junk)


def test_evaluate_drives_the_exported_agent(exported, tmp_path):
    """The runner `crispdrive evaluate` uses, on two crisp-bench routes, with the agent spec onnx:FILE."""
    from crispdrive.eval.bench import Bench, get_bench
    from crispdrive.eval.runner import evaluate
    from crispdrive.sim.config import SimConfig

    path, _ = exported
    bench = Bench("crisp-bench", 1, get_bench("crisp-bench").routes[:2])
    summary = evaluate(f"onnx:{path}", bench, tmp_path / "ev", styles=["aggressive"], max_steps=4, progress=False,
                       sim=SimConfig(num_cameras=6, image_width=32, image_height=32))
    assert summary["num_routes"] == 2 and set(summary["styles_results"]) == {"aggressive"}
    results = json.loads((tmp_path / "ev" / "results.json").read_text())
    assert results["crispdrive"]["agent_checkpoint"]["format"] == "onnx"


def test_the_runtime_needs_neither_torch_nor_the_model_code():
    """What a vehicle computer needs to drive an exported agent: numpy and onnxruntime."""
    import subprocess
    import sys

    code = ("import sys; import crispdrive.deploy.runtime as r; "
            "print(sorted(m for m in ('torch', 'crispdrive.world_model', 'crispdrive.policy') if m in sys.modules)); "
            "print(r.OnnxAgent.__mro__[1].__name__, r.check_style(None))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split("\n")
    from crispdrive.core.style import NAMED_STYLES

    assert out[0] == "[]" and out[1] == f"Agent {NAMED_STYLES['moderate']}"
