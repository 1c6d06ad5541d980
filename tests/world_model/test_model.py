"""The assembled world model: shapes, causality of the observed decision representation, the loss trains,
every temporal and relevance variant runs, bad input is named."""

from __future__ import annotations

import pytest
import torch

from crispdrive.core.style import StyleSpace
from crispdrive.world_model.config import RELEVANCE_KINDS, TEMPORAL_KINDS, get_preset
from crispdrive.world_model.losses import (continuation_nll, label_grid, relevance_targets, reward_mse,
                                           terminal_weights, world_model_loss)
from crispdrive.world_model.model import WorldModel

HW = 4


def batch(cfg, b=2, t=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    n, c = cfg.num_cameras, cfg.vae_latent_ch
    out = {
        "lat_mean": torch.randn(b, t, n, c, HW, HW, generator=g),
        "extrinsics": torch.randn(b, n, 3, 4, generator=g),
        "prev_action": torch.rand(b, t, 2, generator=g) * 2 - 1,
        "is_first": torch.zeros(b, t, dtype=torch.bool),
        "is_terminal": torch.zeros(b, t, dtype=torch.bool),
        "rel_grid_dist": (torch.rand(b, t, 8, 8, generator=g) < 0.2).to(torch.uint8),
        "rel_grid_ttc": (torch.rand(b, t, 8, 8, generator=g) < 0.1).to(torch.uint8),
        "speed": torch.rand(b, t, generator=g) * 12, "command": torch.randint(0, 6, (b, t), generator=g),
        "target_point": torch.randn(b, t, 2, generator=g) * 10,
        # road-user records for the lead readout (alpha_lead > 0): ego x, y, yaw and three agents' x, y in columns 2, 3
        "ego": torch.randn(b, t, 3, generator=g) * 5, "agents": torch.randn(b, t, 3, 10, generator=g) * 20,
        "agents_mask": torch.ones(b, t, 3, dtype=torch.bool),
    }
    out["is_first"][:, 0] = True
    for k in ("n_pass", "dest_reached", "v_parallel", "v_perp", "d_perp", "collision", "collision_speed"):
        out[f"rt_{k}"] = torch.rand(b, t, generator=g)
    return out


def model(**kw):
    cfg = get_preset("debug").override(**kw)
    torch.manual_seed(0)
    return WorldModel(cfg, HW)


def test_observe_and_decide_shapes():
    m = model()
    bt = batch(m.cfg)
    traj = m.observe_batch(bt)
    t, b = 6, 2
    assert traj.z_ego.shape == (t, b, m.cfg.d_ego) and traj.zr_env.shape == (t, b, m.cfg.d_env)
    dec = m.decide(traj.z_ego, traj.z_env, traj.h_ego, traj.h_env)
    assert dec.e_tilde.shape == (t, b, m.cfg.d_rel) and dec.features.shape == (t, b, m.d_e)
    assert dec.rho.shape == (t, b, m.cfg.n_reg)


def test_decision_at_step_k_never_depends_on_later_observations():
    m = model()
    bt = batch(m.cfg)
    for k in (0, 2, 4):
        torch.manual_seed(1)
        traj = m.observe_batch(bt)
        e1 = m.decide(traj.z_ego, traj.z_env, traj.h_ego, traj.h_env).e_tilde
        later = dict(bt)
        later["lat_mean"] = bt["lat_mean"].clone()
        later["lat_mean"][:, k + 1:] += 5.0
        later["prev_action"] = bt["prev_action"].clone()
        later["prev_action"][:, k + 1:] *= -1
        torch.manual_seed(1)
        traj2 = m.observe_batch(later)
        e2 = m.decide(traj2.z_ego, traj2.z_env, traj2.h_ego, traj2.h_env).e_tilde
        torch.testing.assert_close(e1[: k + 1], e2[: k + 1])
        assert not torch.allclose(e1[k + 1:], e2[k + 1:])


@pytest.mark.parametrize("temporal", TEMPORAL_KINDS)
def test_every_temporal_variant_trains_a_step(temporal):
    m = model(temporal=temporal)
    out = world_model_loss(m, batch(m.cfg), StyleSpace(), torch.Generator().manual_seed(0))
    out.total.backward()
    assert torch.isfinite(out.total)
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in m.temporal.parameters()) or temporal == "none"


@pytest.mark.parametrize("relevance", RELEVANCE_KINDS)
def test_every_relevance_variant_trains_a_step(relevance):
    m = model(relevance=relevance, relevance_labels="dist_ttc" if relevance == "decomposed" else "none")
    out = world_model_loss(m, batch(m.cfg), StyleSpace(), torch.Generator().manual_seed(0))
    out.total.backward()
    assert ("post/relevance" in out.terms) == (relevance == "decomposed")


def test_flatten_pooling_tells_where_an_object_is_and_trains():
    """GAP over a map whose content moved keeps only what the coordinate channels add; "flatten" keeps every cell."""
    m = model(encoder_pool="flatten")
    assert m.encoder.w_f.in_features == m.cfg.feat_ch * HW * HW + m.cfg.d_ext
    bt = batch(m.cfg)
    out = world_model_loss(m, bt, StyleSpace(), torch.Generator().manual_seed(0))
    out.total.backward()
    assert torch.isfinite(out.total) and m.encoder.w_f.weight.grad.abs().sum() > 0
    lat = torch.zeros(1, m.cfg.num_cameras, m.cfg.vae_latent_ch, HW, HW)
    left, right = lat.clone(), lat.clone()
    left[..., 1, 0], right[..., 1, 3] = 3.0, 3.0  # the same blob in another cell
    meas = torch.zeros(1, 9)
    meas[0, 3] = 1.0
    ext = torch.zeros(m.cfg.num_cameras, 3, 4)
    with torch.no_grad():
        assert not torch.allclose(m.encoder(left, ext, meas), m.encoder(right, ext, meas))
    with pytest.raises(ValueError, match="encoder.pool"):
        get_preset("debug").override(encoder_pool="max")


def test_gap_max_pooling_keeps_a_one_cell_feature_the_average_dilutes():
    from crispdrive.world_model.encoder import pool

    e = torch.zeros(2, 3, 8, 8)
    e[0, 1, 4, 4] = 6.4  # one cell lit
    g = pool(e, "gap_max")
    assert g.shape == (2, 6)
    torch.testing.assert_close(g[0], torch.tensor([0.0, 0.1, 0.0, 0.0, 6.4, 0.0]))  # mean 6.4 / 64, max 6.4
    torch.testing.assert_close(pool(e, "gap"), g[:, :3])
    assert pool(e, "flatten").shape == (2, 192)
    m = model(encoder_pool="gap_max")
    assert m.encoder.w_f.in_features == 2 * m.cfg.feat_ch + m.cfg.d_ext
    out = world_model_loss(m, batch(m.cfg), StyleSpace(), torch.Generator().manual_seed(0))
    out.total.backward()
    assert torch.isfinite(out.total) and m.encoder.w_f.weight.grad.abs().sum() > 0


@pytest.mark.parametrize("kind", ["gap", "gap_max", "flatten"])
@pytest.mark.parametrize("layout", [torch.contiguous_format, torch.channels_last])
def test_pooling_equals_the_plain_formula_in_values_and_gradients(kind, layout):
    """`pool` runs over a (B, h*w, C) view for speed (issue 25); it is the plain mean / amax over (h, w)."""
    from crispdrive.world_model.encoder import pool

    def plain(e):
        if kind == "flatten":
            return e.flatten(1)
        avg = e.mean(dim=(-2, -1))
        return torch.cat([avg, e.amax(dim=(-2, -1))], -1) if kind == "gap_max" else avg

    x = torch.randn(5, 7, 8, 8, generator=torch.Generator().manual_seed(0)).contiguous(memory_format=layout)
    w = torch.randn(pool(x, kind).shape, generator=torch.Generator().manual_seed(1))
    results = []
    for fn in (lambda e: pool(e, kind), plain):
        e = x.clone().requires_grad_(True)
        out = fn(e)
        (out * w).sum().backward()
        results.append((out.detach(), e.grad))
    (fast, fast_grad), (ref, ref_grad) = results
    torch.testing.assert_close(fast, ref, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(fast_grad, ref_grad, rtol=1e-6, atol=1e-6)


def test_losses_go_down_on_a_fixed_batch():
    m = model()
    bt = batch(m.cfg, b=4, t=8)
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    first = last = None
    for step in range(40):
        g = torch.Generator().manual_seed(step)
        out = world_model_loss(m, bt, StyleSpace(), g)
        opt.zero_grad()
        out.total.backward()
        opt.step()
        if step == 0:
            first = out.terms
        last = out.terms
    for k in ("post/recon", "post/relevance", "post/reward"):
        assert last[k] < first[k], (k, first[k], last[k])


def test_label_grid_pooling_and_missing_labels():
    g = torch.zeros(1, 8, 8)
    g[0, 0, 0] = 1
    assert label_grid(g, 64)[0, 0] == 1 and label_grid(g, 16)[0, 0] == 1 and label_grid(g, 16).sum() == 1
    with pytest.raises(ValueError, match="n_reg=10"):
        label_grid(g, 10)
    bt = batch(get_preset("debug"))
    del bt["rel_grid_ttc"]
    with pytest.raises(ValueError, match="rel_grid_ttc"):
        relevance_targets(bt, "dist_ttc", 16)


def test_bad_inputs_are_named():
    m = model()
    bt = batch(m.cfg)
    with pytest.raises(ValueError, match="latents"):
        m.observe_batch({**bt, "lat_mean": bt["lat_mean"][:, :, :3]})
    with pytest.raises(ValueError, match="extrinsics"):
        m.observe_batch({**bt, "extrinsics": bt["extrinsics"][..., :3]})
    bad = bt["lat_mean"].clone()
    bad[0, 0, 0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        m.observe_batch({**bt, "lat_mean": bad})
    with pytest.raises(ValueError, match="speed"):
        m.observe_batch({k: v for k, v in bt.items() if k != "speed"})
    with pytest.raises(ValueError, match="command values"):
        m.observe_batch({**bt, "command": bt["command"] + 6})
    with pytest.raises(ValueError, match="no ego measurements"):
        m.observe(bt["lat_mean"], bt["extrinsics"], bt["prev_action"], bt["is_first"])
    cams_only = model(use_measurements=False)
    cams_only.observe(bt["lat_mean"], bt["extrinsics"], bt["prev_action"], bt["is_first"])  # the paper's encoder
    with pytest.raises(ValueError, match="temporal.kind=.lstm."):
        get_preset("debug").override(temporal="lstm")
    with pytest.raises(ValueError, match="unknown world-model options"):
        get_preset("debug").override(colour=1)


def test_imagined_action_at_k_never_depends_on_later_states():
    m = model()
    bt = batch(m.cfg)
    traj = m.observe_batch(bt)
    seen = []

    def policy(feat):
        seen.append(feat.detach().clone())
        return torch.tanh(feat[:, :2])

    torch.manual_seed(3)
    dec = m.imagine(traj, start=2, horizon=5, policy=policy)
    assert dec.features.shape[0] == 5 and len(seen) == 5
    # The action at imagined step k was computed from the features of step k (index k of the prefix: start state
    # for k=0), and the features of later imagined steps differ from what the policy saw.
    for k in range(1, 5):
        torch.testing.assert_close(seen[k], dec.features[k - 1])
    # Open loop with logged actions works too and needs exactly one of policy/actions.
    acts = bt["prev_action"].transpose(0, 1)[:5]
    assert m.imagine(traj, start=0, horizon=5, actions=acts).features.shape[0] == 5
    with pytest.raises(ValueError, match="exactly one"):
        m.imagine(traj, start=0, horizon=2)


def test_decide_with_per_step_relevance_equals_decide_over_the_window():
    from crispdrive.world_model.model import _stack_rel

    m = model()
    traj = m.observe_batch(batch(m.cfg))
    whole = m.decide(traj.z_ego, traj.z_env, traj.h_ego, traj.h_env)
    rels = _stack_rel([m.relevance(ze, zv) for ze, zv in zip(traj.z_ego, traj.z_env)])
    step = m.decide(traj.z_ego, traj.z_env, traj.h_ego, traj.h_env, rels)
    assert torch.allclose(whole.features, step.features, atol=1e-6)
    assert torch.allclose(whole.rho, step.rho, atol=1e-6)


def test_terminal_weight_scales_only_the_terminal_steps():
    cont = torch.tensor([[1.0, 1.0, 1.0, 0.0]])  # the last step is terminal (a collision)
    torch.testing.assert_close(terminal_weights(cont, 20.0), torch.tensor([[1.0, 1.0, 1.0, 20.0]]))
    logits = torch.tensor([[2.0, 1.0, 3.0, 4.0]])  # the head says "continues" at the collision
    plain = torch.nn.functional.binary_cross_entropy_with_logits(logits, cont, reduction="none")
    torch.testing.assert_close(continuation_nll(logits, cont), plain.mean())
    torch.testing.assert_close(continuation_nll(logits, cont, 20.0), (plain[0, :3].sum() + 20 * plain[0, 3]) / 4)
    pred, target = torch.zeros(1, 4), torch.tensor([[0.1, -0.1, 0.0, -5.0]])  # r_col missed at the collision
    torch.testing.assert_close(reward_mse(pred, target, cont), (target ** 2).mean())
    torch.testing.assert_close(reward_mse(pred, target, cont, 20.0), torch.tensor((0.02 + 20 * 25.0) / 4))
    m = model(terminal_weight=20.0)
    out = world_model_loss(m, batch(m.cfg), StyleSpace(), torch.Generator().manual_seed(0))
    assert torch.isfinite(out.total)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="terminal_weight"):
            get_preset("debug").override(terminal_weight=bad)


def test_motion_error_in_physical_units():
    from crispdrive.world_model.losses import motion_error

    target = torch.zeros(2, 3, 9)
    assert motion_error(target.clone(), target) == 0
    pred = target.clone()
    pred[..., 0] = 0.1  # 1 m/s too fast
    pred[..., 2] = 0.1  # the target point 2 m further right
    pred[..., 3:] = 5.0  # the command's one-hot is not compared
    assert motion_error(pred, target).item() == pytest.approx(1.0 + 4.0)
    mask = torch.zeros(2, 3)
    mask[0, 0] = 1.0
    pred[1] = 100.0  # a masked-out step counts for nothing
    assert motion_error(pred, target, mask).item() == pytest.approx(5.0)


def test_imagined_motion_term_reads_the_recorded_actions_and_trains_the_action_path():
    from crispdrive.world_model.losses import batch_measurements, imagined_motion_loss

    m = model(alpha_motion=2.0, motion_horizon=3)
    bt = batch(m.cfg, t=6)
    out = world_model_loss(m, bt, StyleSpace(), torch.Generator().manual_seed(0))
    assert "motion" in out.terms and out.terms["motion"] > 0 and torch.isfinite(out.total)
    torch.manual_seed(3)
    traj = m.observe_batch(bt)
    meas = batch_measurements(bt)
    torch.manual_seed(4)  # the imagined priors' noise
    a = imagined_motion_loss(m, traj, bt, meas, None, 3, torch.Generator().manual_seed(5))
    assert a is not None and torch.isfinite(a)
    # the term alone trains the recurrence the action enters (the ego branch) and the measurement head
    params = list(m.rssm.rec_ego.parameters()) + list(m.meas_head.parameters())
    grads = torch.autograd.grad(a, params, retain_graph=True, allow_unused=True)
    assert any(g is not None and g.abs().sum() > 0 for g in grads[:len(list(m.rssm.rec_ego.parameters()))])
    # the same draw again: the same term; other recorded actions in the imagined window: another term
    torch.manual_seed(4)
    b = imagined_motion_loss(m, traj, bt, meas, None, 3, torch.Generator().manual_seed(5))
    torch.testing.assert_close(a, b)
    other = dict(bt, prev_action=-bt["prev_action"])
    torch.manual_seed(4)
    c = imagined_motion_loss(m, traj, other, meas, None, 3, torch.Generator().manual_seed(5))
    assert not torch.allclose(a, c)
    # a window too short for one rollout gives no term; off by default, no term
    assert imagined_motion_loss(m, traj, bt, meas, None, 6) is None
    assert "motion" not in world_model_loss(model(), bt, StyleSpace(), torch.Generator().manual_seed(0)).terms


def test_imagined_motion_options_are_checked():
    with pytest.raises(ValueError, match="loss.alpha_motion"):
        get_preset("debug").override(alpha_motion=-1.0)
    with pytest.raises(ValueError, match="needs encoder.measurements=true"):
        get_preset("debug").override(alpha_motion=1.0, use_measurements=False)
    with pytest.raises(ValueError, match="needs seq_len >= motion_horizon \\+ 1"):
        get_preset("debug").override(alpha_motion=1.0, motion_horizon=8)
