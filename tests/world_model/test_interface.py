"""The world-model interface of the policy stage (crispdrive/world_model/interface.py): both world models implement
it, and the policy package reads nothing else of a world model."""

from __future__ import annotations

import ast
from pathlib import Path

from torch import nn

from crispdrive.world_model.baselines import SingleBranchWorldModel
from crispdrive.world_model.checkpoint import make_world_model
from crispdrive.world_model.config import get_preset
from crispdrive.world_model.interface import POLICY_MEMBERS, PolicyWorldModel
from crispdrive.world_model.model import WorldModel

POLICY = Path(__file__).resolve().parents[2] / "crispdrive" / "policy"
# the names the policy package gives a world model
MODEL_NAMES = {"model", "m", "wm"}


def test_both_world_models_implement_the_interface():
    cfg = get_preset("debug")
    for arch, cls in (("two_branch", WorldModel), ("single_branch", SingleBranchWorldModel)):
        model = make_world_model(cfg.override(architecture=arch), latent_hw=4)
        assert isinstance(model, cls) and isinstance(model, PolicyWorldModel)
        for name in POLICY_MEMBERS:
            assert hasattr(model, name), f"{cls.__name__} lacks {name}"


def test_an_object_missing_a_member_is_not_a_policy_world_model():
    class Partial(nn.Module):
        cfg, d_e, latent_hw, control_hz = None, 1, 1, 10.0

        def __init__(self):
            super().__init__()
            self.encoder, self.reward, self.cont = nn.Identity(), nn.Identity(), nn.Identity()

    assert not isinstance(Partial(), PolicyWorldModel)  # no observe_batch, imagine, ...


def _world_model_attributes(path: Path) -> set[str]:
    """Attributes read on `model`, `m`, `wm` or `self.model` in a module."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if not isinstance(node, ast.Attribute):
            continue
        v = node.value
        if (isinstance(v, ast.Name) and v.id in MODEL_NAMES) or \
                (isinstance(v, ast.Attribute) and v.attr == "model" and isinstance(v.value, ast.Name)
                 and v.value.id == "self"):
            out.add(node.attr)
    return out


def test_the_policy_package_uses_only_the_interface():
    module_members = set(dir(nn.Module))  # parameters(), to(), eval(), requires_grad_(), ...
    used = {name: _world_model_attributes(p) for p in sorted(POLICY.glob("*.py")) for name in [p.name]}
    assert any(used.values())  # the walk finds the policy's reads (else this test checks nothing)
    for module, names in used.items():
        extra = names - POLICY_MEMBERS - module_members
        assert not extra, f"crispdrive/policy/{module} reads {sorted(extra)} of a world model, outside " \
                          "interface.PolicyWorldModel: add them there (and to both world models) or use the interface"


def test_the_walk_sees_a_read_outside_the_interface(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("def f(model, self):\n    model.rssm.initial(1)\n    self.model.decoder\n    other.x\n")
    assert _world_model_attributes(f) == {"rssm", "decoder"}
