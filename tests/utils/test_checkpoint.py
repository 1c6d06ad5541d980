"""Checkpoint integrity: every file's sha256 recorded and checked, one clear error naming a damaged file, and the
rule for which checkpoint is used (resume falls back to the previous intact one, loading for use refuses)."""

from __future__ import annotations

import json

import pytest
import torch
from torch import nn

from crispdrive.utils.checkpoint import (CheckpointFallbackWarning, CorruptCheckpointError, checkpoint_identity,
                                         find_checkpoint, load_checkpoint, save_checkpoint, state_digest)

from .corrupt import flip_header_byte, flip_tensor_bytes, truncate

V = "test-1"


def _net(seed: int) -> nn.Module:
    torch.manual_seed(seed)
    return nn.Linear(8, 8)


def _write(d, steps=(2, 4)):
    """Checkpoints of DIR at `steps`, each of another net; {step: its weights}."""
    out = {}
    for s in steps:
        net = _net(s)
        opt = torch.optim.Adam(net.parameters())
        save_checkpoint(d, net, {"opt": opt}, s, {"note": s}, V)
        out[s] = {k: v.clone() for k, v in net.state_dict().items()}
    return out


def _fresh():
    net = _net(99)
    return net, {"opt": torch.optim.Adam(net.parameters())}


def _single_error(excinfo):
    """A refusal is one error: nothing chained for a second traceback."""
    e = excinfo.value
    assert e.__cause__ is None and (e.__context__ is None or e.__suppress_context__)


def test_digests_are_recorded_and_an_intact_checkpoint_loads(tmp_path):
    w = _write(tmp_path)
    meta = json.loads((tmp_path / "step-0000004.json").read_text())
    assert set(meta["files"]) == {"step-0000004.safetensors", "step-0000004.opt.pt"}
    assert all(len(r["sha256"]) == 64 and r["size"] > 0 for r in meta["files"].values())
    net, opts = _fresh()
    step, m = load_checkpoint(tmp_path, net, V, opts)
    assert step == 4 and m["note"] == 4
    assert all(torch.equal(net.state_dict()[k], w[4][k]) for k in w[4])


@pytest.mark.parametrize("damage, match", [
    (flip_tensor_bytes, "step-0000004.safetensors does not match its recorded sha256"),
    (truncate, r"step-0000004.safetensors is \d+ bytes, \d+ were written"),
    (flip_header_byte, "step-0000004.safetensors does not match its recorded sha256"),
])
def test_a_damaged_weights_file_is_refused_by_name(tmp_path, damage, match):
    _write(tmp_path)
    damage(tmp_path / "step-0000004.safetensors")
    with pytest.raises(CorruptCheckpointError, match=match + r".*older intact checkpoint exists: .*step-0000002 "
                                                               r"\(step 2\)") as e:
        load_checkpoint(tmp_path, _fresh()[0], V)
    _single_error(e)


def test_a_damaged_optimiser_file_is_refused_by_name(tmp_path):
    _write(tmp_path, steps=(4,))
    truncate(tmp_path / "step-0000004.opt.pt")
    net, opts = _fresh()
    with pytest.raises(CorruptCheckpointError, match=r"step-0000004.opt.pt is \d+ bytes.*no older checkpoint"):
        load_checkpoint(tmp_path, net, V, opts)
    load_checkpoint(tmp_path, _fresh()[0], V)  # for use only the weights are read


def test_checkpoints_from_before_the_digests_load_and_are_still_refused_when_unreadable(tmp_path):
    w = _write(tmp_path, steps=(4,))
    meta_path = tmp_path / "step-0000004.json"
    meta = json.loads(meta_path.read_text())
    del meta["files"]
    meta_path.write_text(json.dumps(meta))
    net, opts = _fresh()
    assert load_checkpoint(tmp_path, net, V, opts)[0] == 4
    assert all(torch.equal(net.state_dict()[k], w[4][k]) for k in w[4])
    for damage, match in ((flip_header_byte, "not readable safetensors"), (truncate, "not readable safetensors")):
        _write(tmp_path, steps=(4,))
        meta_path.write_text(json.dumps(meta))
        damage(tmp_path / "step-0000004.safetensors")
        with pytest.raises(CorruptCheckpointError, match=f"step-0000004.safetensors is {match}") as e:
            load_checkpoint(tmp_path, _fresh()[0], V)
        _single_error(e)


@pytest.mark.parametrize("content, match", [
    (b"\x00garbage", "checkpoint pointer .*latest.json is not valid JSON"),
    (b"[1, 2]", "latest.json holds a JSON list"),
    (b'{"step": 4}', "latest.json has no valid step and stem"),
    (b'{"step": 4, "stem": "step-0000002"}', "names step 4 and file 'step-0000002'"),
])
def test_a_garbled_latest_json_is_a_clear_error(tmp_path, content, match):
    _write(tmp_path)
    (tmp_path / "latest.json").write_bytes(content)
    for call in (lambda: load_checkpoint(tmp_path, _fresh()[0], V), lambda: checkpoint_identity(tmp_path)):
        with pytest.raises(CorruptCheckpointError, match=match) as e:
            call()
        _single_error(e)


def test_a_garbled_or_missing_step_json_is_a_clear_error(tmp_path):
    _write(tmp_path, steps=(4,))
    (tmp_path / "step-0000004.json").write_text('{"step": 4, "code_v')
    with pytest.raises(CorruptCheckpointError, match="checkpoint metadata .*step-0000004.json is not valid JSON"):
        load_checkpoint(tmp_path, _fresh()[0], V)
    (tmp_path / "step-0000004.json").unlink()
    with pytest.raises(CorruptCheckpointError, match="step-0000004.json is missing"):
        load_checkpoint(tmp_path, _fresh()[0], V)


def test_resume_falls_back_to_the_previous_intact_checkpoint_and_says_which(tmp_path):
    w = _write(tmp_path, steps=(2, 4, 6))
    flip_tensor_bytes(tmp_path / "step-0000006.safetensors")
    truncate(tmp_path / "step-0000004.opt.pt")
    net, opts = _fresh()
    with pytest.warns(CheckpointFallbackWarning, match=r"resuming from .*step-0000002: skipped .*"
                                                       r"step-0000006.safetensors .*step-0000004.opt.pt"):
        step, _ = load_checkpoint(tmp_path, net, V, opts)
    assert step == 2 and all(torch.equal(net.state_dict()[k], w[2][k]) for k in w[2])
    # For use, the corrupt newest is refused (the weights of step 4 are intact: that is the older good one).
    with pytest.raises(CorruptCheckpointError, match=r"step-0000006.safetensors .*older intact checkpoint exists: "
                                                     r".*step-0000004 \(step 4\)"):
        find_checkpoint(tmp_path, V, resume=False)
    # A garbled pointer: resume takes the intact checkpoint of highest step.
    (tmp_path / "latest.json").write_text("{")
    with pytest.warns(CheckpointFallbackWarning, match="latest.json is not valid JSON"):
        assert find_checkpoint(tmp_path, V, resume=True).meta["step"] == 2
    # Nothing intact: refused, never a silent start from scratch.
    flip_tensor_bytes(tmp_path / "step-0000002.safetensors")
    with pytest.raises(CorruptCheckpointError, match="no older checkpoint in .* is intact .*--no-resume"):
        find_checkpoint(tmp_path, V, resume=True)


def test_a_newer_checkpoint_of_an_earlier_run_is_never_a_fallback(tmp_path):
    """Steps above the one latest.json names belong to an earlier run trained further (then --no-resume)."""
    _write(tmp_path, steps=(2, 4, 6))
    _write(tmp_path, steps=(2, 4))  # the run started over, step 6 is stale
    flip_tensor_bytes(tmp_path / "step-0000004.safetensors")
    with pytest.warns(CheckpointFallbackWarning):
        assert find_checkpoint(tmp_path, V, resume=True).meta["step"] == 2


def test_state_digest_survives_a_save_and_load_round_trip(tmp_path):
    net = _net(0)
    opt = torch.optim.Adam(net.parameters(), betas=(0.8, 0.9))
    net(torch.ones(2, 8)).sum().backward()
    opt.step()
    state = {"model": net.state_dict(), "optimizer": opt.state_dict(), "step": 3, "config": {"a": [1, 2]}}
    torch.save(state, tmp_path / "s.pt")
    again = torch.load(tmp_path / "s.pt", weights_only=True)
    assert state_digest(again) == state_digest(state)
    again["optimizer"]["state"][0]["exp_avg"][0, 0] += 1e-3
    assert state_digest(again) != state_digest(state)
