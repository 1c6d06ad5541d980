"""The single-branch RSSM baseline ("Base WM"): same width as the two-branch model, shapes, the loss trains on a fixed
batch, the posterior is causal, imagination keeps the action-before-state order."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from crispdrive.core.style import StyleSpace
from crispdrive.world_model.baselines import SingleBranchWorldModel, single_branch_loss
from crispdrive.world_model.config import get_preset

from .test_model import HW, batch


def model(**kw):
    cfg = get_preset("debug").override(**kw)
    torch.manual_seed(0)
    return SingleBranchWorldModel(cfg, HW)


def test_same_width_as_the_two_branch_model_and_shapes():
    m = model()
    c = m.cfg
    assert m.rssm.d_h == c.d_h_ego + c.d_h_env and m.rssm.d_z == c.d_ego + c.d_env
    assert m.d_e == m.rssm.d_h + m.rssm.d_z
    assert not hasattr(m, "temporal") and not hasattr(m, "relevance")
    traj = m.observe_batch(batch(c))
    t, b = 6, 2
    assert traj.h.shape == (t, b, m.rssm.d_h)
    for x in (traj.z, traj.z_prior, traj.post.mean, traj.post.std, traj.prior.mean):
        assert x.shape == (t, b, m.rssm.d_z)
    assert (traj.post.std > 0).all() and (traj.prior.std >= c.min_std).all()
    feats = m.features(traj.h, traj.z)
    assert feats.shape == (t, b, m.d_e)
    e_ext = m.encoder.ext(batch(c)["extrinsics"][0])
    assert m.decoder(feats.flatten(0, 1), e_ext).shape == (t * b, c.num_cameras, c.vae_latent_ch, HW, HW)
    assert m.meas_head(feats).shape == (t, b, 9)
    out = single_branch_loss(m, batch(c), StyleSpace(), torch.Generator().manual_seed(0))
    assert torch.isfinite(out.total)
    assert {"post/recon", "post/reward", "post/cont", "post/meas", "prior/recon", "kl", "total"} <= set(out.terms)
    assert not any("relevance" in k for k in out.terms)


def test_cameras_only_variant_and_missing_measurements():
    bt = batch(get_preset("debug"))
    cams_only = model(use_measurements=False)
    assert cams_only.meas_head is None
    out = single_branch_loss(cams_only, {k: v for k, v in bt.items() if k != "speed"}, StyleSpace())
    assert "post/meas" not in out.terms and torch.isfinite(out.total)
    with pytest.raises(ValueError, match="speed"):
        model().observe_batch({k: v for k, v in bt.items() if k != "speed"})


def test_loss_decreases_on_a_fixed_batch():
    m = model()
    bt = batch(m.cfg, b=4, t=8)
    style = StyleSpace()

    def loss():  # the same batch, style draw and sampling noise every time
        torch.manual_seed(5)
        return single_branch_loss(m, bt, style, torch.Generator().manual_seed(0))

    with torch.no_grad():
        first = loss().terms
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    for _ in range(30):
        out = loss()
        assert torch.isfinite(out.total)
        opt.zero_grad()
        out.total.backward()
        opt.step()
    # every module got a gradient (encoder, recurrence, both Gaussian heads, heads, style embedding)
    for name, p in m.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    with torch.no_grad():
        last = loss().terms
    assert last["total"] < 0.9 * first["total"], (first["total"], last["total"])
    for k in ("post/recon", "post/reward", "post/meas", "post/cont", "prior/recon", "prior/reward"):
        assert last[k] < first[k], (k, first[k], last[k])


def test_posterior_at_step_k_never_depends_on_later_observations():
    m = model()
    bt = batch(m.cfg)
    for k in (0, 2, 4):
        torch.manual_seed(1)
        a = m.observe_batch(bt)
        later = dict(bt)
        later["lat_mean"] = bt["lat_mean"].clone()
        later["lat_mean"][:, k + 1:] += 5.0
        later["prev_action"] = bt["prev_action"].clone()
        later["prev_action"][:, k + 1:] *= -1
        later["speed"] = bt["speed"].clone()
        later["speed"][:, k + 1:] += 3.0
        torch.manual_seed(1)
        b = m.observe_batch(later)
        for x, y in ((a.post.mean, b.post.mean), (a.post.std, b.post.std), (a.z, b.z), (a.h, b.h),
                     (a.prior.mean, b.prior.mean)):
            torch.testing.assert_close(x[: k + 1], y[: k + 1])
        assert not torch.allclose(a.post.mean[k + 1:], b.post.mean[k + 1:])


def test_is_first_resets_the_state():
    m = model()
    bt = batch(m.cfg)
    bt["is_first"][:, 3] = True
    torch.manual_seed(2)
    whole = m.observe_batch(bt)
    tail = {k: (v[:, 3:] if v.dim() >= 2 and k != "extrinsics" else v) for k, v in bt.items()}
    torch.manual_seed(2)
    _ = m.observe_batch({k: (v[:, :3] if v.dim() >= 2 and k != "extrinsics" else v) for k, v in bt.items()})
    alone = m.observe_batch(tail)
    torch.testing.assert_close(whole.post.mean[3:], alone.post.mean)
    torch.testing.assert_close(whole.h[3:], alone.h)


def test_imagined_action_at_k_is_computed_before_step_k_plus_1():
    m = model()
    bt = batch(m.cfg)
    traj = m.observe_batch(bt)
    seen = []

    def policy(feat):
        seen.append(feat.detach().clone())
        return torch.tanh(feat[:, :2])

    im = m.imagine(traj, start=2, horizon=5, policy=policy)
    assert im.features.shape == (5, 2, m.d_e) and len(seen) == 5
    torch.testing.assert_close(seen[0], m.features(traj.h[2], traj.z[2]))
    for k in range(1, 5):
        torch.testing.assert_close(seen[k], im.features[k - 1])
    acts = bt["prev_action"].transpose(0, 1)[:5]
    assert m.imagine(traj, start=0, horizon=5, actions=acts).features.shape == (5, 2, m.d_e)
    with pytest.raises(ValueError, match="exactly one"):
        m.imagine(traj, start=0, horizon=2)


# ---------------------------------------------------------------------------------------------- the policy interface
def _both(**kw):
    from crispdrive.world_model.model import WorldModel

    cfg = get_preset("debug").override(**kw)
    torch.manual_seed(0)
    return [WorldModel(cfg, HW), SingleBranchWorldModel(cfg.override(architecture="single_branch"), HW)]


@pytest.mark.parametrize("which", [0, 1], ids=["two_branch", "single_branch"])
def test_both_models_implement_the_policy_interface(which):
    m = _both()[which]
    bt = batch(m.cfg, b=2, t=6)
    with torch.no_grad():
        traj = m.observe_batch(bt)
        st = m.observed_states(traj)
        assert all(getattr(st, f).shape[:2] == (6, 2) for f in st.__dataclass_fields__)
        table = st.map(lambda x: x[:, 0])  # a per-step table (S, d), as StartStates keeps it
        steps = torch.tensor([[1, 4], [2, 5], [3, 5]])  # (context 3, B 2), repeats allowed
        window = table.map(lambda x: x[steps]).trajectory()
        feats = m.decision_features(window)
        assert feats.shape == (3, 2, m.d_e)
        seen = []

        def policy(f):
            seen.append(f)
            return torch.tanh(f[:, :2])

        im = m.imagine(window, 2, 4, policy=policy, context=3)
        assert im.features.shape == (4, 2, m.d_e) and len(seen) == 4
        torch.testing.assert_close(seen[0], feats[-1])  # the first action reads the start's decision feature
        with pytest.raises(ValueError, match="context=4"):
            m.imagine(window, 2, 4, policy=policy, context=4)
        assert m.reward(im.features, m.style_embedding(torch.rand(2, 5))[None].expand(4, -1, -1)).shape == (4, 2)
        assert m.cont(im.features).shape == (4, 2)
        # filter_step: one posterior update per control step, the first from the zero state and zero action
        v = m.encoder.encode_window(bt["lat_mean"], bt["extrinsics"], bt["prev_action"], bt["is_first"],
                                    _meas(bt))
        s0 = m.filter_step(None, v[:, 0], None)
        s1 = m.filter_step(s0, v[:, 1], bt["prev_action"][:, 1])
        both = type(s0).stack([s0, s1])
        for name in ("z", "h", "prior") if which else ("z_ego", "z_env", "h_ego", "h_env", "prior_env"):
            # step 0 involves no sampling, so the agent's update equals the filter's
            torch.testing.assert_close(getattr(both, name)[0], getattr(st, name)[0])
        assert m.decision_features(both).shape == (2, 2, m.d_e)
    assert m.policy_input_dim("features") == m.d_e
    assert m.policy_input(feats, "features").shape[-1] == m.d_e
    with pytest.raises(ValueError, match="policy_input='gru'"):
        m.policy_input(feats, "gru")


def _meas(bt):
    from crispdrive.world_model.losses import batch_measurements

    return batch_measurements(bt)


def test_single_branch_policy_input_is_the_model_state_and_refuses_e_tilde():
    m = model(architecture="single_branch")
    traj = m.observe_batch(batch(m.cfg))
    st = m.observed_states(traj)
    torch.testing.assert_close(m.decision_features(st), torch.cat([traj.h, traj.post.mean], -1))
    with pytest.raises(ValueError, match="single-branch world model .* has no decision representation"):
        m.policy_input_dim("e_tilde")
    with pytest.raises(ValueError, match="use policy_input=features"):
        m.policy_input(m.decision_features(st), "e_tilde")


# ---------------------------------------------------------------------------------------------- config and training
def test_architecture_field_is_validated_and_defaults_to_two_branch():
    from crispdrive.world_model.config import WorldModelConfig

    assert WorldModelConfig().architecture == "two_branch"
    assert get_preset("debug").override(architecture="single_branch").architecture == "single_branch"
    with pytest.raises(ValueError, match="architecture='dreamer'; allowed: two_branch, single_branch"):
        get_preset("debug").override(architecture="dreamer")
    from crispdrive.world_model.config import config_from_record

    old = {k: v for k, v in get_preset("debug").flat().items() if k != "architecture"}  # an older, flat checkpoint
    assert config_from_record(old).architecture == "two_branch"
    nested = {k: v for k, v in get_preset("debug").to_dict().items() if k != "architecture"}
    assert WorldModelConfig(**nested).architecture == "two_branch"


def _cfg(**kw):
    from .test_train import C

    return get_preset("debug").override(**{"architecture": "single_branch", "vae_latent_ch": C, "seq_len": 8,
                                           "batch_size": 2, "steps": 4, **kw})


def test_train_dynamics_single_branch_resumes_exactly_and_loads_as_its_class(tmp_path):
    import json

    from crispdrive.world_model.checkpoint import load_world_model
    from crispdrive.world_model.train import train_dynamics

    from .test_train import make_cache

    cache = make_cache(tmp_path / "lat")
    cpu = torch.device("cpu")
    straight = train_dynamics(cache, tmp_path / "a", _cfg(), cpu, progress=False, checkpoint_every=2)
    assert straight["steps"] == 4 and straight["skipped_steps"] == 0 and "kl" in straight["last"]
    assert not any("relevance" in k or "kl_ego" in k for k in straight["last"])
    train_dynamics(cache, tmp_path / "b", _cfg(), cpu, progress=False, checkpoint_every=2, stop_after=2)
    resumed = train_dynamics(cache, tmp_path / "b", _cfg(), cpu, progress=False, checkpoint_every=2)
    assert resumed["new_steps"] == 2
    assert resumed["last"]["total"] == pytest.approx(straight["last"]["total"], rel=1e-5)
    b = tmp_path / "b"
    assert (b / "metrics.json").exists() and any((b / "tb").iterdir())
    assert json.loads((b / "config.json").read_text())["architecture"] == "single_branch"
    m = load_world_model(b)
    assert isinstance(m, SingleBranchWorldModel) and m.cfg.architecture == "single_branch"
    wa, wb = load_world_model(tmp_path / "a").state_dict(), m.state_dict()
    for k in wa:
        torch.testing.assert_close(wa[k], wb[k], rtol=1e-5, atol=1e-6)


def test_a_checkpoint_of_the_other_architecture_is_refused_and_old_ones_load(tmp_path):
    import json

    from crispdrive.world_model.model import WorldModel
    from crispdrive.world_model.checkpoint import load_world_model
    from crispdrive.world_model.train import train_dynamics

    from .test_train import make_cache

    cache = make_cache(tmp_path / "lat")
    cpu = torch.device("cpu")
    train_dynamics(cache, tmp_path / "s", _cfg(steps=2), cpu, progress=False)
    train_dynamics(cache, tmp_path / "t", _cfg(steps=2, architecture="two_branch"), cpu, progress=False)
    with pytest.raises(ValueError, match="architecture='single_branch', this run has architecture='two_branch'"):
        train_dynamics(cache, tmp_path / "s", _cfg(steps=3, architecture="two_branch"), cpu, progress=False)
    assert json.loads((tmp_path / "s" / "config.json").read_text())["architecture"] == "single_branch"  # kept
    with pytest.raises(ValueError, match="architecture='two_branch', this run has architecture='single_branch'"):
        train_dynamics(cache, tmp_path / "t", _cfg(steps=3), cpu, progress=False)
    # A checkpoint written before the field existed is a two-branch one.
    for meta_path in (tmp_path / "t" / "ckpt").glob("step-*.json"):
        meta = json.loads(meta_path.read_text())
        del meta["config"]["architecture"]
        meta_path.write_text(json.dumps(meta))
    assert type(load_world_model(tmp_path / "t")) is WorldModel
    with pytest.raises(ValueError, match="architecture='two_branch'"):
        train_dynamics(cache, tmp_path / "t", _cfg(steps=3), cpu, progress=False)


def test_single_branch_trains_on_the_pixel_path(tmp_path):
    from crispdrive.world_model.checkpoint import load_world_model, load_world_model_vae
    from crispdrive.world_model.train import train_world_model

    from .test_pixels import make_raw

    data = make_raw(tmp_path / "ds", T=12)
    c = get_preset("debug").override(architecture="single_branch", recon_target="pixels", seq_len=8, batch_size=2,
                                     steps=2, vae_steps=2)
    m = train_world_model(data, tmp_path / "run", c, torch.device("cpu"), progress=False)
    wm = tmp_path / "run" / "world_model"
    assert m["steps"] == 2 and torch.isfinite(torch.tensor(m["last"]["post/recon"]))
    assert len(m["images"]) == 1 and Path(m["images"][0]).is_file()  # the rollout picture of the single branch
    assert (wm / "ckpt" / "step-0000002.vae.safetensors").exists()
    assert isinstance(load_world_model(wm), SingleBranchWorldModel)
    assert load_world_model_vae(wm).config.latent_ch == c.vae_latent_ch
