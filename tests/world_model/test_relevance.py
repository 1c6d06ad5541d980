"""Tests of the relevance decomposition, its loss and the decision representation
(crispdrive.world_model.relevance)."""

from __future__ import annotations

import math

import pytest
import torch

from crispdrive.world_model.relevance import (
    RELEVANCE_KINDS,
    DecomposedRelevance,
    RelevanceModule,
    RelevanceOutput,
    decision_representation,
    make_relevance,
    relevance_bce,
)

D_EGO, N_REG, D_REG, D_OUT, B = 8, 16, 3, 12, 4
D_ENV = N_REG * D_REG


def make(kind: str, seed: int = 0, **kw) -> RelevanceModule:
    torch.manual_seed(seed)
    return make_relevance(kind, D_EGO, N_REG, D_REG, d_out=D_OUT, **kw)


def inputs(seed: int = 1, b: int = B):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, D_EGO, generator=g), torch.randn(b, D_ENV, generator=g)


@pytest.mark.parametrize("kind", RELEVANCE_KINDS)
def test_shapes(kind):
    mod = make(kind)
    assert isinstance(mod, RelevanceModule) and mod.kind == kind
    out = mod(*inputs())
    assert isinstance(out, RelevanceOutput)
    assert out.z_r.shape == (B, D_OUT)
    assert out.attention.shape == (B, N_REG)
    torch.testing.assert_close(out.attention.sum(-1), torch.ones(B))
    if kind == "decomposed":
        for t in (out.z_n,):
            assert t.shape == (B, D_OUT)
        for t in (out.rho, out.xi, out.w_r, out.w_n):
            assert t.shape == (B, N_REG)
    else:
        assert out.z_n is None and out.rho is None and out.xi is None and out.w_r is None and out.w_n is None
    if kind in ("undivided", "split"):
        assert torch.equal(out.attention, torch.full((B, N_REG), 1.0 / N_REG))


def test_default_grid_is_8x8():
    mod = make_relevance("decomposed", d_ego=8, n_reg=64, d_reg=2)
    out = mod(torch.randn(3, 8), torch.randn(3, 128))
    assert out.rho.shape == (3, 64)


def test_decomposed_ranges_and_normalisation():
    mod = make("decomposed")
    out = mod(*inputs(b=64))
    assert (out.xi >= 0).all() and (out.xi <= 1).all()
    assert (out.rho > 0).all() and (out.rho < 1).all()
    torch.testing.assert_close(out.w_r.sum(-1), torch.ones(64), atol=1e-4, rtol=0)
    torch.testing.assert_close(out.w_n.sum(-1), torch.ones(64), atol=1e-4, rtol=0)
    assert (out.w_r >= 0).all() and (out.w_n >= 0).all()


def test_decomposed_matches_hand_computation():
    mod: DecomposedRelevance = make("decomposed", kappa=0.4, tau_s=0.2)
    z_ego, z_env = inputs()
    out = mod(z_ego, z_env)
    regions = z_env.view(B, N_REG, D_REG)
    for b in range(B):
        q = mod.w_q.weight @ z_ego[b]
        k = regions[b] @ mod.w_k.weight.T
        a = torch.softmax(k @ q / math.sqrt(D_OUT), 0)
        u = mod.w_s_ego.weight @ z_ego[b]
        v = regions[b] @ mod.w_s_env.weight.T
        xi = 0.5 * ((v @ u) / (u.norm() * v.norm(dim=1) + 1e-6) + 1)
        rho = torch.sigmoid((xi - 0.4) / 0.2)
        wr = a * rho / ((a * rho).sum() + 1e-6)
        wn = a * (1 - rho) / ((a * (1 - rho)).sum() + 1e-6)
        vals = mod.w_v(regions[b])
        torch.testing.assert_close(out.attention[b], a)
        torch.testing.assert_close(out.xi[b], xi)
        torch.testing.assert_close(out.rho[b], rho)
        torch.testing.assert_close(out.z_r[b], wr @ vals)
        torch.testing.assert_close(out.z_n[b], wn @ vals)


@pytest.mark.parametrize("kind", RELEVANCE_KINDS[1:])  # undivided's MLP sees the flattened map, not a set
def test_permutation_equivariance(kind):
    mod = make(kind)
    z_ego, z_env = inputs()
    perm = torch.randperm(N_REG, generator=torch.Generator().manual_seed(3))
    permuted = z_env.view(B, N_REG, D_REG)[:, perm].reshape(B, D_ENV)
    a, b = mod(z_ego, z_env), mod(z_ego, permuted)
    for name in ("attention", "rho", "xi", "w_r", "w_n"):
        x, y = getattr(a, name), getattr(b, name)
        if x is not None:
            torch.testing.assert_close(y, x[:, perm], msg=name)
    torch.testing.assert_close(a.z_r, b.z_r)
    if a.z_n is not None:
        torch.testing.assert_close(a.z_n, b.z_n)


def test_changing_a_region_changes_its_weight():
    mod = make("decomposed")
    z_ego, z_env = inputs()
    a = mod(z_ego, z_env)
    regions = z_env.view(B, N_REG, D_REG).clone()
    regions[:, [2, 5]] = regions[:, [5, 2]]  # swap two regions' content: their weights swap, the rest stay
    b = mod(z_ego, regions.reshape(B, D_ENV))
    torch.testing.assert_close(b.rho[:, 2], a.rho[:, 5])
    torch.testing.assert_close(b.attention[:, 5], a.attention[:, 2])
    other = [j for j in range(N_REG) if j not in (2, 5)]
    torch.testing.assert_close(b.rho[:, other], a.rho[:, other])
    regions[:, 7] = regions[:, 7] * -3.0 + 1.0  # new content for region 7 alone
    c = mod(z_ego, regions.reshape(B, D_ENV))
    assert not torch.allclose(c.rho[:, 7], b.rho[:, 7])
    assert not torch.allclose(c.attention[:, 7], b.attention[:, 7])
    torch.testing.assert_close(c.rho[:, other[:3]], b.rho[:, other[:3]])


def test_relevance_bce_hand_value_and_safety():
    rho = torch.tensor([[0.9, 0.2], [0.5, 0.7]])
    y = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    expect = -(math.log(0.9) + math.log(0.8) + math.log(0.5) + math.log(0.7)) / 4
    assert relevance_bce(rho, y).item() == pytest.approx(expect, rel=1e-6)
    mask = torch.tensor([[True, False], [False, True]])
    assert relevance_bce(rho, y, mask).item() == pytest.approx(-(math.log(0.9) + math.log(0.7)) / 2, rel=1e-6)
    assert relevance_bce(rho, y, torch.zeros_like(mask)).item() == 0.0
    # finite at ρ ∈ {0, 1}, with finite gradients
    hard = torch.tensor([[0.0, 1.0, 0.0, 1.0]], requires_grad=True)
    loss = relevance_bce(hard, torch.tensor([[0.0, 1.0, 1.0, 0.0]]))
    assert torch.isfinite(loss) and loss.item() == pytest.approx(-math.log(1e-6) / 2, rel=1e-3)
    loss.backward()
    assert torch.isfinite(hard.grad).all()
    # matches torch's BCE away from the clamp; any leading shape
    r = torch.rand(3, 2, 5) * 0.98 + 0.01
    t = (torch.rand(3, 2, 5) > 0.5).float()
    torch.testing.assert_close(relevance_bce(r, t), torch.nn.functional.binary_cross_entropy(r, t))


def test_relevance_bce_bad_inputs():
    with pytest.raises(ValueError, match="labels"):
        relevance_bce(torch.rand(2, 4), torch.zeros(2, 3))
    with pytest.raises(ValueError, match="mask"):
        relevance_bce(torch.rand(2, 4), torch.zeros(2, 4), torch.ones(4, dtype=torch.bool))
    with pytest.raises(ValueError, match="labels"):
        relevance_bce(torch.rand(2, 4), torch.full((2, 4), 2.0))


def test_decomposed_trains_rho_to_labels():
    mod = make("decomposed")
    z_ego, z_env = inputs(b=32)
    labels = (z_env.view(32, N_REG, D_REG)[..., 0] > 0).float()  # learnable from each region's content
    opt = torch.optim.Adam(mod.parameters(), lr=2e-2)
    first = relevance_bce(mod(z_ego, z_env).rho, labels).item()
    for _ in range(40):
        opt.zero_grad()
        relevance_bce(mod(z_ego, z_env).rho, labels).backward()
        opt.step()
    assert relevance_bce(mod(z_ego, z_env).rho, labels).item() < 0.7 * first


@pytest.mark.parametrize("kind", RELEVANCE_KINDS)
def test_every_variant_trains(kind):
    mod = make(kind)
    z_ego, z_env = inputs(b=32)
    target = torch.randn(32, D_OUT, generator=torch.Generator().manual_seed(5)) * 0.3
    opt = torch.optim.Adam(mod.parameters(), lr=1e-2)

    def loss_fn():
        out = mod(z_ego, z_env)
        loss = ((out.z_r - target) ** 2).mean()
        if out.z_n is not None:
            loss = loss + ((out.z_n + target) ** 2).mean()
        return loss

    first = loss_fn().item()
    for _ in range(40):
        opt.zero_grad()
        loss_fn().backward()
        opt.step()
    assert loss_fn().item() < 0.8 * first


@pytest.mark.parametrize(
    "args, name",
    [
        ((torch.randn(B, D_EGO + 1), torch.randn(B, D_ENV)), "z_ego"),
        ((torch.randn(B, D_EGO), torch.randn(B, D_ENV - 1)), "z_env"),
        ((torch.randn(B, D_EGO), torch.randn(B + 1, D_ENV)), "z_env"),
        ((torch.randn(B, 2, D_EGO), torch.randn(B, D_ENV)), "z_ego"),
    ],
)
@pytest.mark.parametrize("kind", RELEVANCE_KINDS)
def test_bad_shapes_raise(kind, args, name):
    with pytest.raises(ValueError, match=name):
        make(kind)(*args)


def test_bad_config():
    with pytest.raises(ValueError, match="unknown relevance kind"):
        make_relevance("soft", D_EGO, N_REG, D_REG)
    with pytest.raises(ValueError, match="kappa"):
        make_relevance("decomposed", D_EGO, N_REG, D_REG, kappa=1.5)
    with pytest.raises(ValueError, match="tau_s"):
        make_relevance("decomposed", D_EGO, N_REG, D_REG, tau_s=0.0)


# ---------------------------------------------------------------- decision representation (eq. et_method)

T, D = 7, 6


def seqs(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return tuple(torch.randn(T, B, D, generator=g) for _ in range(3))


def test_decision_representation_matches_loop():
    ego, zr, zn = seqs()
    e = decision_representation(ego, zr, zn)
    assert e.shape == (T, B, D)
    for k in range(T):
        for b in range(B):
            q, r, n = ego[k, b], zr[: k + 1, b], zn[: k + 1, b]
            wr = torch.softmax(r @ q / math.sqrt(D), 0)
            sp = torch.nn.functional.softplus(n @ q / math.sqrt(D))
            wn = sp / sp.sum()
            torch.testing.assert_close(e[k, b], wr @ r + wn @ n + q)
    e_no_n = decision_representation(ego, zr, None)
    torch.testing.assert_close(e_no_n[0], zr[0] + ego[0])  # the first step attends to itself only


@pytest.mark.parametrize("with_n", [True, False])
def test_decision_representation_last_only_is_the_last_row(with_n):
    # imagination computes only its newest step's e~ (WorldModel.decide_last): the last row of the full result
    ego, zr, zn = seqs()
    zn = zn if with_n else None
    for t in range(1, T + 1):
        full = decision_representation(ego[:t], zr[:t], None if zn is None else zn[:t])
        last = decision_representation(ego[t - 1:t], zr[:t], None if zn is None else zn[:t], last_only=True)
        assert last.shape == (1, B, D)
        torch.testing.assert_close(last[0], full[-1], rtol=1e-6, atol=1e-6)
    valid = torch.ones(T, B, dtype=torch.bool)
    valid[:2, 0] = False  # a padded window
    full = decision_representation(ego, zr, zn, valid=valid)
    torch.testing.assert_close(decision_representation(ego, zr, zn, valid=valid, last_only=True)[0], full[-1],
                               rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("kind", ["split", "attention"])
def test_pooled_variants_match_the_projected_regions(kind):
    # the region projections are never formed (scores and values reassociated): the same numbers as forming them
    mod = make(kind)
    z_ego, z_env = inputs()
    out = mod(z_ego, z_env)
    regions = z_env.view(B, N_REG, D_REG)
    vals = mod.w_v(regions)  # (B, N, d_out), formed
    if kind == "split":
        torch.testing.assert_close(out.z_r, vals.mean(1))
        return
    k = mod.w_k(regions)
    a = torch.softmax(torch.einsum("bd,bnd->bn", mod.w_q(z_ego), k) / math.sqrt(D_OUT), -1)
    torch.testing.assert_close(out.attention, a)
    torch.testing.assert_close(out.z_r, torch.einsum("bn,bnd->bd", a, vals))


@pytest.mark.parametrize("with_n", [True, False])
def test_decision_representation_is_causal(with_n):
    ego, zr, zn = seqs()
    zn = zn if with_n else None
    e = decision_representation(ego, zr, zn)
    g = torch.Generator().manual_seed(9)
    for k in range(T - 1):
        pe, pr = ego.clone(), zr.clone()
        pe[k + 1:] = torch.randn(T - k - 1, B, D, generator=g) * 50
        pr[k + 1:] = torch.randn(T - k - 1, B, D, generator=g) * 50
        pn = None
        if zn is not None:
            pn = zn.clone()
            pn[k + 1:] = torch.randn(T - k - 1, B, D, generator=g) * 50
        e2 = decision_representation(pe, pr, pn)
        assert torch.equal(e2[: k + 1], e[: k + 1]), k
        assert not torch.allclose(e2[k + 1:], e[k + 1:])


def test_decision_representation_causal_gradients():
    ego, zr, zn = (x.clone().requires_grad_(True) for x in seqs())
    e = decision_representation(ego, zr, zn)
    for k in range(T):
        grads = torch.autograd.grad(e[k].sum(), (ego, zr, zn), retain_graph=True)
        for gr in grads:
            assert gr[k + 1:].abs().sum().item() == 0.0, k
            assert gr[: k + 1].abs().sum().item() > 0.0, k


def test_decision_representation_lognorm_is_bounded():
    ego, zr, zn = seqs()
    big = (ego * 1e3).requires_grad_(True)  # huge scores of both signs (softplus underflows to 0 below −104)
    zn = zn.clone().requires_grad_(True)
    e = decision_representation(big, torch.zeros_like(zr), zn)
    n_term = e - big
    lo = torch.cummin(zn, 0).values
    hi = torch.cummax(zn, 0).values
    assert torch.isfinite(e).all()
    assert (n_term >= lo - 1e-2).all() and (n_term <= hi + 1e-2).all()  # still a convex combination
    e.sum().backward()
    assert torch.isfinite(big.grad).all() and torch.isfinite(zn.grad).all()


def test_decision_representation_trains():
    ego, zr, zn = seqs()
    proj = torch.nn.Linear(D, D)
    target = torch.randn(T, B, D, generator=torch.Generator().manual_seed(4))
    opt = torch.optim.Adam(proj.parameters(), lr=2e-2)

    def loss_fn():
        return ((decision_representation(proj(ego), zr, zn) - target) ** 2).mean()

    first = loss_fn().item()
    for _ in range(40):
        opt.zero_grad()
        loss_fn().backward()
        opt.step()
    assert loss_fn().item() < 0.8 * first


def test_decision_representation_bad_shapes():
    ego, zr, zn = seqs()
    with pytest.raises(ValueError, match="z_r_seq"):
        decision_representation(ego, zr[..., :-1], zn)  # d(z_r) != d(z_ego)
    with pytest.raises(ValueError, match="z_n_seq"):
        decision_representation(ego, zr, zn[:-1])
    with pytest.raises(ValueError, match="z_ego_seq"):
        decision_representation(ego[0], zr, zn)


def test_invalid_padding_steps_change_nothing_of_the_valid_steps():
    """A fixed-size window padded with garbage in its oldest slots (the exported agent's, crispdrive.deploy) gives
    the valid steps the same e~ as the window without the padding; per-batch masks too."""
    ego, zr, zn = seqs(3)
    pad = 3
    junk = tuple(torch.randn(pad, B, D) * 50 for _ in range(3))
    padded = [torch.cat([j, x]) for j, x in zip(junk, (ego, zr, zn))]
    valid = torch.arange(pad + T) >= pad
    e = decision_representation(*padded, valid=valid)
    assert torch.allclose(e[pad:], decision_representation(ego, zr, zn), atol=1e-6)
    assert torch.isfinite(e).all()  # an invalid step attends to itself: no empty softmax
    assert not torch.allclose(decision_representation(*padded)[pad:], e[pad:], atol=1e-3)  # the mask matters
    per_b = valid[:, None].expand(pad + T, B).clone()
    per_b[pad - 1, 0] = True  # batch 0 sees one padding step more
    e_b = decision_representation(*padded, valid=per_b)
    assert torch.allclose(e_b[:, 1:], e[:, 1:], atol=1e-6) and not torch.allclose(e_b[pad:, 0], e[pad:, 0], atol=1e-3)
    with pytest.raises(ValueError, match=r"valid must be a bool tensor of shape \(10,\)"):
        decision_representation(*padded, valid=valid.float())
