"""Advantage/loss functions (GAE, PPO, GRPO, k3) and the Beta action distribution."""

from __future__ import annotations

import math

import pytest
import torch

from crispdrive.policy.distributions import BetaAction
from crispdrive.policy.losses import (
    discounted_return,
    gae,
    grpo_loss,
    group_normalise,
    kl_estimator_k3,
    normalise_advantages,
    ppo_policy_loss,
    value_loss,
)


# ----------------------------------------------------------------------------------------------------------- GAE
def _naive_gae(r, v, boot, c, gamma, lam):
    """O(T^2): A_t = sum_l (prod_{k=t}^{t+l-1} gamma lam c_k) delta_{t+l}."""
    T, B = r.shape
    nv = torch.cat([v[1:], boot[None]])
    delta = r + gamma * c * nv - v
    adv = torch.zeros_like(r)
    for t in range(T):
        w = torch.ones(B, dtype=r.dtype)
        for l in range(t, T):
            adv[t] += w * delta[l]
            w = w * gamma * lam * c[l]
    return adv


def test_gae_hand_computed_three_steps():
    r = torch.tensor([[1.0], [2.0], [3.0]])
    v = torch.tensor([[0.5], [1.0], [1.5]])
    adv, ret = gae(r, v, torch.tensor([2.0]), torch.ones(3, 1), gamma=0.9, lam=0.8)
    # delta = [1 + .9*1 - .5, 2 + .9*1.5 - 1, 3 + .9*2 - 1.5] = [1.4, 2.35, 3.3]; gamma*lam = 0.72
    expected = torch.tensor([[1.4 + 0.72 * (2.35 + 0.72 * 3.3)], [2.35 + 0.72 * 3.3], [3.3]])
    torch.testing.assert_close(adv, expected)
    torch.testing.assert_close(ret, expected + v)


def test_gae_matches_naive_reference():
    g = torch.Generator().manual_seed(0)
    T, B = 9, 4
    r, v = torch.randn(T, B, generator=g, dtype=torch.float64), torch.randn(T, B, generator=g, dtype=torch.float64)
    boot = torch.randn(B, generator=g, dtype=torch.float64)
    c = torch.rand(T, B, generator=g, dtype=torch.float64)
    c[3, 1] = 0.0
    adv, ret = gae(r, v, boot, c, gamma=0.97, lam=0.9)
    torch.testing.assert_close(adv, _naive_gae(r, v, boot, c, 0.97, 0.9))
    torch.testing.assert_close(ret, adv + v)


def test_gae_lambda_one_is_discounted_return_minus_value():
    g = torch.Generator().manual_seed(1)
    T, B, gamma = 6, 3, 0.95
    r, v, boot = torch.randn(T, B, generator=g), torch.randn(T, B, generator=g), torch.randn(B, generator=g)
    adv, ret = gae(r, v, boot, torch.ones(T, B), gamma=gamma, lam=1.0)
    for b in range(B):
        for t in range(T):
            G = discounted_return(r[t:, b], gamma) + gamma ** (T - t) * boot[b]
            torch.testing.assert_close(ret[t, b], G, rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(adv[t, b], G - v[t, b], rtol=1e-5, atol=1e-5)


def test_gae_continue_zero_cuts_bootstrap():
    r, v = torch.randn(4, 2), torch.randn(4, 2)
    c = torch.ones(4, 2)
    c[-1] = 0.0
    a1, _ = gae(r, v, torch.zeros(2), c, 0.99, 0.95)
    a2, _ = gae(r, v, torch.full((2,), 100.0), c, 0.99, 0.95)
    torch.testing.assert_close(a1, a2)
    torch.testing.assert_close(a1[-1], r[-1] - v[-1])
    # A mid-trajectory termination isolates earlier steps from later rewards.
    c = torch.ones(4, 2)
    c[1] = 0.0
    r2 = r.clone()
    r2[2:] += 50.0
    torch.testing.assert_close(gae(r, v, torch.zeros(2), c, 0.99, 0.95)[0][:2],
                               gae(r2, v, torch.zeros(2), c, 0.99, 0.95)[0][:2])


def test_gae_shape_errors_name_argument():
    with pytest.raises(ValueError, match=r"rewards \(T,B\)=\(5,3\) but values has shape \(5, 4\)"):
        gae(torch.zeros(5, 3), torch.zeros(5, 4), torch.zeros(3), torch.ones(5, 3), 0.99, 0.95)
    with pytest.raises(ValueError, match="bootstrap"):
        gae(torch.zeros(5, 3), torch.zeros(5, 3), torch.zeros(4), torch.ones(5, 3), 0.99, 0.95)
    with pytest.raises(ValueError, match="continues"):
        gae(torch.zeros(5, 3), torch.zeros(5, 3), torch.zeros(3), torch.full((5, 3), 2.0), 0.99, 0.95)
    with pytest.raises(ValueError, match="gamma"):
        gae(torch.zeros(5, 3), torch.zeros(5, 3), torch.zeros(3), torch.ones(5, 3), 1.5, 0.95)


# ----------------------------------------------------------------------------------------------------------- PPO
def test_ppo_at_ratio_one_is_minus_mean_advantage():
    adv = torch.randn(32)
    logp = torch.randn(32)
    loss, stats = ppo_policy_loss(logp, logp, adv, 0.2)
    torch.testing.assert_close(loss, -adv.mean())
    assert stats["clip_frac"] == 0.0 and abs(stats["approx_kl"]) < 1e-7


@pytest.mark.parametrize(
    "ratio, a, grad_zero",
    [(1.5, 1.0, True), (1.1, 1.0, False), (0.5, -1.0, True), (0.9, -1.0, False),
     (1.5, -1.0, False), (0.5, 1.0, False)],  # the pessimistic side is never clipped
)
def test_ppo_clipping_gradient(ratio, a, grad_zero):
    logp_old = torch.zeros(1)
    logp_new = torch.full((1,), math.log(ratio), requires_grad=True)
    loss, stats = ppo_policy_loss(logp_new, logp_old, torch.tensor([a]), 0.2)
    loss.backward()
    assert (logp_new.grad.abs().item() == 0.0) == grad_zero
    assert stats["clip_frac"] == (1.0 if abs(ratio - 1) > 0.2 else 0.0)
    expected = -min(ratio * a, min(max(ratio, 0.8), 1.2) * a)
    assert loss.item() == pytest.approx(expected, rel=1e-6)


def test_ppo_shape_mismatch():
    with pytest.raises(ValueError, match="adv"):
        ppo_policy_loss(torch.zeros(4), torch.zeros(4), torch.zeros(5), 0.2)


def test_value_loss_plain_and_clipped():
    v, t = torch.tensor([1.0, 2.0]), torch.tensor([0.0, 0.0])
    assert value_loss(v, t).item() == pytest.approx(0.5 * (1 + 4) / 2)
    v_old = torch.tensor([0.0, 2.0])
    # v_clip = [0.1, 2.0]; max((1,4),(0.01,4)) = (1,4): unchanged here
    assert value_loss(v, t, v_old, 0.1).item() == pytest.approx(2.5 / 2)
    # pred moved towards target beyond clip: clipped term dominates
    v_pred = torch.tensor([0.0], requires_grad=True)
    loss = value_loss(v_pred, torch.tensor([0.0]), torch.tensor([1.0]), 0.2)
    assert loss.item() == pytest.approx(0.5 * 0.8**2)
    loss.backward()
    assert v_pred.grad.item() == 0.0
    with pytest.raises(ValueError, match="v_old"):
        value_loss(v, t, v_old=v_old)


def test_normalise_advantages():
    a = torch.randn(7, 5) * 3 + 2
    n = normalise_advantages(a)
    assert abs(n.mean().item()) < 1e-6 and n.std(correction=0).item() == pytest.approx(1.0, abs=1e-5)


# ----------------------------------------------------------------------------------------------------------- GRPO
def test_discounted_return():
    r = torch.tensor([1.0, 2.0, 3.0])
    assert discounted_return(r, 0.5).item() == pytest.approx(1 + 1 + 0.75)
    with pytest.raises(ValueError, match="rewards"):
        discounted_return(torch.zeros(2, 2), 0.9)


def test_group_normalise_population_std():
    G = torch.randn(8, generator=torch.Generator().manual_seed(3), dtype=torch.float64) * 5 + 10
    n, zero = group_normalise(G)
    assert not zero
    assert abs(n.mean().item()) < 1e-9
    assert n.std(correction=0).item() == pytest.approx(1.0, abs=1e-5)
    assert n.std(correction=1).item() > 1.0 + 1e-3  # it is the population, not the sample, std
    n2, _ = group_normalise(torch.tensor([0.0, 2.0]))
    torch.testing.assert_close(n2, torch.tensor([-1.0, 1.0]) / (1 + 1e-6))


def test_group_normalise_zero_variance_and_validation():
    n, zero = group_normalise(torch.full((4,), 1234.5))
    assert zero and torch.equal(n, torch.zeros(4))
    for bad in (torch.tensor([1.0]), torch.zeros(2, 2), torch.tensor([1.0, float("nan")]), torch.tensor([0.0, math.inf])):
        with pytest.raises(ValueError, match="returns"):
            group_normalise(bad)


def test_grpo_equals_ppo_without_kl_and_kl_increases_loss():
    g = torch.Generator().manual_seed(4)
    lp_new, lp_old = torch.randn(64, generator=g) * 0.3, torch.randn(64, generator=g) * 0.3
    adv, kl = torch.randn(64, generator=g), torch.rand(64, generator=g)
    l0, s0 = grpo_loss(lp_new, lp_old, adv, kl, 0.2, 0.0)
    lp, sp = ppo_policy_loss(lp_new, lp_old, adv, 0.2)
    torch.testing.assert_close(l0, lp)
    assert s0["clip_frac"] == sp["clip_frac"] and s0["approx_kl_old"] == pytest.approx(sp["approx_kl"])
    assert s0["kl"] == pytest.approx(kl.mean().item())
    l1, _ = grpo_loss(lp_new, lp_old, adv, kl, 0.2, 0.1)
    assert l1.item() > l0.item()
    assert l1.item() - l0.item() == pytest.approx(0.1 * kl.mean().item(), rel=1e-5)
    with pytest.raises(ValueError, match="kl_to_ref"):
        grpo_loss(lp_new, lp_old, adv, kl[:3], 0.2, 0.1)


def test_k3_nonnegative_and_unbiased_for_beta():
    g = torch.Generator().manual_seed(5)
    assert torch.all(kl_estimator_k3(torch.randn(1000, generator=g) * 3, torch.randn(1000, generator=g) * 3) >= 0)
    assert torch.all(kl_estimator_k3(torch.zeros(3), torch.zeros(3)) == 0)
    torch.manual_seed(0)
    p = BetaAction(torch.tensor([2.0, 3.0]), torch.tensor([3.0, 2.0]))
    ref = BetaAction(torch.tensor([2.5, 2.0]), torch.tensor([2.0, 2.5]))
    a = p.base.sample((100_000,)) * 2 - 1
    est = kl_estimator_k3(p.log_prob(a), ref.log_prob(a)).mean()
    assert est.item() == pytest.approx(p.kl(ref).item(), rel=0.05)


# ----------------------------------------------------------------------------------------------------------- Beta
def _grid(n: int = 400) -> tuple[torch.Tensor, float]:
    h = 2.0 / n
    x = -1 + h * (torch.arange(n, dtype=torch.float64) + 0.5)
    return torch.stack(torch.meshgrid(x, x, indexing="ij"), -1).reshape(-1, 2), h


def test_beta_samples_in_box_and_log_prob_finite_at_bounds():
    torch.manual_seed(0)
    d = BetaAction.from_raw(torch.randn(16, 4) * 2)
    s = d.sample()
    assert s.shape == (16, 2) and not s.requires_grad
    assert torch.all((s >= -1) & (s <= 1))
    corners = torch.tensor([[1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])[:, None].expand(3, 16, 2)
    assert torch.all(torch.isfinite(d.log_prob(corners)))


def test_beta_log_prob_integrates_to_one():
    raw = torch.tensor([[0.0, 1.0, -1.0, 2.0], [2.0, -0.5, 0.5, 1.5]], dtype=torch.float64)
    d = BetaAction.from_raw(raw)
    pts, h = _grid()
    mass = (d.log_prob(pts[:, None, :]).exp().sum(0) * h * h)
    torch.testing.assert_close(mass, torch.ones(2, dtype=torch.float64), atol=2e-3, rtol=0)


def test_beta_mode_is_density_argmax_and_mean():
    raw = torch.tensor([1.0, -0.3, 0.2, 2.0], dtype=torch.float64)
    d = BetaAction.from_raw(raw)
    pts, h = _grid()
    best = pts[d.log_prob(pts).argmax()]
    m = d.mode()
    assert torch.all((m >= -1) & (m <= 1))
    torch.testing.assert_close(m, best, atol=h, rtol=0)
    torch.testing.assert_close(d.mean(), (pts * d.log_prob(pts).exp()[:, None]).sum(0) * h * h, atol=1e-3, rtol=0)
    # Undefined mode (alpha or beta <= 1) falls back to the mean.
    u = BetaAction(torch.tensor([0.5, 2.0]), torch.tensor([2.0, 1.0]))
    torch.testing.assert_close(u.mode(), u.mean())


def test_beta_entropy_matches_monte_carlo_and_kl_self_zero():
    torch.manual_seed(1)
    d = BetaAction.from_raw(torch.randn(3, 4))
    a = d.base.sample((50_000,)) * 2 - 1
    mc = -d.log_prob(a).mean(0)
    torch.testing.assert_close(d.entropy(), mc, atol=0.03, rtol=0)
    torch.testing.assert_close(d.kl(d), torch.zeros(3), atol=1e-6, rtol=0)
    other = BetaAction.from_raw(torch.randn(3, 4))
    assert torch.all(d.kl(other) > 0)


def test_beta_gradient_flows_to_raw_and_shape_checks():
    raw = torch.randn(5, 4, requires_grad=True)
    d = BetaAction.from_raw(raw)
    a = d.sample()
    (d.log_prob(a).sum() + d.entropy().sum()).backward()
    assert raw.grad is not None and torch.all(torch.isfinite(raw.grad)) and raw.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="raw"):
        BetaAction.from_raw(torch.zeros(5, 3))
    with pytest.raises(ValueError, match="action"):
        d.log_prob(torch.zeros(5, 3))


def test_expert_action_nll_both_or_steering_only():
    from crispdrive.policy.losses import expert_action_nll

    lp = torch.tensor([[-1.0, -3.0], [-2.0, -5.0]])
    assert float(expert_action_nll(lp)) == pytest.approx(5.5)
    assert float(expert_action_nll(lp, "steer")) == pytest.approx(1.5)  # the throttle's density plays no part
    with pytest.raises(ValueError, match="dims='speed'"):
        expert_action_nll(lp, "speed")
    with pytest.raises(ValueError, match=r"\(\.\.\., 2\)"):
        expert_action_nll(torch.zeros(3))


def test_beta_log_prob_dims_sum_to_log_prob():
    from crispdrive.policy.distributions import BetaAction

    d = BetaAction.from_raw(torch.randn(4, 4))
    a = torch.rand(4, 2) * 2 - 1
    assert torch.allclose(d.log_prob_dims(a).sum(-1), d.log_prob(a))


def _fitted_throttle_mode(labels: torch.Tensor, clip: float) -> float:
    """The throttle mode of one Beta fitted to `labels` by minimising the expert-action term."""
    from crispdrive.policy.distributions import BetaAction
    from crispdrive.policy.losses import clip_expert_labels, expert_action_nll

    raw = torch.zeros(4, requires_grad=True)
    opt = torch.optim.Adam([raw], lr=0.05)
    target = clip_expert_labels(labels, clip)
    for _ in range(600):
        loss = expert_action_nll(BetaAction.from_raw(raw.expand(len(labels), 4)).log_prob_dims(target))
        opt.zero_grad()
        loss.backward()
        opt.step()
    return float(BetaAction.from_raw(raw.detach()[None]).mode()[0, 1])


def test_clipped_labels_keep_rare_full_brakes_from_dragging_the_fit():
    # 98 % cruising at +0.1 throttle, 2 % full brakes (-1): the label mean is +0.078
    labels = torch.tensor([[0.0, 0.1]] * 98 + [[0.0, -1.0]] * 2)
    raw_mode, clipped_mode = _fitted_throttle_mode(labels, 1.0), _fitted_throttle_mode(labels, 0.95)
    assert raw_mode < 0.04 < clipped_mode  # unclipped: the brakes halve the fitted throttle or worse
    assert abs(clipped_mode - 0.1) < abs(raw_mode - 0.1)


def test_clip_expert_labels_bounds_and_bad_clip():
    from crispdrive.policy.losses import clip_expert_labels

    a = torch.tensor([[-1.0, 1.0], [0.3, -0.97]])
    assert torch.equal(clip_expert_labels(a, 0.95), torch.tensor([[-0.95, 0.95], [0.3, -0.95]]))
    assert torch.equal(clip_expert_labels(a, 1.0), a)
    for bad in (0.0, 1.5, float("nan")):
        with pytest.raises(ValueError, match="clip"):
            clip_expert_labels(a, bad)


def test_continuation_weights_are_the_chance_each_step_is_reached():
    from crispdrive.policy.losses import continuation_weights

    c = torch.tensor([[1.0, 0.5], [0.0, 0.5], [1.0, 1.0]])
    w = continuation_weights(c)
    assert w.tolist() == [[1.0, 1.0], [1.0, 0.5], [0.0, 0.25]]
    with pytest.raises(ValueError, match=r"\(T, B\)"):
        continuation_weights(torch.ones(3))


def test_steps_after_a_predicted_end_do_not_move_the_policy():
    """A zero weight removes a step from the surrogate and the critic loss; the rest are unchanged."""
    from crispdrive.policy.losses import ppo_policy_loss, value_loss

    logp = torch.zeros(4, requires_grad=True)
    adv = torch.tensor([1.0, -2.0, 3.0, 100.0])
    w = torch.tensor([1.0, 1.0, 1.0, 0.0])
    loss, _ = ppo_policy_loss(logp, torch.zeros(4), adv, 0.2, w)
    loss.backward()
    assert logp.grad[3] == 0 and logp.grad[0] != 0
    v = torch.zeros(4, requires_grad=True)
    value_loss(v, torch.tensor([1.0, 1.0, 1.0, 50.0]), weights=w).backward()
    assert v.grad[3] == 0 and v.grad[0] != 0
