"""The faster world-model paths of issue 25 compute the same function as the paths before it
(benchmarks/reference_paths.py): the filter (prior and temporal refinement after the recurrence), imagination (the
newest row of ẽ only, an encoded history) and the relevance module (region projections never formed) — values,
gradients and the world-model loss, at equal seeds, to float tolerance, for every temporal and relevance variant."""

from __future__ import annotations

import sys

import pytest
import torch

from crispdrive.core.style import StyleSpace
from crispdrive.world_model.config import get_preset
from crispdrive.world_model.losses import world_model_loss
from crispdrive.world_model.model import WorldModel
from crispdrive.world_model.relevance import RELEVANCE_KINDS
from crispdrive.world_model.temporal import TEMPORAL_KINDS

from .conftest import BENCHMARKS, load_script

TOL = dict(rtol=1e-4, atol=1e-5)


@pytest.fixture(scope="module")
def ref_paths():
    sys.path.insert(0, str(BENCHMARKS))  # reference_paths and bench_world_model import their siblings
    try:
        yield load_script("reference_paths"), load_script("bench_world_model")
    finally:
        sys.path.remove(str(BENCHMARKS))


def _model(temporal: str = "gated_xattn", relevance: str = "decomposed", history: int = 3) -> WorldModel:
    cfg = get_preset("debug").override(temporal=temporal, relevance=relevance, history=history)
    torch.manual_seed(0)
    return WorldModel(cfg, cfg.image_size // 8)


def _close(a, b, what: str):
    if a is None or b is None:
        assert a is None and b is None, what
        return
    torch.testing.assert_close(a, b, **TOL, msg=lambda m: f"{what}: {m}")


def _batch(bench, model, b: int = 3, t: int = 7) -> dict:
    batch = bench.synthetic_batch(model.cfg, b, t)
    batch["is_first"][1, 4] = True  # an episode starts inside one window: the history and the state reset there
    return batch


@pytest.mark.parametrize("temporal", TEMPORAL_KINDS)
def test_filter_equals_the_step_by_step_recurrence(ref_paths, temporal):
    paths, bench = ref_paths
    model = _model(temporal)
    ref = paths.use_reference(model)
    batch = _batch(bench, model)
    torch.manual_seed(5)
    new = model.observe_batch(batch)
    torch.manual_seed(5)
    old = ref.observe_batch(batch)
    for f in ("h_ego", "h_env", "z_ego", "z_env", "zr_ego", "zr_env", "gate"):
        _close(getattr(new, f), getattr(old, f), f)
    for f in ("post_ego", "post_env", "prior_ego", "prior_env"):
        _close(getattr(new, f).mean, getattr(old, f).mean, f)
        _close(getattr(new, f).std, getattr(old, f).std, f)


@pytest.mark.parametrize("temporal,relevance", [(k, "decomposed") for k in TEMPORAL_KINDS]
                         + [("gated_xattn", r) for r in RELEVANCE_KINDS if r != "decomposed"])
def test_loss_and_gradients_equal_the_reference(ref_paths, temporal, relevance):
    paths, bench = ref_paths
    model = _model(temporal, relevance)
    ref = paths.use_reference(model)
    batch = _batch(bench, model)
    grads = []
    for m in (model, ref):
        model.zero_grad(set_to_none=True)
        torch.manual_seed(5)
        out = world_model_loss(m, batch, StyleSpace(), torch.Generator().manual_seed(1))
        out.total.backward()
        grads.append((float(out.total.detach()), {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}))
    (l_new, g_new), (l_old, g_old) = grads
    assert l_new == pytest.approx(l_old, rel=1e-5)
    assert g_new.keys() == g_old.keys() and g_new
    for name in g_new:  # gradients sum many terms in another order: compared by norm
        err, scale = float((g_new[name] - g_old[name]).norm()), float(g_old[name].norm())
        assert err <= 1e-4 * scale + 1e-6, f"grad {name}: |difference| {err:.2e} against |grad| {scale:.2e}"


@pytest.mark.parametrize("temporal,relevance", [("gated_xattn", "decomposed"), ("none", "decomposed"),
                                                ("gru", "attention"), ("mean", "split"), ("xattn", "undivided")])
@pytest.mark.parametrize("context", [1, 3])
def test_imagination_equals_the_reference(ref_paths, temporal, relevance, context):
    paths, bench = ref_paths
    model = _model(temporal, relevance).eval()
    ref = paths.use_reference(model)
    batch = _batch(bench, model, b=4, t=5)
    with torch.no_grad():
        torch.manual_seed(2)
        traj = model.observe_batch(batch)
        w = torch.randn(model.d_e, 2)
        policy = lambda f: torch.tanh(f @ w)  # noqa: E731  (the actions depend on the features: the paths must agree)
        actions = torch.rand(6, 4, 2) * 2 - 1
        for kw in (dict(policy=policy), dict(actions=actions)):
            torch.manual_seed(3)
            new = model.imagine(traj, 4, 6, context=context, **kw)
            torch.manual_seed(3)
            old = ref.imagine(traj, 4, 6, context=context, **kw)
            for f in ("e_tilde", "features", "attention", "rho"):
                _close(getattr(new, f), getattr(old, f), f"{f} ({next(iter(kw))})")


def test_the_reference_leaves_the_model_as_it_is(ref_paths):
    paths, _ = ref_paths
    model = _model()
    ref = paths.use_reference(model)
    assert model.relevance is not ref.relevance and type(model).filter is WorldModel.filter
    assert "filter" not in vars(model) and "imagine" not in vars(model)
    assert ref.rssm is model.rssm  # the same weights
