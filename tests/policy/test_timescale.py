"""Training and use agree at the model rate: the driving agent's interleaved phase filters meet exactly the 2-Hz
sequences the start states (and the world model's training windows) are made of."""

from __future__ import annotations

import numpy as np
import torch

from crispdrive.data.format import read_static, read_window, scan_episodes
from crispdrive.eval.agents import CameraObservation
from crispdrive.policy.agent import PolicyAgent, load_parts
from crispdrive.policy.config import get_preset
from crispdrive.policy.imagination import StartStates
from crispdrive.policy.ppo import build_actor_critic
from crispdrive.world_model.checkpoint import frame_stride

from .conftest import sequence_lengths


def test_the_agents_phase_filters_meet_the_training_sequences(wm_run):
    model, vae = load_parts(wm_run)
    k = frame_stride(model)
    assert k == 5  # 10-Hz episodes, a 2-Hz world model
    cfg = get_preset("debug")
    agent = PolicyAgent(wm_run, ac=build_actor_critic(model, cfg), cfg=cfg, parts=(model, vae))
    latents = wm_run / "world_model" / "latents"
    recs = scan_episodes(latents)
    data = wm_run.parent / "ds"
    rec = recs[0]
    T = rec.length
    w = read_window(data / rec.path.name, 0, T, ["images", "speed", "command", "target_point", "prev_action"])
    ext = read_static(data / rec.path.name, ["extrinsics"])["extrinsics"]
    agent.reset("r", 0)
    by_phase: dict[int, list] = {p: [] for p in range(k)}
    for t in range(T):
        obs = CameraObservation(images=w["images"][t], extrinsics=ext, intrinsics=np.zeros((len(ext), 3, 3)),
                                speed=float(w["speed"][t]), command=int(w["command"][t]),
                                target_point=np.asarray(w["target_point"][t]), timestamp=t / 10)
        window = agent.observe(obs)
        by_phase[t % k].append(window[-1])
        executed = w["prev_action"][t + 1] if t + 1 < T else np.zeros(2, np.float32)  # the action taken at t
        agent.commit(torch.as_tensor(executed)[None])
    # the start states of the same episode, filtered as the agent filters (recurrence "means"), phase by phase
    st = StartStates.build(model, latents, context=1, recurrence="means")
    lengths = sequence_lengths(model, latents, 1)[:k]  # the first episode's five phases
    offset = 0
    for p in range(k):
        got = type(by_phase[p][0]).stack(by_phase[p]).map(lambda x: x[:, 0])
        n = got.h_ego.shape[0]
        # a training sequence may end with one more step, the episode's last (kept for its terminal): the agent's
        # phase filters cannot know the episode ends there
        assert lengths[p] - n in (0, 1)
        torch.testing.assert_close(got.h_ego, st.states.h_ego[offset:offset + n], rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(got.z_env, st.states.z_env[offset:offset + n], rtol=1e-4, atol=1e-4)
        offset += lengths[p]


def test_the_agent_acts_at_every_control_step_on_the_newest_frames(wm_run):
    """No 0.5 s hold: each control step's action comes from a state that has just seen that step's frames."""
    model, vae = load_parts(wm_run)
    cfg = get_preset("debug")
    agent = PolicyAgent(wm_run, ac=build_actor_critic(model, cfg), cfg=cfg, parts=(model, vae))
    data = wm_run.parent / "ds"
    rec = scan_episodes(data)[0]
    w = read_window(rec.path, 0, 12, ["images", "speed", "command", "target_point"])
    ext = read_static(rec.path, ["extrinsics"])["extrinsics"]
    agent.reset("r", 0)
    seen = []
    for t in range(12):
        obs = CameraObservation(images=w["images"][t], extrinsics=ext, intrinsics=np.zeros((len(ext), 3, 3)),
                                speed=float(w["speed"][t]), command=int(w["command"][t]),
                                target_point=np.asarray(w["target_point"][t]), timestamp=t / 10)
        agent.act(obs)
        seen.append([len(s) if s is not None else 0 for s in agent.slots])
    # control step t updated the filter of phase t mod 5, which then held ceil((t + 1) / 5) model steps
    assert seen[4] == [1, 1, 1, 1, 1] and seen[5] == [2, 1, 1, 1, 1] and seen[11] == [3, 3, 2, 2, 2]

