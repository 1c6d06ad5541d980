"""The single-branch RSSM baseline ("Base WM"): same width as the two-branch model, shapes, the loss trains on a fixed
batch, the posterior is causal, imagination keeps the action-before-state order."""

from __future__ import annotations

import pytest
import torch

from crispdrive.policy.style import StyleSpace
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
