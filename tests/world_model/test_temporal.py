"""Tests of the temporal refiners and the prior history (crispdrive.world_model.temporal)."""

from __future__ import annotations

import pytest
import torch

from crispdrive.world_model.temporal import (
    GATE_BIAS_INIT,
    TEMPORAL_KINDS,
    CrossAttentionRefiner,
    PriorHistory,
    TemporalOutput,
    TemporalRefiner,
    make_temporal,
)

D_EGO, D_ENV, M, B = 6, 10, 4, 5
D = D_EGO + D_ENV


def make(kind: str, seed: int = 0) -> TemporalRefiner:
    torch.manual_seed(seed)
    return make_temporal(kind, D_EGO, D_ENV, d_model=16, n_heads=2)


def inputs(seed: int = 1, b: int = B, m: int = M):
    g = torch.Generator().manual_seed(seed)
    z_ego = torch.randn(b, D_EGO, generator=g)
    z_env = torch.randn(b, D_ENV, generator=g)
    history = torch.randn(b, m, D, generator=g)
    # row 0: full history; row 1: first two padded; row 2: only the newest valid; row 3: none; others full
    mask = torch.ones(b, m, dtype=torch.bool)
    mask[1, :2] = False
    mask[2, :-1] = False
    mask[3] = False
    return z_ego, z_env, history, mask


@pytest.mark.parametrize("kind", TEMPORAL_KINDS)
def test_shapes(kind):
    mod = make(kind)
    assert isinstance(mod, TemporalRefiner) and mod.kind == kind
    out = mod(*inputs())
    assert isinstance(out, TemporalOutput)
    assert out.z_ego.shape == (B, D_EGO) and out.z_env.shape == (B, D_ENV)
    if kind == "gated_xattn":
        assert out.gate is not None and out.gate.shape == (B, D)
    else:
        assert out.gate is None
    assert torch.isfinite(out.z_ego).all() and torch.isfinite(out.z_env).all()


@pytest.mark.parametrize("kind", TEMPORAL_KINDS)
def test_masked_history_is_ignored(kind):
    mod = make(kind)
    z_ego, z_env, history, mask = inputs()
    out = mod(z_ego, z_env, history, mask)
    garbage = history.clone()
    garbage[~mask] = torch.randn(int((~mask).sum()), D) * 100.0
    garbage[1, 0] = float("nan")  # even NaN padding must not leak
    out2 = mod(z_ego, z_env, garbage, mask)
    assert torch.equal(out.z_ego, out2.z_ego) and torch.equal(out.z_env, out2.z_env)
    if kind != "none":  # and the valid entries do matter
        changed = history.clone()
        changed[mask] += 1.0
        out3 = mod(z_ego, z_env, changed, mask)
        assert not torch.allclose(out.z_env[mask.any(1)], out3.z_env[mask.any(1)])


@pytest.mark.parametrize("kind", TEMPORAL_KINDS)
def test_empty_history_returns_prior(kind):
    mod = make(kind)
    z_ego, z_env, history, mask = inputs()
    out = mod(z_ego, z_env, history, mask)
    assert torch.equal(out.z_ego[3], z_ego[3]) and torch.equal(out.z_env[3], z_env[3])  # row 3 has no history
    none = torch.zeros_like(mask)
    out = mod(z_ego, z_env, history, none)
    assert torch.equal(out.z_ego, z_ego) and torch.equal(out.z_env, z_env)
    if out.gate is not None:
        assert torch.equal(out.gate, torch.ones(B, D))
    out = mod(z_ego, z_env, history[:, :0], mask[:, :0])  # m = 0
    assert torch.equal(out.z_ego, z_ego) and torch.equal(out.z_env, z_env)


@pytest.mark.parametrize("kind", ["mean", "gru", "xattn", "gated_xattn"])
def test_no_nan_gradients_with_empty_rows(kind):
    mod = make(kind)
    z_ego, z_env, history, mask = inputs()
    z_ego.requires_grad_(True)
    out = mod(z_ego, z_env, history, mask)
    (out.z_ego.sum() + out.z_env.sum()).backward()
    assert torch.equal(z_ego.grad[3], torch.ones(D_EGO))  # identity for the row without history
    for p in mod.parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all()


def test_gated_output_is_convex_combination():
    mod = make("gated_xattn")
    z_ego, z_env, history, mask = inputs()
    mask[3] = True  # give every row a history, so the gate is in use everywhere
    out = mod(z_ego, z_env, history, mask)
    a_ego, a_env = mod.attend(z_ego, z_env, mod.encode(history.masked_fill(~mask[..., None], 0.0)), mask)
    for z, a, zt in ((z_ego, a_ego, out.z_ego), (z_env, a_env, out.z_env)):
        lo, hi = torch.minimum(z, a), torch.maximum(z, a)
        assert (zt >= lo - 1e-6).all() and (zt <= hi + 1e-6).all()
    assert ((out.gate > 0) & (out.gate < 1)).all()
    # the gate starts close to the raw prior: φ's last bias is +2
    assert mod.phi_ego[-1].bias.detach().eq(GATE_BIAS_INIT).all()
    assert out.gate.mean() > 0.75


def test_xattn_is_residual():
    mod = make("xattn")
    assert isinstance(mod, CrossAttentionRefiner)
    z_ego, z_env, history, mask = inputs()
    out = mod(z_ego, z_env, history, mask)
    a_ego, a_env = mod.attend(z_ego, z_env, mod.encode(history), mask | ~mask.any(1, keepdim=True))
    keep = mask.any(1)
    torch.testing.assert_close(out.z_ego[keep], (z_ego + a_ego)[keep])
    torch.testing.assert_close(out.z_env[keep], (z_env + a_env)[keep])


@pytest.mark.parametrize("kind", TEMPORAL_KINDS)
def test_an_encoded_history_gives_the_same_refinement(kind):
    # a rollout keeps its history encoded (each entry projected once, when pushed): the same function as forward
    mod = make(kind)
    z_ego, z_env, history, mask = inputs()
    out = mod(z_ego, z_env, history, mask)
    garbage = history.clone()
    garbage[~mask] = float("nan")  # padding encoded from NaN must not leak either
    enc = mod.encode(garbage)
    assert enc.shape == (B, M, mod.entry_dim)
    out2 = mod.refine_encoded(z_ego, z_env, enc, mask)
    torch.testing.assert_close(out2.z_ego, out.z_ego, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(out2.z_env, out.z_env, rtol=1e-6, atol=1e-6)
    if out.gate is not None:
        torch.testing.assert_close(out2.gate, out.gate, rtol=1e-6, atol=1e-6)
    # pushing encoded entries step by step gives the encoded windows
    hist = PriorHistory(M, mod.entry_dim)
    buf, m = hist.init(B)
    for k in range(M):
        buf, m = hist.push(buf, m, mod.encode(history[:, k]))
    torch.testing.assert_close(buf, mod.encode(history))
    with pytest.raises(ValueError, match="history"):
        mod.refine_encoded(z_ego, z_env, history[..., :-1] if mod.entry_dim == D else history[..., :3], mask)


def test_mean_equals_mean_of_valid_entries():
    mod = make("mean")
    z_ego, z_env, history, mask = inputs()
    out = mod(z_ego, z_env, history, mask)
    s = mod.psi(history[1, 2:]).mean(0)
    torch.testing.assert_close(out.z_ego[1], z_ego[1] + mod.out_ego(s))


def test_gru_position_of_padding_does_not_matter():
    mod = make("gru")
    z_ego, z_env, history, mask = inputs()
    # same valid entries, padding moved to the end: the GRU steps only at valid entries
    h2 = history.clone()
    m2 = mask.clone()
    h2[1] = torch.cat([history[1, 2:], history[1, :2]])
    m2[1] = torch.tensor([True, True, False, False])
    a = mod(z_ego, z_env, history, mask)
    b = mod(z_ego, z_env, h2, m2)
    torch.testing.assert_close(a.z_env[1], b.z_env[1])


@pytest.mark.parametrize("kind", ["mean", "gru", "xattn", "gated_xattn"])
def test_trains(kind):
    """Adam steps on a toy target (the refined state should equal the mean of the valid history) reduce the loss."""
    mod = make(kind)
    z_ego, z_env, history, mask = inputs(b=32)
    mask[3] = True
    w = mask.float()[..., None]
    target = (history * w).sum(1) / w.sum(1)
    opt = torch.optim.Adam(mod.parameters(), lr=1e-2)

    def loss_fn():
        out = mod(z_ego, z_env, history, mask)
        return ((torch.cat([out.z_ego, out.z_env], -1) - target) ** 2).mean()

    first = loss_fn().item()
    for _ in range(40):
        opt.zero_grad()
        loss_fn().backward()
        opt.step()
    assert loss_fn().item() < 0.7 * first


def test_none_has_no_parameters():
    mod = make("none")
    assert list(mod.parameters()) == []
    z_ego, z_env, history, mask = inputs()
    out = mod(z_ego, z_env, history, mask)
    assert out.z_ego is z_ego and out.z_env is z_env


@pytest.mark.parametrize(
    "bad, name",
    [
        (lambda a: (a[0][:, :-1], a[1], a[2], a[3]), "z_ego"),
        (lambda a: (a[0], a[1][:-1], a[2], a[3]), "z_env"),
        (lambda a: (a[0], a[1], a[2][..., :-1], a[3]), "history"),
        (lambda a: (a[0], a[1], a[2], a[3][:, :-1]), "history_mask"),
        (lambda a: (a[0], a[1], a[2], a[3].float()), "history_mask"),
    ],
)
@pytest.mark.parametrize("kind", ["none", "gated_xattn"])
def test_bad_shapes_raise(kind, bad, name):
    mod = make(kind)
    with pytest.raises(ValueError, match=name):
        mod(*bad(inputs()))


def test_unknown_kind_and_bad_heads():
    with pytest.raises(ValueError, match="unknown temporal kind"):
        make_temporal("lstm", D_EGO, D_ENV)
    with pytest.raises(ValueError, match="divisible"):
        make_temporal("xattn", D_EGO, D_ENV, d_model=15, n_heads=2)


def test_prior_history_rolls_and_is_pure():
    ph = PriorHistory(3, 2)
    buf, mask = ph.init(2)
    assert buf.shape == (2, 3, 2) and mask.shape == (2, 3) and not mask.any()
    zs = [torch.full((2, 2), float(i)) for i in range(5)]
    for i, z in enumerate(zs):
        old_buf, old_mask = buf.clone(), mask.clone()
        nb, nm = ph.push(buf, mask, z)
        assert torch.equal(buf, old_buf) and torch.equal(mask, old_mask)  # inputs untouched
        buf, mask = nb, nm
        assert torch.equal(buf[:, -1], z)  # newest last
        assert mask.sum(1).tolist() == [min(i + 1, 3)] * 2
    assert buf[0, :, 0].tolist() == [2.0, 3.0, 4.0]  # oldest dropped, oldest first
    buf, mask = ph.reset(buf, mask, torch.tensor([True, False]))
    assert not mask[0].any() and mask[1].all() and buf[0].eq(0).all()
    with pytest.raises(ValueError, match="z"):
        ph.push(buf, mask, torch.zeros(2, 3))
    with pytest.raises(ValueError, match="buffer"):
        ph.push(buf[:, :2], mask, torch.zeros(2, 2))


def test_prior_history_windows_match_rolling_pushes():
    T, b, m, dim = 9, 3, 4, 2
    seq = torch.randn(T, b, dim)
    is_first = torch.zeros(T, b, dtype=torch.bool)
    is_first[0] = True
    is_first[5, 1] = True  # a new episode starts at step 5 in batch row 1
    ph = PriorHistory(m, dim)
    hist, mask = ph.windows(seq, is_first)
    assert hist.shape == (T, b, m, dim) and mask.shape == (T, b, m)
    buf, bm = ph.init(b)
    for t in range(T):
        buf, bm = ph.reset(buf, bm, is_first[t])
        assert torch.equal(mask[t], bm), t
        assert torch.equal(hist[t], buf), t
        buf, bm = ph.push(buf, bm, seq[t])


def test_refine_with_rollout_history_end_to_end():
    mod = make("gated_xattn")
    ph = PriorHistory(M, D)
    buf, mask = ph.init(2)
    for _ in range(M + 2):
        z = torch.randn(2, D)
        out = mod(z[:, :D_EGO], z[:, D_EGO:], buf, mask)
        buf, mask = ph.push(buf, mask, z)
        assert out.z_env.shape == (2, D_ENV)


@pytest.mark.parametrize("kind", ["xattn", "gated_xattn"])
def test_small_batch_inference_on_composed_weights_is_the_same_function(kind):
    """With gradients off and few rows the attention variants run on weights composed from their parameters
    (issue 25): the same outputs to float rounding — masked, empty and NaN-padded rows included — and the composed
    weights follow every change of a parameter."""
    mod = make(kind)
    z_ego, z_env, history, mask = inputs()
    history[~mask] = float("nan")
    with torch.enable_grad():
        ref_enc = mod.encode(history)
        ref = mod.refine_encoded(z_ego, z_env, ref_enc, mask)
    with torch.no_grad():
        enc = mod.encode(history)
        out = mod.refine_encoded(z_ego, z_env, enc, mask)
    valid = mask[..., None].expand_as(enc)
    torch.testing.assert_close(enc[valid], ref_enc[valid], rtol=1e-5, atol=1e-5)
    for name in ("z_ego", "z_env", "gate"):
        if getattr(ref, name) is not None:
            torch.testing.assert_close(getattr(out, name), getattr(ref, name).detach(), rtol=1e-5, atol=1e-5)
    assert torch.equal(out.z_ego[3], z_ego[3])  # no valid history: the raw prior, bit for bit
    # an optimiser step changes the parameters: the next inference call composes them again
    opt = torch.optim.SGD(mod.parameters(), lr=0.5)
    mod.refine_encoded(z_ego, z_env, mod.encode(history.nan_to_num()), mask).z_env.square().sum().backward()
    opt.step()
    with torch.enable_grad():
        ref2 = mod.refine_encoded(z_ego, z_env, mod.encode(history), mask)
    with torch.no_grad():
        out2 = mod.refine_encoded(z_ego, z_env, mod.encode(history), mask)
    assert not torch.allclose(out2.z_env, out.z_env)
    torch.testing.assert_close(out2.z_env, ref2.z_env.detach(), rtol=1e-5, atol=1e-5)
